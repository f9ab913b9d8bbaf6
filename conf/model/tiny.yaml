# CPU-trainable preset for the demo and tests: a 4-stage ResNet of one basic block per stage
# (widths 16-32-64-128), FPN over C3-C5 to stride 8, LSS with 17 depth bins (1-35 m, 2 m)
# onto a 100 x 50 BEV grid at 0.6 m, 3-layer decoder of width 64 with the full 50 x 20 queries.
defaults:
  - model_schema
  - _self_

backbone:
  block: basic
  layers: [1, 1, 1, 1]
  widths: [16, 32, 64, 128]
  stem_width: 16
neck:
  in_stages: [2, 3, 4]
  channels: 64
view:
  bev_resolution: 0.6
  splat_downsample: 1
  depth_bins: [1.0, 35.0, 2.0]
  channels: 64
  depth_mid_channels: 64
  depth_blocks: 1
  depth_aspp_channels: 0
decoder:
  layers: 3
  embed_dims: 64
  heads: 4
  ffn_dims: 128
