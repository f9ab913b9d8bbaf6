# @package _global_
# Tab. S1: BEV rendered at 5 px/m (re-rendered from the stored fields)
recon:
  bev_resolution: 0.2
