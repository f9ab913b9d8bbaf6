# @package _global_
# Tab. S1: lane dilation kernel 1 px (at 20 px/m)
post:
  lane_dilate_px: 1
