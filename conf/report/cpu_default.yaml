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
# Tables, Tab. S1's variants and Fig. 5 / 7's layout are the gpu preset's (defaults below);
# this file swaps the device, the reconstruction and the training recipe, and names the
# existing run folders.
defaults:
  - gpu
  - _self_

name: cpu_default
parallel: 1  # two cores: one run at a time
common:
  - device=cpu
  - recon=cpu
  - data_root=${data_root}
train_common: []  # the demo recipe comes with +exp=demo in each run's overrides
runs:
  gt: {overrides: ["+exp=demo"]}
  naive_single: {overrides: ["+exp=[demo,naive_single]"], folder: "${data_root}/runs/cpu_naive_single"}
  naive_multi: {overrides: ["+exp=[demo,naive_multi]"], folder: "${data_root}/runs/cpu_naive_multi"}
  singletrip: {overrides: ["+exp=[demo,singletrip]"], folder: "${data_root}/runs/cpu_singletrip"}
  multitrip: {overrides: ["+exp=[demo,multitrip]"], folder: "${data_root}/runs/cpu_multitrip"}
  ablation_tau30: {overrides: ["+exp=[demo,ablation/r2_tau30]"], folder: "${data_root}/runs/cpu_ablation_tau30"}
  ablation_render_dir: {overrides: ["+exp=[demo,ablation/r3_render_dir]"]}
  ablation_pv_seg: {overrides: ["+exp=[demo,ablation/r4_pv_seg]"], folder: "${data_root}/runs/cpu_ablation_pv_seg"}
fig7:
  semisup: ["+exp=[demo,semisup]"]
  gt_only: ["+exp=[demo,gt_fraction]"]
  base_epochs: 14
  base_checkpoint_every: 7  # 2 epoch files per run (plus last.pt)
