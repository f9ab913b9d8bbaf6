# Road surface reconstruction (engine.recon.config.ReconConfig): the reference's settings
# (RoGS meshgrid at 5 cm within 7 m of the path, 2 epochs over all images, per-parameter
# Adam rates, z rate 1.6e-5 -> 1.6e-6 x extent), with the LiDAR z term on as in the paper.
defaults:
  - recon_schema
  - _self_
