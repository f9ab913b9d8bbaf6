# Mask-aware hybrid one-to-one / one-to-many assignment (schema mapping.train.assign:AssignConfig).
defaults:
  - assign_schema
  - _self_

