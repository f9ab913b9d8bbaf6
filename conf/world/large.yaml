# For GPU experiments: 8 locations (6 train, 2 val) of 240 x 240 m with 3 x 2
# intersections, 6 trips each of 20 s at 12 Hz (2 Hz keyframes + 5 sweeps), full
# 800x225 cameras (800x450 with the sky half cropped) and a full 32-beam LiDAR.
# Roads of up to 3 lanes per direction (27 m curb to curb with parking) need longer
# blocks than the default 55-75 m: each junction mouth takes ~20 m of the road, and the
# generator keeps >= 20 m between mouths for crosswalks, stop lines and dividers.
# 75-95 m leaves >= 29 m for seeds 0-19 and still fits 3 junctions with 25 m to the border.
defaults: [world_schema, _self_]

name: large
locations:
  count: 8
  val_count: 2
  size: [240.0, 240.0]
roads:
  grid: [3, 2]
  block_length: [75.0, 95.0]
  lanes_per_direction: [1, 3]
traffic:
  moving_vehicles: 12
trips:
  per_location: 6
  duration: 20.0
  sweeps_per_keyframe: 5
  times_of_day: [day, night, dusk, day, day, night]
