# MapTRv2 head on ResNet-18 (C5, 512 channels): same neck, LSS and decoder as r50.
# With ImageNet weights, set as MapTRv2 does:
#   model.backbone.weights=/path/resnet18.pth model.backbone.frozen_stages=1 model.backbone.frozen_bn=true
defaults:
  - model_schema
  - _self_

backbone:
  block: basic
  layers: [2, 2, 2, 2]
