# Post-processing and vectorisation of BEV class maps (mapping.labels.post.PostConfig).
# Pixel sizes are at 20 px/m and scale with the BEV resolution. Defaults: the reference
# implementation's values plus four extensions (see reference.yaml to switch them off).
defaults:
  - post_schema
  - _self_
