# The default world: small enough to simulate on a 2-core CPU in about a minute.
# 2 locations (train / val, geographically disjoint) x 3 trips (day, night, dusk) of
# 8 s at 4 Hz (2 Hz keyframes + 1 sweep) = 198 frames; 6 cameras at 400x112 (800x450
# halved, sky half cropped) = 53 M camera rays, plus 3 M LiDAR rays.
defaults: [world_schema, _self_]

name: default
seed: 0
locations:
  count: 2
  val_count: 1
  size: [140.0, 140.0]
roads:
  grid: [2, 1]
trips:
  per_location: 3
  duration: 8.0
  keyframe_hz: 2.0
  sweeps_per_keyframe: 1
  times_of_day: [day, night, dusk]
rig:
  image_width: 400
  image_height: 112
  lidar:
    beams: 32
    azimuth_steps: 512
