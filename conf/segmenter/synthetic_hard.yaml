# A poor segmenter: every error model of mapping.semantics.seg_errors near full severity, stronger
# per-image errors, thin paint lost beyond 4 m of depth (docs/perf/realism_results.md).
defaults:
  - synthetic
  - _self_
strength: 0.8
marking_fade_start_m: 4.0
bias: {enabled: true, severity: 1.0}
curb: {enabled: true, severity: 0.9}
paint_confusion: {enabled: true, severity: 0.9}
worn_paint: {enabled: true, severity: 0.7}
low_light: {enabled: true, severity: 1.0}
flicker: {enabled: true, severity: 0.9}
