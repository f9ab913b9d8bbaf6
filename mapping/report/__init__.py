"""The paper's tables and figures on the synthetic benchmark, from training and label runs.

config (schema of the `report` group: presets of runs and table rows), runs (planning,
run folders keyed by their overrides, launching scripts/train.py and
scripts/make_pseudolabels.py as subprocesses), collect (reading finished runs: a training
run's report.json, a label run's label_eval.json), tables (markdown), figures (PNG),
portable (paths that name no machine in committed reports), build (all of it for one
preset; scripts/report.py).
"""
