# The full set of runs on one GPU (H100 / H200) in a few hours: the default world (the synthetic
# benchmark: 5 train + 1 val locations, 15 + 3 trips, 165 + 33 keyframes), pseudo-labels with the
# reference reconstruction (recon=default: 5 cm surfels), and the tiny model with the demo's
# recipe (conf/exp/demo.yaml: the only setting measured to learn on this world; batch 1, lr 3e-3,
# decoder of 2 layers x 30 queries, BEV at 1 m), trained 48 epochs (7920 steps) per run.
#   python scripts/report.py report=gpu
#   python scripts/report.py report=gpu "report.train_common=[model=r50,data.image_scale=2.0]"  # another model
# Budget (estimated from measured parts; the preset has not run end to end on a GPU): label generation
# ~10-20 min (36 groups of ~200 images x 2 epochs; the reconstruction step runs 92 it/s at 2 M surfels
# on an H100, RESULTS.md, plus BEV + post; Tab. S1's 10 variants re-render / re-post only), then 22
# training runs, 6 side by side (`parallel`): 17 of ~7920 steps and Fig. 7's 5 equal-steps controls
# of ~7920 + the pre-training's steps. The tiny model's step is host-bound: 121-190 ms with seven
# runs side by side on an H100 (16 cores) against 79-103 ms for the mask-aware multi-trip run alone
# on an H200 (docs/perf/train_results.md), so ~16-25 min per run and four waves (Fig. 7's runs wait
# for multitrip) ~1.3-1.8 h; about 1.5-2 h in all (one run at a time: ~4.5-5 h).
# Tab. 1 / S1 read the val keyframes (paper: validation set), Fig. 5 the train ones.
defaults:
  - report_schema
  - _self_

name: gpu
runs_dir: ${data_root}/report
parallel: 6  # training runs side by side on the one GPU (label runs always alone, first)
common:
  - device=cuda
  - recon=default
  - data_root=${data_root}
train_common:
  - train.epochs=48
  - train.checkpoint_every=8  # 6 epoch files per run, not 48
  - train.batch_size=1
  - train.lr=3.0e-3
  - train.warmup_iters=30
  - train.backbone_lr_mult=1.0
  - train.loss.pts_weight=5.0
  - assign.cost.pts_weight=5.0
  - model.view.bev_resolution=1.0
  - model.decoder.layers=2
  - model.decoder.num_queries=30
  - model.decoder.dropout=0.0
  - data.num_workers=2  # x 6 runs side by side: 18 processes on a 16-core host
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
  # 15 training trips of 11 keyframes: 5 / 10 / 25 / 50 % take 1 / 2 / 4 / 8 trips (6.7 / 13 / 27 / 53 %);
  # 1 % would be one trip as well
  fractions: [0.05, 0.1, 0.25, 0.5, 1.0]
  pretrain: multitrip
  gt_full_run: gt
  base_epochs: 48  # each fine-tuning / GT-only run: round(48 / fraction) epochs, ~7920 optimiser steps
  scale_epochs: true
  base_checkpoint_every: 8
  equal_steps_control: true  # GT-only runs that also train the pre-training's steps (gt_steps_f<f>)
