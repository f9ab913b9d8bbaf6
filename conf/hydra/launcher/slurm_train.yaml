# One-GPU training runs on Slurm, one job per run of a sweep (ablations, GT fractions):
#   python scripts/train.py -m hydra/launcher=slurm_train +exp=gt,naive_single,naive_multi
# Each run needs its own train.name (the experiments set one): runs of one name share
# <train.log_dir> and would resume each other. Multi-GPU and multi-node DDP runs go through
# torchrun in a batch script instead (docs/scaleout.md): these jobs start one process each.
defaults:
  - slurm_gpu

cpus_per_task: 16  # data.num_workers loader processes + the main one
mem_gb: 128
timeout_min: 1440  # a requeued run resumes from its last checkpoint
array_parallelism: 8
