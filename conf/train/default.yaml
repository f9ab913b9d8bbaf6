# Optimisation, schedule, logging, checkpoints (schema mapping.train.config:TrainConfig).
# MapTRv2 / reference values: AdamW 6e-4, wd 0.01, backbone x 0.1, cosine + 500 warm-up
# iterations, clip 35, fp16 on CUDA, 24 epochs.
defaults:
  - train_schema
  - _self_

log_dir: ${data_root}/runs/${train.name}
