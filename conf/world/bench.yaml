# The benchmark world of the GPU report (issue 20, report=bench_gpu): the default world's place and
# sensors at benchmark scale. 28 locations of 170 x 170 m around one junction each, the last 4 the val
# split (geographically disjoint: 24 train / 4 val); 3 trips a location (day, night, dusk) of 10 s:
# 84 trips, 41 frames each (21 keyframes at 2 Hz + 1 sweep between), 1764 keyframes (1512 train).
# This is the pilot of issue 20 (same generator values, so the same roads and trips): simulated in
# 82 s on an H200; +exp=demo at batch 16 for 40 epochs gave 67.5 % GT val mAP (66.1 % at epoch 30).
#
# Coverage (estimated from the trajectories alone with the reconstruction's 7 m L-inf corridor,
# mapping.labels.coverage_estimate; on the default world that estimate matches the real label
# coverage to 0.2-0.6 points per keyframe: docs/results/bench_gpu/coverage.md):
#   single-trip: mean 43.4 %, 98.0 % of the train keyframes >= 30 %, 17.5 % >= 50 % (265 samples for
#                the naive tau_m = 0.5 baseline; the default world has none)
#   multi-trip:  mean 58.3 %, 99.8 % >= 30 %, 75.6 % >= 50 %    (paper, nuScenes: 40.0 % / 65.5 %)
# The 10 s trips (60-90 m) pass their junction and turn at it two times in three (random successors),
# so the other arm's corridor enters the range; a straight drive's 14 m corridor covers at most 47 %.
#   python scripts/estimate_coverage.py world=bench
defaults:
  - default
  - _self_

name: bench
locations:
  count: 28
  val_count: 4
  size: [170.0, 170.0]
trips:
  duration: 10.0
