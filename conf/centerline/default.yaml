# Lane centreline pseudo-labels from the ego trajectories of a trip group (schema
# mapping.labels.centerline:CenterlineConfig). The grouping is the reconstruction's
# (recon.multi_trip, group_distance, max_trips, splits):
#   python scripts/make_centerlines.py recon.multi_trip=true +centerline=default
defaults:
  - centerline_schema
  - _self_
