# The paper's claims at benchmark scale on one GPU (issue 20): world=bench (24 train / 4 val locations,
# 84 trips of 10 s, 1764 keyframes), pseudo-labels with the reference reconstruction (recon=default),
# the tiny model with the pilot's recipe, every Tab. 2 / Tab. 3 / boundary row over 3 seeds, Fig. 7
# over 2, and the claims table (paired differences across seeds, verdict rule in the report).
#
#   python scripts/report.py report=bench_gpu      # any machine: tables + figures from the committed summaries
#                                                  # (docs/results/bench_gpu/runs), missing runs listed
#   bash scripts/gpu_session.sh report             # a GPU job: prepare, resume, run until its deadline, pack
#
# Recipe (chosen from the pilot of issue 20: +exp=demo, batch 16, lr 3e-3, 40 epochs -> 67.5 % GT val mAP,
# 66.1 % at epoch 30 of that schedule): the same at 30 epochs, whose schedule anneals by epoch 30, so GT
# should land near 66 % (>= 60 % asked; the claims table checks it). If the GT row misses 60 %, set
# train.epochs=40 (the pilot's measured run) and re-plan: every run gets a new folder.
# Runs write a checkpoint every 5 epochs (a cut run loses <= 5 epochs; epoch files stay 6 a run).
#
# GPU plan (estimates from measured numbers: the pilot of issue 20 on an H200 and RESULTS.md; the report
# prints each run's real minutes, report.estimate_scale rescales the estimates below once runs have shown them;
# an H100 is assumed no faster than the H200 the pilot ran on):
# - fresh machine: the warp call (bundle unpacking) ~1 min, then `prepare`: simulation 82 s (pilot, H200; a
#   fresh machine also compiles the warp kernels) and, once a label run is next, the segmentation cache of the
#   84 trips (~20 k images at ~0.1 s an image on one core, 14 processes: ~2.5 min) + unpacking .bench/;
# - GT row (tier -1, first): 3 seeds side by side, 30 epochs: ~180 s alone (the pilot's 40 in ~240 s with 12
#   loader workers), ~250 s side by side: one report job after the warp call;
# - labels_single ~400 s (pilot: 80 of 84 groups in 380 s, 4 shards, one H200); labels_multi ~540 s (28 groups
#   of 3 trips; the CPU's multi / single ratio on the default world is 1.36). Label runs resume by group (a cut
#   one loses no finished group), so their estimate_s is the least useful time (120 s), not their length;
# - training, 4 runs side by side (a run's estimate_s): mask-aware runs x1.5 (the tiny model's assignment is
#   host work); naive single trains on 17.5 % of the keyframes (tau_m 0.5), naive / PMT multi on 76 %
#   (coverage estimate); Fig. 7 runs ~ a GT run (equal steps), equal-steps controls add the pre-training's
#   steps (~440 s).
# Sum of estimates / 4 side by side: GT ~4 min, the labels ~16 min, Tab. 2's other rows (12 runs) ~11 min,
# Tab. 3's other rows (9) ~11 min, the boundary rows (15) ~19 min, Fig. 7 (28) ~37 min: ~100 min of GPU time
# plus ~4-5 min a fresh machine, i.e. 4-5 sessions of ~30 min (report=bench_gpu_realistic: ~2 more).
# Order: GT's 3 seeds, the label runs, Tab. 2's rows seed by seed (every row's seed 0, then 1, then 2), Tab. 3,
# boundaries, Fig. 7. The exact GPU calls, their carried folders and sizes: `intro` below (the README's How to run).
defaults:
  - report_schema
  - _self_

