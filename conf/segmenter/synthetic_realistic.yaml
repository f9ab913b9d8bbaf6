# A segmenter that errs like a real one (issue 17): the stand-in's per-image errors plus every error
# model of mapping.semantics.seg_errors at a moderate severity; thin paint is lost beyond 6 m of depth.
# Calibrated so that Tab. 1 on the default world lands in the paper's regime (docs/perf/realism_results.md).
defaults:
  - synthetic
  - _self_
marking_fade_start_m: 6.0
bias: {enabled: true, severity: 0.5}
curb: {enabled: true, severity: 0.5}
paint_confusion: {enabled: true, severity: 0.5}
worn_paint: {enabled: true, severity: 0.4}
low_light: {enabled: true, severity: 0.5}
flicker: {enabled: true, severity: 0.5}
