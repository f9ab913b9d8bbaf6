defaults:
  - segmenter_schema
  - _self_
