# Today's synthetic stand-in (= segmenter=synthetic): per-image errors only, every error model of
# mapping.semantics.seg_errors off. The observed-area labels nearly are the GT (docs/perf/label_results.md).
defaults:
  - synthetic
  - _self_
