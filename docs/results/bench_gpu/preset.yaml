name: bench_gpu
out_dir: null
runs_dir: data/report
run_missing: false
timeout_s: 0
parallel: 4
common:
- world=bench
- device=cuda
- recon=default
- data_root=data
train_common:
- train.epochs=30
- train.batch_size=16
- train.checkpoint_every=5
- data.num_workers=3
labels_common: []
runs:
  labels_single:
    script: labels
    overrides: []
    folder: null
    seeds: null
    shards: 4
    estimate_s: 120.0
    tier: 0
    after: []
  labels_multi:
    script: labels
    overrides:
    - recon.multi_trip=true
    folder: null
    seeds: null
    shards: 4
    estimate_s: 120.0
    tier: 0
    after: []
  gt:
    script: train
    overrides:
    - +exp=[demo,gt]
    folder: null
    seeds: null
    shards: 1
    estimate_s: 250.0
    tier: -1
    after: []
  naive_single:
    script: train
    overrides:
    - +exp=[demo,naive_single]
    folder: null
    seeds: null
    shards: 1
    estimate_s: 60.0
    tier: 0
    after:
    - labels_single
  singletrip:
    script: train
    overrides:
    - +exp=[demo,singletrip]
    folder: null
    seeds: null
    shards: 1
    estimate_s: 370.0
    tier: 0
    after:
    - labels_single
  naive_multi:
    script: train
    overrides:
    - +exp=[demo,naive_multi]
    folder: null
    seeds: null
    shards: 1
    estimate_s: 190.0
    tier: 0
    after:
    - labels_multi
  multitrip:
    script: train
    overrides:
    - +exp=[demo,multitrip]
    folder: null
    seeds: null
    shards: 1
    estimate_s: 280.0
    tier: 0
    after:
    - labels_multi
  ablation_tau30:
    script: train
    overrides:
    - +exp=[demo,ablation/r2_tau30]
    folder: null
    seeds: null
    shards: 1
    estimate_s: 245.0
    tier: 1
    after:
    - labels_single
  ablation_render_dir:
    script: train
    overrides:
    - +exp=[demo,ablation/r3_render_dir]
    folder: null
    seeds: null
    shards: 1
    estimate_s: 320.0
    tier: 1
    after:
    - labels_single
  ablation_pv_seg:
    script: train
    overrides:
    - +exp=[demo,ablation/r4_pv_seg]
    folder: null
    seeds: null
    shards: 1
    estimate_s: 330.0
    tier: 1
    after:
    - labels_single
  bdry_former:
    script: train
    overrides:
    - +exp=[demo,multitrip]
    - assign.single_piece_o2m=false
    folder: null
    seeds: null
    shards: 1
    estimate_s: 280.0
    tier: 2
    after:
    - labels_multi
  bdry_no_dice:
    script: train
    overrides:
    - +exp=[demo,multitrip]
    - train.loss.dice_weight=0.0
    folder: null
    seeds: null
    shards: 1
    estimate_s: 260.0
    tier: 2
    after:
    - labels_multi
  bdry_dice5:
    script: train
    overrides:
    - +exp=[demo,multitrip]
    - train.loss.dice_weight=5.0
    folder: null
    seeds: null
    shards: 1
    estimate_s: 280.0
    tier: 2
    after:
    - labels_multi
  bdry_no_pv:
    script: train
    overrides:
    - +exp=[demo,multitrip]
    - train.loss.pv_weight=0.0
    folder: null
    seeds: null
    shards: 1
    estimate_s: 270.0
    tier: 2
    after:
    - labels_multi
  bdry_hungarian:
    script: train
    overrides:
    - +exp=[demo,multitrip]
    - assign.mask_aware=false
    folder: null
    seeds: null
    shards: 1
    estimate_s: 230.0
    tier: 2
    after:
    - labels_multi
tab1:
- label: Single-trip
  run: labels_single
  group: ''
