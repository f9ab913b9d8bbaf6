# MapTRv2 R50 (the paper's online model): ResNet-50 C5 -> FPN 256 (stride 32) -> LSS with
# 68 depth bins (1-35 m, 0.5 m) splatted at 0.15 m and downsampled to the 200 x 100 BEV grid
# at 0.3 m -> 6-layer decoder, 50 x 20 queries. Reference input: 6 cameras at 800 x 450.
# With ImageNet weights, set as MapTRv2 does:
#   model.backbone.weights=/path/resnet50.pth model.backbone.frozen_stages=1 model.backbone.frozen_bn=true
defaults:
  - model_schema
  - _self_

