# CPU-only jobs on Ray (see ray_gpu.yaml): post-processing sweeps, evaluation, recon=cpu labels.
#   python scripts/make_pseudolabels.py -m hydra/launcher=ray_cpu recon=cpu labels.num_shards=4 'labels.shard=range(4)'
defaults:
  - ray_gpu

ray:
  remote:
    num_gpus: 0
    num_cpus: 2
