# @package _global_
# The data of a run: the synthetic world of the `world` group (simulated under data_root on first use).
defaults:
  - /source/source_schema@source
  - _self_
source:
  kind: synthetic
