# A poor segmenter: stronger per-image errors, thin paint lost beyond 4 m of depth, and every error
# model of mapping.semantics.seg_errors beyond synthetic_realistic (docs/perf/realism_results.md).
defaults:
  - synthetic
  - _self_
strength: 0.8
marking_fade_start_m: 4.0
bias: {enabled: true, severity: 1.0}
curb: {enabled: true, severity: 1.0, spread_m: 1.4, lost_fraction: 0.55}
paint_confusion: {enabled: true, severity: 0.7}
worn_paint: {enabled: true, severity: 0.8, crosswalk_factor: 0.4}
low_light: {enabled: true, severity: 1.0}
flicker: {enabled: true, severity: 0.9}
