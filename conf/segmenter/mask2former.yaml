# Mask2Former trained on Mapillary Vistas v2 (123 classes) or v1.2 (65 classes, e.g. the public
# facebook/mask2former-swin-large-mapillary-vistas-semantic), through transformers (extra `m2f`);
# the model's class names choose the label set (mapping.semantics.mask2former.match_vistas).
# model: a Hugging Face id or a local folder (config.json, weights, preprocessor_config.json).
defaults:
  - segmenter_schema
  - _self_
kind: mask2former
model: ???
half: true  # float16 on CUDA; ignored on CPU
cache_dir: ${data_root}/cache/segmentation
