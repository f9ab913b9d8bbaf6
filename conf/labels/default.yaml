# Sharding of pseudo-label generation over reconstruction groups, and how one process overlaps its
# stages (schema mapping.labels.pipeline:LabelsConfig). A parallel run:
#   python scripts/make_pseudolabels.py -m hydra/launcher=joblib labels.num_shards=2 labels.shard=0,1
defaults:
  - labels_schema
  - _self_
