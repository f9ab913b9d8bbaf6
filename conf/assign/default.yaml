# Mask-aware hybrid one-to-one / one-to-many assignment (schema mapping.train.assign:AssignConfig).
defaults:
  - assign_schema
  - _self_

mask_aware: true  # false: plain one-to-one Hungarian on c_o2o
cost:  # c_o2o = 2 focal + 1 point L1 (permutation-invariant) + 10 rendered Dice (MapVR)
  cls_weight: 2.0
  pts_weight: 1.0
  dice_weight: 10.0
  focal_alpha: 0.25
  focal_gamma: 2.0
  dice_shape: [128, 64]  # rows along x, cols along y
  tau_line: 2.0  # squared pixels
  tau_polygon: 4.0
cost_scale: 10000.0  # integer cost units per unit of cost (Hungarian and CP-SAT share them)
max_subset_size: 4
candidates_per_subsegment: 3  # 0: every label of the class
max_label_distance_m: 5.0  # .inf in YAML, inf on the command line: no spatial bound
cap_o2o_of_splittable: true  # false: the reference implementation's uncapped program
use_relaxation_bound: true  # false: the whole program goes to CP-SAT (slow; for comparison)
enumeration_limit: 64  # exact search over the subsets the bound leaves (Hungarian completions); 0: CP-SAT
deterministic_time_limit: 1.0
time_limit_s: 2.0
num_threads: 4
