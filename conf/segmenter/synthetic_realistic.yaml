# A segmenter that errs like a real one (issue 17): the stand-in's per-image errors plus every error
# model of mapping.semantics.seg_errors; thin paint is lost beyond 6 m of depth. Calibrated on the
# default world's val location (single-trip, post=default) so that Tab. 1 lands in the paper's regime
# (observed mAP 20-40, full 5-15): docs/perf/realism_results.md.
defaults:
  - synthetic
  - _self_
marking_fade_start_m: 6.0
bias: {enabled: true, severity: 0.7}
curb: {enabled: true, severity: 1.0, spread_m: 1.0, lost_fraction: 0.4}
paint_confusion: {enabled: true, severity: 0.45}
worn_paint: {enabled: true, severity: 0.6, crosswalk_factor: 0.25}
low_light: {enabled: true, severity: 0.5}
flicker: {enabled: true, severity: 0.5}
