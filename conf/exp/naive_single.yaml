# @package _global_
# MapTRv2 trained naively on single-trip pseudo-labels: samples below 50 % BEV coverage
# dropped, labels used as if they were GT (paper Tab. 2 / Tab. 3 baseline). The labels are the
# store mapping.labels.pipeline builds (data.label_store=auto, single-trip), shared with
# +exp=singletrip when the recon / segmenter / post configs agree.
train:
  name: naive_single
data:
  targets: pseudo
  label_store: auto
  min_coverage: 0.5
  pv_targets: projected
recon:
  multi_trip: false
assign:
  mask_aware: false
  cost:
    dice_weight: 0.0
