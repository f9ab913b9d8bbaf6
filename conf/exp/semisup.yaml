# @package _global_
# Semi-supervised training (paper Sec. 4.4, Fig. 7): pre-trained on multi-trip pseudo-labels, then
# fine-tuned on the GT of a fraction of the training trips with +exp=gt_fraction's recipe and subset.
# train.init_from: the pre-trained checkpoint (weights only; fresh optimiser and schedule). Empty:
# scripts/train.py composes semisup.pretrain_exp (+exp=multitrip) with this run's world / model /
# recon / post / device overrides (not data / train / assign: the recipe is the experiment's, plus
# semisup.pretrain_overrides), reuses its finished run (same config) or trains it first.
#   python scripts/train.py -m +exp=semisup data.gt_fraction=0.01,0.05,0.1,0.25,0.5,1.0
#   python scripts/train.py +exp=semisup train.init_from=data/runs/multitrip/checkpoints/last.pt
#   python scripts/train.py "+exp=[demo,semisup]" recon=cpu "semisup.pretrain_exp=[demo,multitrip]"  # CPU
# A multirun over fractions pre-trains in its first job and reuses that run in the others; with a
# parallel launcher, pre-train first (or pass train.init_from) so the jobs do not race.
defaults:
  - /exp/gt_fraction
  - /semisup: semisup_schema
  - _self_
train:
  name: semisup_f${data.gt_fraction}
  init_from: null
semisup:
  pretrain_exp: [multitrip]
  pretrain_overrides: []
