# Mask2Former trained on Mapillary Vistas v2 (123 classes), through transformers (extra `m2f`).
# model: a Hugging Face id or a local folder (config.json, weights, preprocessor_config.json).
defaults:
  - segmenter_schema
  - _self_
kind: mask2former
model: ???
device: auto
half: true  # float16 on CUDA; ignored on CPU
batch_size: 4
cache_dir: ${data_root}/cache/segmentation
