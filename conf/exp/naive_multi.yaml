# @package _global_
# MapTRv2 trained naively on multi-trip pseudo-labels, tau_m = 50 % (paper Tab. 2); the labels are
# the pipeline's multi-trip store (data.label_store=auto), shared with +exp=multitrip.
defaults:
  - /exp/naive_single
  - _self_
train:
  name: naive_multi
recon:
  multi_trip: true
