# @package _global_
# PseudoMapTrainer on single-trip pseudo-labels (paper Tab. 2, and Tab. 3's last row): the mask-aware
# hybrid one-to-one / one-to-many assignment (CP-SAT) and mask-aware losses, samples of BEV coverage
# >= 30 % (tau_m; the mask-aware method uses the low-coverage samples the naive baseline must drop).
# Labels: data.label_store=auto, the store mapping.labels.pipeline builds from the run's recon /
# segmenter / post configs (single-trip here), reused once complete. The recon preset is the group's
# choice: the default is the GPU one; on a CPU add recon=cpu (scripts/train.py).
#   python scripts/train.py +exp=singletrip
#   python scripts/train.py "+exp=[demo,singletrip]" recon=cpu train.name=cpu_singletrip   # CPU, tiny model
# Every method switch is set here (not left to the defaults), so composing after another experiment
# (e.g. demo's CPU training settings) gives exactly this method.
train:
  name: singletrip
  loss:
    dice_weight: 15.0  # MapVR rendered Dice of each prediction against the union of its labels ...
    dice_masked: true  # ... over observed cells only
    dir_mode: self  # MapVR's self-supervised direction loss
    dir_weight: 0.002
    bev_masked: true  # BEV seg over observed cells only
    cls_exclude_masked: true  # no "background" focal loss for fully masked, unmatched predictions
    pv_weight: 10.0  # PV seg from the segmenter's images (the reference's weight)
data:
  targets: pseudo
  label_store: auto
  min_coverage: 0.3
  pv_targets: labels  # the segmenter's road classes, max-pooled to the feature stride ...
  pv_labels: segmenter  # ... as label generation saw them (cached segmentations)
recon:
  multi_trip: false
assign:
  mask_aware: true
  cost:
    dice_weight: 10.0  # c_o2o with MapVR's rendered-mask Dice
