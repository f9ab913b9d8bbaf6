# @package _global_
# Tab. S1: BEV rendered at 10 px/m (re-rendered from the stored fields)
recon:
  bev_resolution: 0.1
