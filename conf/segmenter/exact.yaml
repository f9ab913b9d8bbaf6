# The oracle: the renderer's true labels.
defaults:
  - segmenter_schema
  - _self_
strength: 0.0
