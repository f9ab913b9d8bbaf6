# Samples, targets and augmentation (schema mapping.train.config:DataConfig).
defaults:
  - data_schema
  - _self_

