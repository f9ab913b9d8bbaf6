# report=bench_gpu's whole GPU sequence on a CPU in minutes (tests/test_report_session.py, by hand):
# the tiny world (2 locations), the tiny reconstruction at 1 epoch, 1-epoch training, 2 seeds, label
# runs in 2 shards, one boundary row, Fig. 7 at 50 / 100 % (seed 0). The numbers mean nothing; the plan (GT's seeds
# first, then the label runs), the seeds, the deadline, the summaries and the archive round trip are bench_gpu's.
#   PRESET=bench_smoke PMT_DATA_ROOT=/tmp/bench_smoke bash scripts/gpu_session.sh report
defaults:
  - bench_gpu
  - _self_

name: bench_smoke
summaries_dir: docs/results/bench_smoke/runs  # ignored by git; travels with the working tree like bench_gpu's
parallel: 2
estimate_scale: 0.05  # bench_gpu's estimates are GPU minutes; here each run takes ~1 min
seeds: [0, 1]
common:
  - world=tiny
  - world.locations.count=2
  - world.locations.val_count=1
  - recon=tiny
  - recon.epochs=1
  - recon.group_distance=60.0  # the tiny world's trips never come within the default 20 m
  - device=cpu
  - data_root=${data_root}
train_common:
  - train.epochs=1
  - train.batch_size=2
  - train.eval_batch_size=4
  - train.checkpoint_every=1
  - data.min_coverage=0.0  # tiny-world labels cover ~13 % of the range: every tau_m would drop them all
  - model.decoder.layers=1
runs:
  labels_single: {shards: 2, estimate_s: 1}
  labels_multi: {shards: 2, estimate_s: 1}
exclude: [bdry_former, bdry_dice5, bdry_no_pv, bdry_hungarian]
tab_boundary:
  - {label: "Multi-trip: MapTRv2 (naive)", run: naive_multi}
  - {label: "Multi-trip: PseudoMapTrainer", run: multitrip}
  - {label: "- rendered Dice loss (weight 0)", run: bdry_no_dice}
fig7:
  fractions: [0.5, 1.0]  # 1 and 2 of the 2 training trips
  base_epochs: 1
  base_checkpoint_every: 1
  seeds: [0]  # one seed: the round trip of the pre-training checkpoint is what is tested
claims:
  - {label: "PseudoMapTrainer improves on naive multi-trip training", run: multitrip, baseline: naive_multi, paper: "13.2 vs 10.5 (+2.7)"}
  - {label: "GT row reaches 60 %", run: gt, threshold: 0.6}
  - {label: "Multi-trip labels cover more of the range", run: labels_multi, baseline: labels_single, cls: coverage}
  - {label: "Pre-training helps at 50 % GT", run: semisup_f0.5, baseline: gt_f0.5}
