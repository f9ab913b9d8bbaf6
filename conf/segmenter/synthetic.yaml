defaults:
  - segmenter_schema
  - _self_
kind: synthetic
strength: 0.5
