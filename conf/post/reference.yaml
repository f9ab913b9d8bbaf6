# The reference implementation's post-processing: default.yaml without the extensions
# (symbol removal, zebra-stripe closing, markings as road surface for the boundary,
# joining of dashes).
defaults:
  - post_schema
  - _self_

symbol_width_ratio: 0.0
crosswalk_close_px: 0
boundary_includes_markings: false
join_gap_px: 0.0
