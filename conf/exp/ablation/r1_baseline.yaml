# @package _global_
# Paper Tab. 3, row 1: the baseline, MapTRv2 trained naively on single-trip pseudo-labels with
# tau_m = 50 %: exactly +exp=naive_single (same run name, so the two share one run folder).
# The rows form a chain: each file starts from the previous row and switches one component on.
#   r1_baseline -> r2_tau30 -> r3_render_dir -> r4_pv_seg -> r5_mask_aware (= +exp=singletrip)
defaults:
  - /exp/naive_single
  - _self_
