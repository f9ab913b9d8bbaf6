# Samples, targets and augmentation (schema mapping.train.config:DataConfig).
defaults:
  - data_schema
  - _self_

targets: gt  # gt | pseudo
# label_store: a pseudo-label store folder (mapping.labels.store), or auto: the store mapping.labels.pipeline
# builds (or has built) from the run's recon / segmenter / post configs, single- or multi-trip by recon.multi_trip
label_store: null
min_coverage: 0.0  # tau_m
train_split: train
val_split: val
image_scale: 1.0  # the default world already stores 800x450 / 2 with the sky cropped
pv_targets: projected  # projected (MapTRv2) | labels (segmentation images, the paper) | none
pv_labels: renderer  # with pv_targets=labels: renderer (true labels) | segmenter (its output, as label generation saw)
depth_targets: true
num_workers: 0
# centerlines: a fourth class, lane centrelines (with model.num_classes=4): the world's (targets=gt) or
# centerline_store's (targets=pseudo, made by scripts/make_centerlines.py)
centerlines: false
centerline_store: null
augment:
  enabled: true
  resize_jitter: 0.0
  photometric_prob: 0.5
