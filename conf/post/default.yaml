# Post-processing and vectorisation of BEV class maps (mapping.labels.post.PostConfig).
# Pixel sizes are at 20 px/m and scale with the BEV resolution. Defaults: the reference
# implementation's values plus five extensions and two changed values, each fixing a
# failure on the synthetic world's true BEV (scripts/eval_oracle_post.py); reference.yaml
# sets them back.
defaults:
  - post_schema
  - _self_
