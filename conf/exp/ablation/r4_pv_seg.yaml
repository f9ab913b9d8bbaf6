# @package _global_
# Paper Tab. 3, row 4: + the PV segmentation loss on the segmenter's images instead of the projected
# map ("w/o projection"), weight 10 (the reference's).
defaults:
  - /exp/ablation/r3_render_dir
  - _self_
train:
  name: ablation_pv_seg
  loss:
    pv_weight: 10.0
data:
  pv_targets: labels
  pv_labels: segmenter
