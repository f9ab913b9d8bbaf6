# nuScenes through nuscenes-devkit (extra `nuscenes`). train_scenes / val_scenes: scene-list
# text files, one scene name per line, e.g. the geographically disjoint split of Lilja et al.:
#   nuscenes.train_scenes=/path/train.txt nuscenes.val_scenes=/path/val.txt
# With neither, the devkit's official split is used (train and val overlap geographically).
defaults:
  - nuscenes_schema
  - _self_
dataroot: ${oc.env:NUSCENES_ROOT,${data_root}/nuscenes}
