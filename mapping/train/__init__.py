"""Training of the online map model.

config (schemas of the `data` and `train` groups), dataset (+ targets, camera_targets,
augment: keyframes -> Batch), matching (Hungarian and mask-aware assigners over costs /
assign), losses, trainer (loop, checkpoints, logs, report), evaluation (decoding + Chamfer
AP), ddp (torch.distributed), run (assembles a run from typed configs), progress (tqdm bars),
summary (the lines a run ends with), inference (a checkpoint over a split: scripts/predict.py).
"""
