# @package _global_
# Tab. S1: RDP start and step eps_1 = 5 cm (1.0 px at 20 px/m)
post:
  rdp_eps_px: 1.0
  rdp_step_px: 1.0
