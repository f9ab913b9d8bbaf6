# @package _global_
# CPU demo: the tiny model trained on the default world's GT for ~5 minutes on one core,
# scored on the geographically disjoint val location (README's main command).
#   python scripts/train.py +exp=demo
# Results and the settings tried: docs/perf/demo_results.md. What differs from +exp=gt and why:
# - batch 1, lr 3e-3 (2e-3 lower, 5e-3 diverged, on a candidate world): on one core the val mAP
#   grows with the number of optimiser steps, not samples (bs 1 beat bs 2 per second of training);
# - backbone at the full LR: it is randomly initialised, the 0.1 factor is for pretrained weights;
# - point L1 weight 5 in cost and loss (MapTR / MapTRv2's value; the gt experiment's 1 pairs
#   with a rendered-Dice term there);
# - decoder of 2 layers and 30 queries (<= ~20 elements in a 60 x 30 m view here), no
#   dropout; BEV at 1.0 m (60 x 30 cells): ~2x cheaper steps (1 layer: 3.9 % instead of 9.5 %
#   on a candidate world);
# - one loader worker prepares the next sample while the model trains on the main thread.
train:
  name: demo
  epochs: 14  # 2310 steps over the 165 training keyframes (val mAP still rises at 10-14)
  batch_size: 1
  lr: 3.0e-3
  warmup_iters: 30
  backbone_lr_mult: 1.0
  log_every: 50
  loss:
    pts_weight: 5.0
data:
  targets: gt
  pv_targets: projected
  image_scale: 1.0  # the default world stores 256 x 64 (800 x 450 at 0.32, sky half cropped)
  num_workers: 1
assign:
  mask_aware: false
  cost:
    pts_weight: 5.0
    dice_weight: 0.0
model:
  view:
    bev_resolution: 1.0
  decoder:
    layers: 2
    num_queries: 30
    dropout: 0.0
