# @package _global_
# Tab. S1: the default pipeline (20 px/m, dilation 15 px, RDP step 0.25 px)
