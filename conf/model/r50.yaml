# MapTRv2 R50 (the paper's online model): ResNet-50 C5 -> FPN 256 (stride 32) -> LSS with
# 68 depth bins (1-35 m, 0.5 m) splatted at 0.15 m and downsampled to the 200 x 100 BEV grid
# at 0.3 m -> 6-layer decoder, 50 x 20 queries. Reference input: 6 cameras at 800 x 450.
# With ImageNet weights, set as MapTRv2 does:
#   model.backbone.weights=/path/resnet50.pth model.backbone.frozen_stages=1 model.backbone.frozen_bn=true
defaults:
  - model_schema
  - _self_

backbone:
  block: bottleneck
  layers: [3, 4, 6, 3]
  widths: [64, 128, 256, 512]
  stem_width: 64
  weights: null
  frozen_stages: -1
  frozen_bn: false
neck:
  in_stages: [4]
  channels: 256
view:
  bev_resolution: 0.3
  splat_downsample: 2
  depth_bins: [1.0, 35.0, 0.5]
  z_range: [-2.0, 2.0]
  channels: 256
  depth_mid_channels: 256
  depth_blocks: 3
  depth_aspp_channels: 96
  camera_aware: true
decoder:
  num_queries: 50
  num_points: 20
  layers: 6
  embed_dims: 256
  heads: 8
  ffn_dims: 512
  sampling_points: 4
  dropout: 0.1
  decoupled_attention: true
