# @package _global_
# Tab. S1: RDP start and step eps_1 = 1 cm (0.2 px at 20 px/m)
post:
  rdp_eps_px: 0.2
  rdp_step_px: 0.2
