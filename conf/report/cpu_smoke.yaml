# Every code path of the report in minutes on a CPU: the tiny world (2 locations: train + val,
# 2 trips each), the tiny reconstruction preset at 1 epoch, the tiny model for one epoch
# (2 steps). The numbers mean nothing; the tables, figures, links and run plumbing are real.
#   python scripts/report.py report=cpu_smoke        (the default preset)
# Tab. 1 / S1 read the val keyframes, Fig. 5 the train ones (label runs label both splits).
defaults:
  - report_schema
  - _self_

name: cpu_smoke
runs_dir: ${data_root}/report
common:
  - world=tiny
  - world.locations.count=2
  - world.locations.val_count=1
  - recon=tiny
  - recon.epochs=1
  - recon.group_distance=60.0  # the tiny world's trips never come within the default 20 m: group them anyway
  - device=cpu
  - data_root=${data_root}
train_common:
  - train.epochs=1
  - train.batch_size=2
  - train.eval_batch_size=4
  - data.min_coverage=0.0  # tiny-world labels cover ~13 % of the range: every tau_m would drop them all
  - model.decoder.layers=1
runs:
  labels_single: {script: labels}
  labels_multi: {script: labels, overrides: [recon.multi_trip=true]}
  s1_res10: {script: labels, overrides: [+sweep/tab_s1=res10]}
  s1_k5: {script: labels, overrides: [+sweep/tab_s1=k5]}
  s1_eps20: {script: labels, overrides: [+sweep/tab_s1=eps20]}
  gt: {overrides: [+exp=gt]}
  naive_single: {overrides: [+exp=naive_single]}
  naive_multi: {overrides: [+exp=naive_multi]}
  singletrip: {overrides: [+exp=singletrip]}
  multitrip: {overrides: [+exp=multitrip]}
  ablation_tau30: {overrides: [+exp=ablation/r2_tau30]}
  ablation_render_dir: {overrides: [+exp=ablation/r3_render_dir]}
  ablation_pv_seg: {overrides: [+exp=ablation/r4_pv_seg]}
tab1:
  - {label: Single-trip, run: labels_single}
  - {label: Multi-trip, run: labels_multi}
tab2:
  - {label: "Ground truth: MapTRv2", run: gt}
  - {label: "Single-trip: MapTRv2", run: naive_single}
  - {label: "Single-trip: MapTRv2 + PseudoMapTrainer", run: singletrip}
  - {label: "Multi-trip: MapTRv2", run: naive_multi}
  - {label: "Multi-trip: MapTRv2 + PseudoMapTrainer", run: multitrip}
tab3:
  - {label: "Baseline (MapTRv2, tau_m = 50 %)", run: naive_single}
  - {label: "+ lower tau_m to 30 %", run: ablation_tau30}
  - {label: "+ rendering & direction losses", run: ablation_render_dir}
  - {label: "+ PV segmentation loss w/o projection", run: ablation_pv_seg}
  - {label: "+ mask-aware assignment & loss", run: singletrip}
tab_s1:
  - {label: default, run: labels_single}
  - {group: "Resol. [px/m]", label: "10", run: s1_res10}
  - {group: Kernel size, label: "5", run: s1_k5}
  - {group: "eps_1 [cm]", label: "20", run: s1_eps20}
fig5:
  - {label: Single-trip, run: labels_single}
  - {label: Multi-trip, run: labels_multi}
fig7:
  fractions: [0.5, 1.0]  # 1 and 2 of the 2 training trips
  pretrain: multitrip
  gt_full_run: gt  # +exp=gt is the GT-only run at 100 %
