# MapTRv2 info files from pseudo-labels (train) and the map expansion's GT (val):
#   python scripts/export_maptr.py source=nuscenes +maptr=default maptr.label_store=auto maptr.out_dir=...
# label_store: a label store folder, or auto (the store make_pseudolabels.py makes with the same settings)
defaults:
  - maptr_schema
  - _self_
label_store: ???
out_dir: ???
min_coverage: 0.3  # tau_m of single-trip mask-aware training (REFERENCE.md); 0.5 for multi-trip / naive
data_prefix: ${nuscenes.dataroot}
