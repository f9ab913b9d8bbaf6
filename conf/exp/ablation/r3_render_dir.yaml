# @package _global_
# Paper Tab. 3, row 3: + MapVR's rendering and direction losses (Dice 15 in the loss, 10 in the
# one-to-one cost; self-supervised direction 0.002), still naive: the Dice sees every BEV cell,
# a pseudo-label's unobserved cells count as empty.
defaults:
  - /exp/ablation/r2_tau30
  - _self_
train:
  name: ablation_render_dir
  loss:
    dice_weight: 15.0
    dice_masked: false
    dir_mode: self
    dir_weight: 0.002
assign:
  cost:
    dice_weight: 10.0
