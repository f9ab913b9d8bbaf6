# The whole report on a CPU: the default world, pseudo-labels with recon=cpu (the stores of
# docs/perf/label_results.md), and every training run with the CPU demo's recipe
# (conf/exp/demo.yaml: the tiny model, 14 epochs, batch 1, one core), seed 0.
#   python scripts/report.py report=cpu_default
# The training runs of docs/perf/train_results.md are read from their folders under
# ${data_root}/runs (and run into them with the same overrides where missing); the rest
# (GT, Tab. 3 row 3, the label evaluations, Tab. S1's variants, Fig. 7) run in the report's
# folder. Measured on the development machine (2 cores): see docs/results/cpu_default/.
# Fig. 7 fine-tunes the multi-trip run's last checkpoint; as in the gpu preset, a point at GT
# fraction f trains round(14 / f) epochs, so every point gets about the 2310 steps of the demo.
defaults:
  - report_schema
  - _self_

name: cpu_default
runs_dir: ${data_root}/report
common:
  - device=cpu
  - recon=cpu
  - data_root=${data_root}
runs:
  labels_single: {script: labels}
  labels_multi: {script: labels, overrides: [recon.multi_trip=true]}
  s1_res5: {script: labels, overrides: [+sweep/tab_s1=res5]}
  s1_res10: {script: labels, overrides: [+sweep/tab_s1=res10]}
  s1_res40: {script: labels, overrides: [+sweep/tab_s1=res40]}
  s1_k1: {script: labels, overrides: [+sweep/tab_s1=k1]}
  s1_k5: {script: labels, overrides: [+sweep/tab_s1=k5]}
  s1_k25: {script: labels, overrides: [+sweep/tab_s1=k25]}
  s1_eps1: {script: labels, overrides: [+sweep/tab_s1=eps1]}
  s1_eps5: {script: labels, overrides: [+sweep/tab_s1=eps5]}
  s1_eps20: {script: labels, overrides: [+sweep/tab_s1=eps20]}
  s1_eps100: {script: labels, overrides: [+sweep/tab_s1=eps100]}
  gt: {overrides: ["+exp=demo"]}
  naive_single: {overrides: ["+exp=[demo,naive_single]"], folder: "${data_root}/runs/cpu_naive_single"}
  naive_multi: {overrides: ["+exp=[demo,naive_multi]"], folder: "${data_root}/runs/cpu_naive_multi"}
  singletrip: {overrides: ["+exp=[demo,singletrip]"], folder: "${data_root}/runs/cpu_singletrip"}
  multitrip: {overrides: ["+exp=[demo,multitrip]"], folder: "${data_root}/runs/cpu_multitrip"}
  ablation_tau30: {overrides: ["+exp=[demo,ablation/r2_tau30]"], folder: "${data_root}/runs/cpu_ablation_tau30"}
  ablation_render_dir: {overrides: ["+exp=[demo,ablation/r3_render_dir]"]}
  ablation_pv_seg: {overrides: ["+exp=[demo,ablation/r4_pv_seg]"], folder: "${data_root}/runs/cpu_ablation_pv_seg"}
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
tab_s1:  # default: 20 px/m, dilation 15 px, eps_1 0.25 px = 1.25 cm (the reference's; the paper says 5 cm)
  - {label: default, run: labels_single}
  - {group: "Resol. [px/m]", label: "5", run: s1_res5}
  - {group: "Resol. [px/m]", label: "10", run: s1_res10}
  - {group: "Resol. [px/m]", label: "40", run: s1_res40}
  - {group: Kernel size, label: "1", run: s1_k1}
  - {group: Kernel size, label: "5", run: s1_k5}
  - {group: Kernel size, label: "25", run: s1_k25}
  - {group: "eps_1 [cm]", label: "1", run: s1_eps1}
  - {group: "eps_1 [cm]", label: "5", run: s1_eps5}
  - {group: "eps_1 [cm]", label: "20", run: s1_eps20}
  - {group: "eps_1 [cm]", label: "100", run: s1_eps100}
fig5:
  - {label: Single-trip, run: labels_single}
  - {label: Multi-trip, run: labels_multi}
fig7:
  # 15 training trips of 11 keyframes: 5 / 10 / 25 / 50 % take 1 / 2 / 4 / 8 trips (6.7 / 13 / 27 / 53 %)
  fractions: [0.05, 0.1, 0.25, 0.5, 1.0]
  pretrain: multitrip
  semisup: ["+exp=[demo,semisup]"]
  gt_only: ["+exp=[demo,gt_fraction]"]
  gt_full_run: gt
  base_epochs: 14
  scale_epochs: true
  base_checkpoint_every: 7  # 2 epoch files per run (plus last.pt)
