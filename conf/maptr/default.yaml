# MapTRv2 info files from pseudo-labels (train) and the map expansion's GT (val):
#   python scripts/export_maptr.py +nuscenes=default +maptr=default maptr.label_store=... maptr.out_dir=...
defaults:
  - maptr_schema
  - _self_
label_store: ???
out_dir: ???
min_coverage: 0.3  # tau_m of single-trip mask-aware training (REFERENCE.md); 0.5 for multi-trip / naive
data_prefix: ${nuscenes.dataroot}
