# @package _global_
# Paper Tab. 3, row 5: + the mask-aware assignment and losses (assign.mask_aware, train.loss.dice_masked /
# bev_masked / cls_exclude_masked): exactly +exp=singletrip (same run name, one run folder);
# tests/test_train_exp.py checks that it differs from r4_pv_seg in those switches only.
defaults:
  - /exp/singletrip
  - _self_