- label: Multi-trip
  run: labels_multi
  group: ''
tab2:
- label: 'Ground truth: MapTRv2'
  run: gt
  group: ''
- label: 'Single-trip: MapTRv2'
  run: naive_single
  group: ''
- label: 'Single-trip: MapTRv2 + PseudoMapTrainer'
  run: singletrip
  group: ''
- label: 'Multi-trip: MapTRv2'
  run: naive_multi
  group: ''
- label: 'Multi-trip: MapTRv2 + PseudoMapTrainer'
  run: multitrip
  group: ''
tab3:
- label: Baseline (MapTRv2, tau_m = 50 %)
  run: naive_single
  group: ''
- label: + lower tau_m to 30 %
  run: ablation_tau30
  group: ''
- label: + rendering & direction losses
  run: ablation_render_dir
  group: ''
- label: + PV segmentation loss w/o projection
  run: ablation_pv_seg
  group: ''
- label: + mask-aware assignment & loss
  run: singletrip
  group: ''
tab_s1: []
fig5:
- label: Single-trip
  run: labels_single
  group: ''
- label: Multi-trip
  run: labels_multi
  group: ''
fig7:
  fractions:
  - 0.05
  - 0.1
  - 0.25
  - 0.5
  - 1.0
  pretrain: multitrip
  semisup:
  - +exp=[demo,semisup]
  gt_only:
  - +exp=[demo,gt_fraction]
  gt_full_run: gt
  base_epochs: 30
  scale_epochs: true
  base_checkpoint_every: 5
  equal_steps_control: true
  seeds:
  - 0
  - 1
  estimate_s: 250.0
  control_estimate_s: 440.0
  tier: 3
tab_boundary:
- label: 'Multi-trip: MapTRv2 (naive)'
  run: naive_multi
  group: ''
- label: 'Multi-trip: PseudoMapTrainer (Dice 15, PV 10, mask-aware)'
  run: multitrip
  group: ''
- label: '- single-piece one-to-many matches (the program before the fix)'
  run: bdry_former
  group: ''
- label: '- rendered Dice loss (weight 0)'
  run: bdry_no_dice
  group: ''
- label: rendered Dice loss weight 5
  run: bdry_dice5
  group: ''
- label: '- PV segmentation loss (weight 0)'
  run: bdry_no_pv
  group: ''
- label: '- mask-aware assignment (Hungarian; masked losses kept)'
  run: bdry_hungarian
  group: ''
claims:
- label: Multi-trip labels beat single-trip ones (naive MapTRv2)
  run: naive_multi
  baseline: naive_single
  threshold: null
  metric: full
  cls: mean
  paper: 10.5 vs 6.7 (+3.8)
- label: PseudoMapTrainer improves on naive single-trip training
  run: singletrip
  baseline: naive_single
  threshold: null
  metric: full
  cls: mean
  paper: 8.2 vs 6.7 (+1.5)
- label: PseudoMapTrainer improves on naive multi-trip training
  run: multitrip
  baseline: naive_multi
  threshold: null
  metric: full
  cls: mean
  paper: 13.2 vs 10.5 (+2.7)
- label: 'PseudoMapTrainer: multi-trip beats single-trip'
  run: multitrip
  baseline: singletrip
  threshold: null
  metric: full
  cls: mean
  paper: 13.2 vs 8.2 (+5.0)
- label: GT training stays ahead of pseudo-labels
  run: gt
  baseline: multitrip
  threshold: null
  metric: full
  cls: mean
  paper: 25.4 vs 13.2 (+12.2)
- label: GT row reaches 60 % (issue 20's bar, not the paper's)
  run: gt
  baseline: null
  threshold: 0.6
  metric: full
  cls: mean
  paper: '-'
- label: Naive training suffers from tau_m 30 % (row 1 over row 2)
  run: naive_single
  baseline: ablation_tau30
  threshold: null
  metric: full
  cls: mean
  paper: 6.7 vs 5.3 (+1.4)
