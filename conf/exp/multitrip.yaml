# @package _global_
# PseudoMapTrainer on multi-trip pseudo-labels (paper Tab. 2): +exp=singletrip's method on the labels of
# multi-trip reconstructions (recon.multi_trip), samples of BEV coverage >= 50 % (tau_m).
#   python scripts/train.py +exp=multitrip
#   python scripts/train.py "+exp=[demo,multitrip]" recon=cpu train.name=cpu_multitrip   # CPU, tiny model
defaults:
  - /exp/singletrip
  - _self_
train:
  name: multitrip
data:
  min_coverage: 0.5
recon:
  multi_trip: true
