# @package _global_
# Paper Tab. 3, row 2: + the coverage threshold tau_m lowered from 50 % to 30 % (naive training).
defaults:
  - /exp/ablation/r1_baseline
  - _self_
train:
  name: ablation_tau30
data:
  min_coverage: 0.3
