name: cpu_default
out_dir: null
runs_dir: data/report
run_missing: true
timeout_s: 0
parallel: 2
common:
- device=cpu
- recon=cpu
- data_root=data
train_common: []
labels_common: []
runs:
  labels_single:
    script: labels
    overrides: []
    folder: null
  labels_multi:
    script: labels
    overrides:
    - recon.multi_trip=true
    folder: null
  s1_res5:
    script: labels
    overrides:
    - +sweep/tab_s1=res5
    folder: null
  s1_res10:
    script: labels
    overrides:
    - +sweep/tab_s1=res10
    folder: null
  s1_res40:
    script: labels
    overrides:
    - +sweep/tab_s1=res40
    folder: null
  s1_k1:
    script: labels
    overrides:
    - +sweep/tab_s1=k1
    folder: null
  s1_k5:
    script: labels
    overrides:
    - +sweep/tab_s1=k5
    folder: null
  s1_k25:
    script: labels
    overrides:
    - +sweep/tab_s1=k25
    folder: null
  s1_eps1:
    script: labels
    overrides:
    - +sweep/tab_s1=eps1
    folder: null
  s1_eps5:
    script: labels
    overrides:
    - +sweep/tab_s1=eps5
    folder: null
  s1_eps20:
    script: labels
    overrides:
    - +sweep/tab_s1=eps20
    folder: null
  s1_eps100:
    script: labels
    overrides:
    - +sweep/tab_s1=eps100
    folder: null
  gt:
    script: train
    overrides:
    - +exp=demo
    folder: null
  naive_single:
    script: train
    overrides:
    - +exp=[demo,naive_single]
    folder: data/runs/cpu_naive_single
  naive_multi:
    script: train
    overrides:
    - +exp=[demo,naive_multi]
    folder: data/runs/cpu_naive_multi
  singletrip:
    script: train
    overrides:
    - +exp=[demo,singletrip]
    folder: data/runs/cpu_singletrip
  multitrip:
    script: train
    overrides:
    - +exp=[demo,multitrip]
    folder: data/runs/cpu_multitrip
  ablation_tau30:
    script: train
    overrides:
    - +exp=[demo,ablation/r2_tau30]
    folder: data/runs/cpu_ablation_tau30
  ablation_render_dir:
    script: train
    overrides:
    - +exp=[demo,ablation/r3_render_dir]
    folder: null
  ablation_pv_seg:
    script: train
    overrides:
    - +exp=[demo,ablation/r4_pv_seg]
    folder: data/runs/cpu_ablation_pv_seg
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
tab_s1:
- label: default
  run: labels_single
  group: ''
- label: '5'
  run: s1_res5
  group: Resol. [px/m]
- label: '10'
  run: s1_res10
  group: Resol. [px/m]
- label: '40'
  run: s1_res40
  group: Resol. [px/m]
- label: '1'
  run: s1_k1
  group: Kernel size
- label: '5'
  run: s1_k5
  group: Kernel size
- label: '25'
  run: s1_k25
  group: Kernel size
- label: '1'
  run: s1_eps1
  group: eps_1 [cm]
- label: '5'
  run: s1_eps5
  group: eps_1 [cm]
- label: '20'
  run: s1_eps20
  group: eps_1 [cm]
- label: '100'
  run: s1_eps100
  group: eps_1 [cm]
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
  base_epochs: 14
  scale_epochs: true
  base_checkpoint_every: 7
  equal_steps_control: true
tab1_split: val
tab_s1_split: val
fig5_split: train
