# Fast preset for the default world on a CPU: 10 cm surfels (4x fewer), the culling box
# cut to 25 m ahead (the render's far plane is at 20 m of depth, so the renders are
# unchanged; only fewer surfels are projected), and a 6x larger z rate since a
# default-world trip has 198 images where the reference sees ~2800 (a surfel is in
# view for ~80 steps instead of ~500).
defaults:
  - recon_schema
  - _self_
spacing: 0.1
cull_ahead: 25.0
lr_z_init: 1.0e-4
lr_z_final: 1.0e-5
