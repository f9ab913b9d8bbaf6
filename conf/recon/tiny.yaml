# For tests on the tiny world (2 trips of 3 frames, 60 x 60 m): 25 cm surfels, more
# epochs and a large z rate so a handful of images move the surface.
defaults:
  - recon_schema
  - _self_
spacing: 0.25
epochs: 4
cull_ahead: 25.0
lr_z_init: 2.0e-3
lr_z_final: 2.0e-4
checkpoint_every: 10
