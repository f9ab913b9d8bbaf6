# One GPU per job on Slurm (hydra-submitit-launcher, extra `slurm`): label-generation shards
# (segmentation and reconstruction run on CUDA) and one-GPU training runs of a sweep. A
# multirun becomes one Slurm job array with at most array_parallelism jobs running at once:
#   python scripts/make_pseudolabels.py -m hydra/launcher=slurm_gpu labels.num_shards=64 'labels.shard=range(64)'
# partition / account / qos: PMT_SLURM_PARTITION / PMT_SLURM_ACCOUNT / PMT_SLURM_QOS (unset:
# the cluster's defaults) or hydra.launcher.partition=... on the command line. Jobs run in
# the submission directory with its environment (sbatch exports it), so data_root must lie
# on a filesystem every node mounts. docs/scaleout.md has the details.
defaults:
  - submitit_slurm

partition: ${oc.env:PMT_SLURM_PARTITION,null}
account: ${oc.env:PMT_SLURM_ACCOUNT,null}
qos: ${oc.env:PMT_SLURM_QOS,null}
nodes: 1
tasks_per_node: 1  # the scripts use one device per process (DDP training: torchrun, docs/scaleout.md)
gpus_per_node: 1
cpus_per_task: 8  # image decoding, the loader's workers
mem_gb: 64
timeout_min: 240  # per job: size the shards so that one fits
# On a timeout submitit requeues the job with the same arguments. That is safe here: label
# generation skips finished groups and resumes a reconstruction from its checkpoint, and
# training resumes from <train.log_dir>/checkpoints/last.pt (train.resume).
max_num_timeout: 3
array_parallelism: 32
setup:  # lines of the batch script before srun; site setup (modules, environments): docs/scaleout.md
  - export OMP_NUM_THREADS=$SLURM_CPUS_PER_TASK
  - export PYTHONUNBUFFERED=1
