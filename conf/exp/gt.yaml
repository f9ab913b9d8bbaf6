# @package _global_
# MapTRv2 trained on the world's ground-truth map (paper Tab. 2, supervised row).
train:
  name: gt
data:
  targets: gt
  pv_targets: projected
assign:
  mask_aware: false
  cost:
    dice_weight: 0.0
