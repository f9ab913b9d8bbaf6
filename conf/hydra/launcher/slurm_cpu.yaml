# CPU-only jobs on Slurm: post-processing sweeps over cached reconstructions (only the post
# stage reruns), evaluation, label generation of small worlds with recon=cpu. As slurm_gpu
# without GPUs; the partition comes from PMT_SLURM_CPU_PARTITION (unset: the cluster's default).
#   python scripts/make_pseudolabels.py -m hydra/launcher=slurm_cpu recon=cpu labels.num_shards=8 'labels.shard=range(8)'
defaults:
  - slurm_gpu

partition: ${oc.env:PMT_SLURM_CPU_PARTITION,null}
gpus_per_node: null
cpus_per_task: 4
mem_gb: 16
timeout_min: 120
array_parallelism: 64
