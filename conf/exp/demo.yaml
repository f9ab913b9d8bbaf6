# @package _global_
# CPU demo (draft)
train:
  name: demo
  epochs: 6
  batch_size: 4
  lr: 2.0e-3
  warmup_iters: 30
data:
  targets: gt
  pv_targets: projected
  image_scale: 1.0
assign:
  mask_aware: false
  cost:
    dice_weight: 0.0
