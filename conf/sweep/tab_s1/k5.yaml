# @package _global_
# Tab. S1: lane dilation kernel 5 px (at 20 px/m)
post:
  lane_dilate_px: 5
