# The reference implementation's post-processing: default.yaml without the extensions
# (symbol removal, zebra-stripe closing, markings as road surface for the boundary,
# joining of dashes, lane markings spared by the mask-touching rule) and with the
# reference's lone-line minimum (50 px, applied before the paths are traced) and its
# clipping, which keeps every part of a crosswalk cut by the range edge.
defaults:
  - post_schema
  - _self_

symbol_width_ratio: 0.0
crosswalk_close_px: 0
boundary_includes_markings: false
join_gap_px: 0.0
mask_touch_spares_lanes: false
lane_min_skeleton_px: 50.0
crosswalk_clip_min_area_px: 0.0
