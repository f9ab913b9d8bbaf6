# Root config. Groups are swapped on the command line (world=large); experiments are
# added with +exp=NAME and change only what differs.
defaults:
  - world: default
  - segmenter: synthetic
  - recon: default
  - post: default
  - labels: default
  - model: tiny
  - assign: default
  - data: default
  - train: default
  - source: synthetic  # or nuscenes (conf/source/): which data the scripts open
  - _self_

data_root: ${oc.env:PMT_DATA_ROOT,data}  # relative to the working directory
seed: 0
device: auto  # auto: cuda when present, else cpu
threads: 1  # torch's intra-op CPU threads (1: warp's CPU kernels are serial and the machine is often shared)

hydra:
  job:
    chdir: false
