# @package _global_
# MapTRv2 trained naively on single-trip pseudo-labels: samples below 50 % BEV coverage
# dropped, labels used as if they were GT (paper Tab. 2 / Tab. 3 baseline).
train:
  name: naive_single
data:
  targets: pseudo
  label_store: ${data_root}/labels/single_trip
  min_coverage: 0.5
  pv_targets: projected
assign:
  mask_aware: false
  cost:
    dice_weight: 0.0
