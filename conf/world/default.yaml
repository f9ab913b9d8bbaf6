# The default world: the demo's dataset, simulated in about a minute on a 2-core CPU.
# 6 locations of 110 x 110 m, each around one four-way junction (5 train, the last one val:
# geographically disjoint); 3 trips per location (day, night, dusk) of 5 s, each starting on
# its own road and direction and passing the junction (1-12 m from its centre for seed 0),
# so the trips of a location overlap for multi-trip reconstruction; at 4 Hz (2 Hz keyframes
# + 1 sweep): 18 trips, 378 frames, 198 keyframes (165 train). Cameras: 256 x 64 px, the ground-seeing rows of a 256 x 144
# view (800 x 450 scaled by 0.32) with the top 80 rows (sky, horizon) cut, so that the
# height is a multiple of the model's stride 32 and nothing is padded; 6 x 98 k camera rays
# per frame, plus a 32-beam LiDAR.
# Why this shape (docs/perf/demo_results.md): on one CPU core the tiny model's val AP grows
# with optimiser steps over varied places, not with pixels or with sweeps of one place;
# the previous default (2 locations of 140 m, 8 s trips, 400 x 112 px) gave 1 training
# location (51 keyframes) for 90 s of simulation.
defaults: [world_schema, _self_]

locations:
  count: 6
  size: [110.0, 110.0]
roads:
  grid: [1, 1]
trips:
  duration: 5.0
rig:
  image_width: 256
  image_height: 64
  crop_top_fraction: 0.5555555555555556  # 80 of 144 rows: the principal point sits 1.4 rows above the image
  lidar:
    azimuth_steps: 512