- label: Rendering & direction losses help (row 3 over 2)
  run: ablation_render_dir
  baseline: ablation_tau30
  threshold: null
  metric: full
  cls: mean
  paper: 6.1 vs 5.3 (+0.8)
- label: PV segmentation w/o projection helps (row 4 over 3)
  run: ablation_pv_seg
  baseline: ablation_render_dir
  threshold: null
  metric: full
  cls: mean
  paper: 6.4 vs 6.1 (+0.3)
- label: Mask-aware assignment & loss help (row 5 over 4)
  run: singletrip
  baseline: ablation_pv_seg
  threshold: null
  metric: full
  cls: mean
  paper: 8.2 vs 6.4 (+1.8)
- label: '... most on boundaries (row 5 over 4, boundary AP)'
  run: singletrip
  baseline: ablation_pv_seg
  threshold: null
  metric: full
  cls: boundary
  paper: 8.3 vs 4.7 (+3.6)
- label: Mask-aware multi-trip training keeps boundaries (boundary AP over naive)
  run: multitrip
  baseline: naive_multi
  threshold: null
  metric: full
  cls: boundary
  paper: 17.4 vs 14.5 (+2.9)
- label: The single-piece fix helps boundaries (boundary AP over the former program)
  run: multitrip
  baseline: bdry_former
  threshold: null
  metric: full
  cls: boundary
  paper: '- (this benchmark''s fix)'
- label: Multi-trip labels beat single-trip ones on the full range
  run: labels_multi
  baseline: labels_single
  threshold: null
  metric: full
  cls: mean
  paper: 10.3 vs 4.9 (+5.4)
- label: '... but not on the observed area'
  run: labels_single
  baseline: labels_multi
  threshold: null
  metric: observed
  cls: mean
  paper: 18.8 vs 18.1 (+0.7)
- label: Multi-trip labels cover more of the range (mean m, train)
  run: labels_multi
  baseline: labels_single
  threshold: null
  metric: full
  cls: coverage
  paper: 65.5 vs 40.0 %
- label: Pre-training helps at 5 % GT
  run: semisup_f0.05
  baseline: gt_f0.05
  threshold: null
  metric: full
  cls: mean
  paper: gain (figure)
- label: '... beyond the equal-total-steps control at 5 %'
  run: semisup_f0.05
  baseline: gt_steps_f0.05
  threshold: null
  metric: full
  cls: mean
  paper: '-'
- label: '... beyond the equal-total-steps control at 10 %'
  run: semisup_f0.1
  baseline: gt_steps_f0.1
  threshold: null
  metric: full
  cls: mean
  paper: '-'
- label: '... beyond the equal-total-steps control at 100 %'
  run: semisup_f1
  baseline: gt_steps_f1
  threshold: null
  metric: full
  cls: mean
  paper: gain (figure)
