# @package _global_
# GT-only twin of +exp=semisup (paper Fig. 7, the supervised curve): MapTRv2 trained from scratch
# on the GT of a fraction of the training trips (data.gt_fraction; whole trips, seeded by
# data.subset_seed, nested: 5 % lies inside 10 %; mapping.train.subset), the recipe of +exp=gt.
#   python scripts/train.py -m +exp=gt_fraction data.gt_fraction=0.01,0.05,0.1,0.25,0.5,1.0
defaults:
  - /exp/gt
  - _self_
train:
  name: gt_f${data.gt_fraction}
data:
  gt_fraction: 0.1
