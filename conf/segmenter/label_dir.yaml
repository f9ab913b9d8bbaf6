# Precomputed fine-label PNGs (Vistas v2 ids): <label_dir>/<image path>.png, e.g. from an
# offline segmentation run, or the true labels written by mapping.data.nuscenes.export.
defaults:
  - segmenter_schema
  - _self_
kind: label_dir
label_dir: ???