seeds:
- 0
- 1
- 2
summaries_dir: docs/results/bench_gpu/runs
deadline_s: 0
estimate_scale: 1.0
resume_hint: on a GPU machine `bash scripts/gpu_session.sh report` (carry .bench/,
  the last job's archives; How to run, above)
intro: "The paper's claims at benchmark scale (issue 20): world=bench (24 train /\
  \ 4 geographically disjoint val\nlocations, 84 trips of 10 s, 1764 keyframes; coverage\
  \ designed and checked on the CPU: coverage.md),\npseudo-labels with the reference\
  \ reconstruction, the tiny model with the pilot's recipe (batch 16,\nlr 3e-3, 30\
  \ epochs), 3 seeds for every Tab. 2 / Tab. 3 / boundary row and 2 for Fig. 7. The\
  \ plan, with\neach phase's estimated GPU time: conf/report/bench_gpu.yaml. The boundary\
  \ study's CPU evidence (what each\nrecipe does to a perfect model, the fixed single-piece\
  \ match): boundaries.md.\n\n**How to run** (the lead's GPU sessions: one call <=\
  \ 10 min, a job ~9 min, a machine lost after ~30 s idle,\n<= 64 MiB of working tree\
  \ + carried folders a call, <= 8 files of <= 16 MiB back). Once, in the checkout\n\
  that runs (all three folders are ignored by git):\n`mkdir -p .gpu .gpu_extras .bench\
  \ && cp -r /work/shared/gpu/{warp,setup.sh} .gpu/ && cp -r /work/shared/gpu/{extras,setup.sh}\
  \ .gpu_extras/`.\nCalls of a session, in order (data stays at PMT_DATA_ROOT=/tmp/d,\
  \ outside the tree, while the machine is warm):\n1. fresh machine: `bash scripts/gpu_session.sh\
  \ report_warp`, carry `[\".gpu\"]` only (59.3 MiB + the tree,\n   3.9 MiB after\
  \ the merge of 2026-12-20: < 1 MiB to spare, so nothing else fits; check with\n\
  \   `git ls-files -z | xargs -0 du -cb | tail -1` + 62230120 <= 67108864 bytes),\
  \ timeout 300: unpacks warp\n   (~1 min), prints the card and warp's version.\n\
  2. right after (< 30 s): `bash scripts/gpu_session.sh report`, carry `[\".gpu_extras\"\
  , \".bench\"]` (19.7 MiB +\n   the tree + .bench/, the files the session's last\
  \ job returned; keep the sum <= 64 MiB: `du -cb .gpu_extras\n   .bench | tail -1`),\
  \ timeout 600. It runs prepare (world, segmentations when a label run is next),\
  \ unpack\n   (.bench/ back under /tmp/d), scripts/report.py with run_missing and\
  \ a deadline (BUDGET_S=540 s of wall clock\n   for the job, PACK_S=60 kept for packing),\
  \ pack ($OUT: `labels-*.tar.xz` ~2.5 MB a store, `runs-*.tar` the\n   checkpoints\
  \ of cut runs and of pre-training runs Fig. 7 still needs, `results.tgz`), then\
  \ prints the\n   finished / missing runs and the claims table.\n3. after every call:\
  \ in the checkout, `tar xzf <files_at>/results.tgz` (this folder, its runs/ summaries,\
  \ the\n   job's logs in .bench_logs/), `rm -rf .bench && mkdir .bench && cp <files_at>/labels-*\
  \ <files_at>/runs-* .bench/`\n   (what is absent is fine), `git add docs/results/bench_gpu\
  \ && git commit`.\n4. while the machine is warm, repeat call 2 with carry `[]` (the\
  \ bundles are unpacked and the data sits on\n   that machine; unpack keeps newer\
  \ files): each further call ~9 min. If the machine was lost, start again\n   at\
  \ call 1 (the next call 2 carries `.bench/`).\nGPU time per call (estimates, H200-measured\
  \ inputs): call 1 ~1 min; the first call 2 (fresh) ~9 min: world\n~1.5-2.5 min,\
  \ then GT's 3 seeds side by side (~250 s; a cut run resumes from its last 5-epoch\
  \ checkpoint);\nthe next call 2 ~9 min: segmentations ~2.5 min, then labels_single\
  \ (~400 s: cut by the deadline, it resumes\nby group). So ~20 GPU-minutes buy calls\
  \ 1, 2, 2: the seeded GT row (Tab. 2 row 1, the 60 % claim) and most\nof the single-trip\
  \ labels. The next session starts at call 1 with `.bench/` holding that job's archives:\n\
  labels_single ends, labels_multi (~9 min), then Tab. 2's rows seed by seed (~11\
  \ min), and so on (plan:\nconf/report/bench_gpu.yaml's comments); `python scripts/report.py\
  \ report=bench_gpu` on any machine rebuilds\nthis page from the committed summaries\
  \ and lists what is missing.\n"
label_variant: []
label_variant_required: false
exclude: []
tab1_split: val
tab_s1_split: val
fig5_split: train
