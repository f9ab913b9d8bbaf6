# Optimisation, schedule, logging, checkpoints (schema mapping.train.config:TrainConfig).
# MapTRv2 / reference values: AdamW 6e-4, wd 0.01, backbone x 0.1, cosine + 500 warm-up
# iterations, clip 35, fp16 on CUDA, 24 epochs.
defaults:
  - train_schema
  - _self_

name: default
log_dir: ${data_root}/runs/${train.name}
epochs: 24
batch_size: 4  # per process
lr: 6.0e-4
weight_decay: 0.01
backbone_lr_mult: 0.1
warmup_iters: 500
warmup_ratio: 0.3333333333333333
min_lr_ratio: 1.0e-3
grad_clip: 35.0
amp: true
log_every: 10
eval_every: 0  # epochs; 0: at the end only
checkpoint_every: 1
resume: true
loss:  # MapTRv2: focal 2, point L1, MapTR direction, BEV seg (pos_weight 4), PV seg 2, depth 3
  cls_weight: 2.0
  pts_weight: 1.0
  dir_weight: 0.005
  dir_mode: target  # target: MapTR's cosine to the label; self: MapVR's self-supervised
  dice_weight: 0.0  # MapVR rendered Dice (15 with MapVR losses)
  bev_weight: 1.0
  bev_pos_weight: 4.0
  bev_masked: false
  pv_weight: 2.0
  pv_pos_weight: 1.0
  depth_weight: 3.0
  cls_exclude_masked: false
