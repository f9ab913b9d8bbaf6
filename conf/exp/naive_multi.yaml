# @package _global_
# MapTRv2 trained naively on multi-trip pseudo-labels, tau_m = 50 % (paper Tab. 2).
train:
  name: naive_multi
data:
  targets: pseudo
  label_store: ${data_root}/labels/multi_trip
  min_coverage: 0.5
  pv_targets: projected
assign:
  mask_aware: false
  cost:
    dice_weight: 0.0
