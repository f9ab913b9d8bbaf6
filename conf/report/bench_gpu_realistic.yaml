# report=bench_gpu with realistic pseudo-labels (issue 17's segmentation presets): Tab. 1, Fig. 5, Tab. 2
# and Tab. 3 on the same world, recipe and seeds. Only the label runs and the runs trained on their labels
# get `label_variant`; the GT rows keep bench_gpu's folders and committed summaries (shared summaries_dir),
# so they are not trained twice. The boundary study and Fig. 7 stay with the clean labels (bench_gpu).
#   python scripts/report.py report=bench_gpu_realistic
#   PRESET=bench_gpu_realistic bash scripts/gpu_session.sh report
# GPU time: labels ~16 min + 21 training runs (7 rows x 3 seeds) ~23 min, after bench_gpu's runs.
defaults:
  - bench_gpu
  - _self_

name: bench_gpu_realistic
# Issue #17's segmenter that errs like a real one, calibrated so that the default world's Tab. 1 lands in
# the paper's regime (single-trip observed 27.4 / full 4.2 val: docs/perf/realism_results.md). The GT stays
# bench_gpu's (map-annotation conventions, world.annotation.enabled=true, would change it: they would go
# into `common`, and the GT rows would be trained again). Planning refuses this preset with an empty list.
label_variant: [segmenter=synthetic_realistic]
label_variant_required: true
tab_boundary: []
fig7: null
intro: |
  report=bench_gpu with realistic pseudo-labels (issue 17's segmenter: `report.label_variant`): Tab. 1, Fig. 5,
  Tab. 2 and Tab. 3 over 3 seeds on world=bench; the GT rows are bench_gpu's runs (shared summaries). How to
  run: as bench_gpu (docs/results/bench_gpu/README.md), with PRESET=bench_gpu_realistic.
claims:
  - {label: "Multi-trip labels beat single-trip ones (naive MapTRv2)", run: naive_multi, baseline: naive_single, paper: "10.5 vs 6.7 (+3.8)"}
  - {label: "PseudoMapTrainer improves on naive single-trip training", run: singletrip, baseline: naive_single, paper: "8.2 vs 6.7 (+1.5)"}
  - {label: "PseudoMapTrainer improves on naive multi-trip training", run: multitrip, baseline: naive_multi, paper: "13.2 vs 10.5 (+2.7)"}
  - {label: "PseudoMapTrainer: multi-trip beats single-trip", run: multitrip, baseline: singletrip, paper: "13.2 vs 8.2 (+5.0)"}
  - {label: "GT training stays ahead of pseudo-labels", run: gt, baseline: multitrip, paper: "25.4 vs 13.2 (+12.2)"}
  - {label: "Naive training suffers from tau_m 30 % (row 1 over row 2)", run: naive_single, baseline: ablation_tau30, paper: "6.7 vs 5.3 (+1.4)"}
  - {label: "Rendering & direction losses help (row 3 over 2)", run: ablation_render_dir, baseline: ablation_tau30, paper: "6.1 vs 5.3 (+0.8)"}
  - {label: "PV segmentation w/o projection helps (row 4 over 3)", run: ablation_pv_seg, baseline: ablation_render_dir, paper: "6.4 vs 6.1 (+0.3)"}
  - {label: "Mask-aware assignment & loss help (row 5 over 4)", run: singletrip, baseline: ablation_pv_seg, paper: "8.2 vs 6.4 (+1.8)"}
  - {label: "... most on boundaries (row 5 over 4, boundary AP)", run: singletrip, baseline: ablation_pv_seg, cls: boundary, paper: "8.3 vs 4.7 (+3.6)"}
  - {label: "Multi-trip labels beat single-trip ones on the full range", run: labels_multi, baseline: labels_single, paper: "10.3 vs 4.9 (+5.4)"}
  - {label: "... but not on the observed area", run: labels_single, baseline: labels_multi, metric: observed, paper: "18.8 vs 18.1 (+0.7)"}
  - {label: "Multi-trip labels cover more of the range (mean m, train)", run: labels_multi, baseline: labels_single, cls: coverage, paper: "65.5 vs 40.0 %"}
exclude: [bdry_former, bdry_no_dice, bdry_dice5, bdry_no_pv, bdry_hungarian]
