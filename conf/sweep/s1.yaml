# @package _global_
# The paper's Tab. S1 (pipeline ablation): one multirun job per variant of
# conf/sweep/tab_s1/, each changing one parameter of the default pipeline:
#   BEV resolution 5 / 10 / 40 px/m (default 20): re-renders the BEVs from the stored
#     surfel fields (recon.bev_resolution is not part of the reconstruction's cache key),
#   lane dilation kernel 1 / 5 / 25 px at 20 px/m (default 15): post-processing only,
#   RDP distance step eps_1 = 1 / 5 / 20 / 100 cm (start and step; default 0.25 px =
#     1.25 cm, the reference implementation's): post-processing only.
# Each job writes label_eval.json into its run directory (scripts/make_pseudolabels.py).
#   python scripts/make_pseudolabels.py -m +sweep=s1 recon=cpu
hydra:
  sweeper:
    params:
      +sweep/tab_s1: default,res5,res10,res40,k1,k5,k25,eps1,eps5,eps20,eps100