name: bench_gpu
runs_dir: ${data_root}/report
summaries_dir: docs/results/bench_gpu/runs  # committed; shared with report=bench_gpu_realistic
run_missing: false  # rebuild from what exists; the GPU phase runs with report.run_missing=true and a deadline
parallel: 4  # training runs side by side on the one GPU (16 host cores: 4 x (1 + 3 loader workers))
seeds: [0, 1, 2]
resume_hint: "on a GPU machine `bash scripts/gpu_session.sh report` (carry .bench/, the last job's archives; How to run, above)"
intro: |
  The paper's claims at benchmark scale (issue 20): world=bench (24 train / 4 geographically disjoint val
  locations, 84 trips of 10 s, 1764 keyframes; coverage designed and checked on the CPU: coverage.md),
  pseudo-labels with the reference reconstruction, the tiny model with the pilot's recipe (batch 16,
  lr 3e-3, 30 epochs), 3 seeds for every Tab. 2 / Tab. 3 / boundary row and 2 for Fig. 7. The plan, with
  each phase's estimated GPU time: conf/report/bench_gpu.yaml. The boundary study's CPU evidence (what each
  recipe does to a perfect model, the fixed single-piece match): boundaries.md.

  **How to run** (the lead's GPU sessions: one call <= 10 min, a job ~9 min, a machine lost after ~30 s idle,
  <= 64 MiB of working tree + carried folders a call, <= 8 files of <= 16 MiB back). Once, in the checkout
  that runs (all three folders are ignored by git):
  `mkdir -p .gpu .gpu_extras .bench && cp -r /work/shared/gpu/{warp,setup.sh} .gpu/ && cp -r /work/shared/gpu/{extras,setup.sh} .gpu_extras/`.
  Calls of a session, in order (data stays at PMT_DATA_ROOT=/tmp/d, outside the tree, while the machine is warm):
  1. fresh machine: `bash scripts/gpu_session.sh report_warp`, carry `[".gpu"]` only (59.3 MiB + the tree,
     3.9 MiB after the merge of 2026-12-20: < 1 MiB to spare, so nothing else fits; check with
     `git ls-files -z | xargs -0 du -cb | tail -1` + 62230120 <= 67108864 bytes), timeout 300: unpacks warp
     (~1 min), prints the card and warp's version.
  2. right after (< 30 s): `bash scripts/gpu_session.sh report`, carry `[".gpu_extras", ".bench"]` (19.7 MiB +
     the tree + .bench/, the files the session's last job returned; keep the sum <= 64 MiB: `du -cb .gpu_extras
     .bench | tail -1`), timeout 600. It runs prepare (world, segmentations when a label run is next), unpack
     (.bench/ back under /tmp/d), scripts/report.py with run_missing and a deadline (BUDGET_S=540 s of wall clock
     for the job, PACK_S=60 kept for packing), pack ($OUT: `labels-*.tar.xz` ~2.5 MB a store, `runs-*.tar` the
     checkpoints of cut runs and of pre-training runs Fig. 7 still needs, `results.tgz`), then prints the
     finished / missing runs and the claims table.
  3. after every call: in the checkout, `tar xzf <files_at>/results.tgz` (this folder, its runs/ summaries, the
     job's logs in .bench_logs/), `rm -rf .bench && mkdir .bench && cp <files_at>/labels-* <files_at>/runs-* .bench/`
     (what is absent is fine), `git add docs/results/bench_gpu && git commit`.
  4. while the machine is warm, repeat call 2 with carry `[]` (the bundles are unpacked and the data sits on
     that machine; unpack keeps newer files): each further call ~9 min. If the machine was lost, start again
     at call 1 (the next call 2 carries `.bench/`).
  GPU time per call (estimates, H200-measured inputs): call 1 ~1 min; the first call 2 (fresh) ~9 min: world
  ~1.5-2.5 min, then GT's 3 seeds side by side (~250 s; a cut run resumes from its last 5-epoch checkpoint);
  the next call 2 ~9 min: segmentations ~2.5 min, then labels_single (~400 s: cut by the deadline, it resumes
  by group). So ~20 GPU-minutes buy calls 1, 2, 2: the seeded GT row (Tab. 2 row 1, the 60 % claim) and most
  of the single-trip labels. The next session starts at call 1 with `.bench/` holding that job's archives:
  labels_single ends, labels_multi (~9 min), then Tab. 2's rows seed by seed (~11 min), and so on (plan:
  conf/report/bench_gpu.yaml's comments); `python scripts/report.py report=bench_gpu` on any machine rebuilds
  this page from the committed summaries and lists what is missing.
common:
  - world=bench
  - device=cuda
  - recon=default
  - data_root=${data_root}
train_common:
  - train.epochs=30
  - train.batch_size=16
  - train.checkpoint_every=5
  - data.num_workers=3
runs:
  labels_single: {script: labels, shards: 4, estimate_s: 120}
  labels_multi: {script: labels, overrides: [recon.multi_trip=true], shards: 4, estimate_s: 120}
  # Tab. 2 (tier 0). The GT row goes first (tier -1: before the label runs, which it does not need), so a
  # session cut short still has a seeded GT row (its 3 seeds side by side in the first report job)
  gt: {overrides: ["+exp=[demo,gt]"], estimate_s: 250, tier: -1}
  naive_single: {overrides: ["+exp=[demo,naive_single]"], after: [labels_single], estimate_s: 60}
  singletrip: {overrides: ["+exp=[demo,singletrip]"], after: [labels_single], estimate_s: 370}
  naive_multi: {overrides: ["+exp=[demo,naive_multi]"], after: [labels_multi], estimate_s: 190}
  multitrip: {overrides: ["+exp=[demo,multitrip]"], after: [labels_multi], estimate_s: 280}
  # Tab. 3's other rows (tier 1; rows 1 and 5 are naive_single and singletrip)
  ablation_tau30: {overrides: ["+exp=[demo,ablation/r2_tau30]"], after: [labels_single], estimate_s: 245, tier: 1}
  ablation_render_dir: {overrides: ["+exp=[demo,ablation/r3_render_dir]"], after: [labels_single], estimate_s: 320, tier: 1}
  ablation_pv_seg: {overrides: ["+exp=[demo,ablation/r4_pv_seg]"], after: [labels_single], estimate_s: 330, tier: 1}
  # The boundary study (tier 2): multi-trip PseudoMapTrainer with one component changed each. bdry_former is
  # the program before the single-piece fix (mapping.train.assign.masked_o2o; docs/results/bench_gpu/boundaries.md)
  bdry_former: {overrides: ["+exp=[demo,multitrip]", assign.single_piece_o2m=false], after: [labels_multi], estimate_s: 280, tier: 2}
  bdry_no_dice: {overrides: ["+exp=[demo,multitrip]", train.loss.dice_weight=0.0], after: [labels_multi], estimate_s: 260, tier: 2}
  bdry_dice5: {overrides: ["+exp=[demo,multitrip]", train.loss.dice_weight=5.0], after: [labels_multi], estimate_s: 280, tier: 2}
  bdry_no_pv: {overrides: ["+exp=[demo,multitrip]", train.loss.pv_weight=0.0], after: [labels_multi], estimate_s: 270, tier: 2}
  bdry_hungarian: {overrides: ["+exp=[demo,multitrip]", assign.mask_aware=false], after: [labels_multi], estimate_s: 230, tier: 2}
tab1:
  - {label: Single-trip, run: labels_single}
  - {label: Multi-trip, run: labels_multi}
fig5:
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
tab_boundary:
  - {label: "Multi-trip: MapTRv2 (naive)", run: naive_multi}
  - {label: "Multi-trip: PseudoMapTrainer (Dice 15, PV 10, mask-aware)", run: multitrip}
  - {label: "- single-piece one-to-many matches (the program before the fix)", run: bdry_former}
  - {label: "- rendered Dice loss (weight 0)", run: bdry_no_dice}
  - {label: "rendered Dice loss weight 5", run: bdry_dice5}
  - {label: "- PV segmentation loss (weight 0)", run: bdry_no_pv}
  - {label: "- mask-aware assignment (Hungarian; masked losses kept)", run: bdry_hungarian}
fig7:
  # 24 training locations x 3 trips = 72 trips of 21 keyframes: 5 / 10 / 25 / 50 % take 4 / 8 / 18 / 36 trips
  fractions: [0.05, 0.1, 0.25, 0.5, 1.0]
  pretrain: multitrip
  gt_full_run: gt
  # the recipe of the pre-training and GT rows (+exp=demo: the tiny model, 30 queries): a fine-tuning run must
  # build the model its checkpoint holds (the schema's default model does not fit; the session test found it)
  semisup: ["+exp=[demo,semisup]"]
  gt_only: ["+exp=[demo,gt_fraction]"]
  base_epochs: 30  # each fine-tuning / GT-only run: round(30 / fraction) epochs, about the steps of a full run
  scale_epochs: true
  base_checkpoint_every: 5
  equal_steps_control: true
  seeds: [0, 1]
  estimate_s: 250
  control_estimate_s: 440
  tier: 3
claims:
  # Tab. 2 (full-range val mAP)
  - {label: "Multi-trip labels beat single-trip ones (naive MapTRv2)", run: naive_multi, baseline: naive_single, paper: "10.5 vs 6.7 (+3.8)"}
  - {label: "PseudoMapTrainer improves on naive single-trip training", run: singletrip, baseline: naive_single, paper: "8.2 vs 6.7 (+1.5)"}
  - {label: "PseudoMapTrainer improves on naive multi-trip training", run: multitrip, baseline: naive_multi, paper: "13.2 vs 10.5 (+2.7)"}
  - {label: "PseudoMapTrainer: multi-trip beats single-trip", run: multitrip, baseline: singletrip, paper: "13.2 vs 8.2 (+5.0)"}
  - {label: "GT training stays ahead of pseudo-labels", run: gt, baseline: multitrip, paper: "25.4 vs 13.2 (+12.2)"}
  - {label: "GT row reaches 60 % (issue 20's bar, not the paper's)", run: gt, threshold: 0.6, paper: "-"}
  # Tab. 3 (single-trip ablation chain)
  - {label: "Naive training suffers from tau_m 30 % (row 1 over row 2)", run: naive_single, baseline: ablation_tau30, paper: "6.7 vs 5.3 (+1.4)"}
  - {label: "Rendering & direction losses help (row 3 over 2)", run: ablation_render_dir, baseline: ablation_tau30, paper: "6.1 vs 5.3 (+0.8)"}
  - {label: "PV segmentation w/o projection helps (row 4 over 3)", run: ablation_pv_seg, baseline: ablation_render_dir, paper: "6.4 vs 6.1 (+0.3)"}
  - {label: "Mask-aware assignment & loss help (row 5 over 4)", run: singletrip, baseline: ablation_pv_seg, paper: "8.2 vs 6.4 (+1.8)"}
  - {label: "... most on boundaries (row 5 over 4, boundary AP)", run: singletrip, baseline: ablation_pv_seg, cls: boundary, paper: "8.3 vs 4.7 (+3.6)"}
  - {label: "Mask-aware multi-trip training keeps boundaries (boundary AP over naive)", run: multitrip, baseline: naive_multi, cls: boundary, paper: "17.4 vs 14.5 (+2.9)"}
  - {label: "The single-piece fix helps boundaries (boundary AP over the former program)", run: multitrip, baseline: bdry_former, cls: boundary, paper: "- (this benchmark's fix)"}
  # Tab. 1 / Fig. 5 (label runs: deterministic, one number each)
  - {label: "Multi-trip labels beat single-trip ones on the full range", run: labels_multi, baseline: labels_single, paper: "10.3 vs 4.9 (+5.4)"}
  - {label: "... but not on the observed area", run: labels_single, baseline: labels_multi, metric: observed, paper: "18.8 vs 18.1 (+0.7)"}
  - {label: "Multi-trip labels cover more of the range (mean m, train)", run: labels_multi, baseline: labels_single, cls: coverage, paper: "65.5 vs 40.0 %"}
  # Fig. 7 (the paper: pre-training helps, "particularly in low-label regimes"; numbers in the figure only)
  - {label: "Pre-training helps at 5 % GT", run: semisup_f0.05, baseline: gt_f0.05, paper: "gain (figure)"}
  - {label: "... beyond the equal-total-steps control at 5 %", run: semisup_f0.05, baseline: gt_steps_f0.05, paper: "-"}
  - {label: "... beyond the equal-total-steps control at 10 %", run: semisup_f0.1, baseline: gt_steps_f0.1, paper: "-"}
  - {label: "... beyond the equal-total-steps control at 100 %", run: semisup_f1, baseline: gt_steps_f1, paper: "gain (figure)"}
