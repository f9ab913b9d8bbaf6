# @package _global_
# Tab. S1: RDP start and step eps_1 = 20 cm (4.0 px at 20 px/m)
post:
  rdp_eps_px: 4.0
  rdp_step_px: 4.0
