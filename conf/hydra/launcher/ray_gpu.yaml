# One GPU per job on Ray (hydra-ray-launcher, extra `ray`): one multi-GPU machine, or a Ray
# cluster this process can reach. Ray gives each job its own GPU (CUDA_VISIBLE_DEVICES), so
# device=auto is that GPU; the joblib launcher, by contrast, would put every job on GPU 0.
#   python scripts/make_pseudolabels.py -m hydra/launcher=ray_gpu labels.num_shards=8 'labels.shard=range(8)'
# ray.init finds its cluster in this order: RAY_ADDRESS, ray.init.address (e.g.
# hydra.launcher.ray.init.address=auto), an instance `ray start` began on this machine; with
# none it starts a local one. On a cluster, pass absolute paths on a shared filesystem for
# data_root and hydra.sweep.dir (jobs run in the workers' own directories and environments).
defaults:
  - ray

ray:
  init:
    address: null
    # The plugin otherwise passes a 75 MB object store, which ray.init refuses when it
    # connects to a running cluster; null lets Ray size it (locally) or keeps the cluster's.
    object_store_memory: null
  remote:
    num_gpus: 1
    num_cpus: 8
    max_calls: 1  # a fresh worker process per job: the job's CUDA memory (torch, warp) goes with it
