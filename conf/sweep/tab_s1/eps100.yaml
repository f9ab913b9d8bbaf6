# @package _global_
# Tab. S1: RDP start and step eps_1 = 100 cm (20.0 px at 20 px/m)
post:
  rdp_eps_px: 20.0
  rdp_step_px: 20.0
