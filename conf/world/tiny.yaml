# For tests: one 60 x 60 m location with a single four-way intersection, 2 trips of
# 3 frames (2 keyframes + 1 sweep), 32x16 px cameras and a sparse LiDAR.
defaults: [world_schema, _self_]

name: tiny
locations:
  count: 1
  val_count: 0
  size: [60.0, 60.0]
roads:
  grid: [1, 1]
  node_jitter: 2.0
  curve_prob: 0.0
traffic:
  moving_vehicles: 2
trips:
  per_location: 2
  duration: 0.5
  times_of_day: [day, night]
  border_margin: 8.0
rig:
  image_width: 32
  image_height: 16
  lidar:
    beams: 8
    azimuth_steps: 64
