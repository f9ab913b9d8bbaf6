# Lane centreline pseudo-labels from the ego trajectories of a trip group (schema
# mapping.labels.centerline:CenterlineConfig). The grouping is the reconstruction's
# (recon.multi_trip, group_distance, max_trips, splits):
#   python scripts/make_centerlines.py recon.multi_trip=true +centerline=default
defaults:
  - centerline_schema
  - _self_
step: 0.5  # m, trajectory resampling
match_distance: 1.25  # m, same lane (narrowest lane 3 m; trips misaligned by up to ~0.5 m)
match_heading_deg: 45.0
min_run: 3.0  # m, shorter runs of following / not following a partner are absorbed
split_tolerance: 0.3  # m, a shared run ends where two trips part by this much more than their median gap
min_length: 2.0  # m, shorter cropped pieces are dropped
observed_radius: 1.5  # m, the labels' observed corridor around the trajectories
true_poses: false
