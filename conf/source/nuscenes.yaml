# @package _global_
# The data of a run: a nuScenes dataset (mapping.data.nuscenes.store.NuScenesStore, extra `nuscenes`):
#   python scripts/make_pseudolabels.py source=nuscenes nuscenes.dataroot=/data/nuscenes \
#       nuscenes.train_scenes=geo_train.txt nuscenes.val_scenes=geo_val.txt segmenter=mask2former segmenter.model=...
# Adds the `nuscenes` group (conf/nuscenes/default.yaml) and the input sizes of the reference:
# the reconstruction sees 1600 x 900 images at 800 x 450 with the top half (sky) cut, the online
# model at 800 x 450 (MapTR's 0.5 scale). Command-line overrides of these keys win; an
# experiment (+exp=...) that sets data.image_scale wins too (demo's 1.0 is for the synthetic world).
defaults:
  - /source/source_schema@source
  - /nuscenes: default
  - _self_
source:
  kind: nuscenes
recon:
  image_width: 800
  crop_top: 0.5
data:
  image_scale: 0.5
