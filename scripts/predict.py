"""Run a trained checkpoint over a split: predictions JSON (the evaluator's and MapTR's format), AP, BEV figures.

    python scripts/predict.py --checkpoint data/runs/demo/checkpoints/last.pt
    python scripts/predict.py --checkpoint RUN/checkpoints/last.pt --split train --figures 12 --out preds/train
    python scripts/predict.py --checkpoint RUN/checkpoints/last.pt --labels none data_root=/mnt/data
    # nuScenes runs read the same dataset their config names; move it with nuscenes.dataroot=...

The data, model and input settings are the run's own (saved in the checkpoint); trailing
key=value arguments override them. Output (default <run>/predictions/<split>/): predictions.json
(ego frame, mapping/eval/io.py), nuscmap_results.json (MapTR's results file, its map frame),
gt.json and masks.npz (to score again with scripts/evaluate.py), eval.json / eval.md, and
figures/<token>.png (GT | pseudo-label | prediction over the observed mask, like the paper's
qualitative figures). Details: mapping/train/inference.py.
"""

from __future__ import annotations

import argparse
import logging
import sys

from mapping.data.io import DataError
from mapping.train.inference import PredictConfig, predict_split
from mapping.train.summary import shown_path


def parse_args(argv=None) -> tuple[PredictConfig, int]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="a training checkpoint (a run's checkpoints/last.pt)")
    p.add_argument("--split", default="val", help="keyframes to predict (default val)")
    p.add_argument("--out", default="", help="output folder (default <run>/predictions/<split>)")
    p.add_argument("--figures", type=int, default=6, help="samples drawn, spread over the split (0: none)")
    p.add_argument("--min-score", type=float, default=0.4, help="draw predictions from this score (default 0.4)")
    p.add_argument("--labels", default="auto", help="pseudo-labels to draw and mask with: auto (the run's), none, "
                                                    "or a label store folder")  # fmt: skip
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda, cuda:1, ...")
    p.add_argument("--batch-size", type=int, default=0, help="default: the run's train.eval_batch_size")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1, as scripts/train.py)")
    p.add_argument("overrides", nargs="*", help="key=value changes of the run's config, e.g. data_root=/data")
    a = p.parse_args(argv)
    cfg = PredictConfig(checkpoint=a.checkpoint, out_dir=a.out, split=a.split, figures=a.figures,
                        min_score=a.min_score, labels=a.labels, device=a.device, batch_size=a.batch_size,
                        overrides=tuple(a.overrides))  # fmt: skip
    return cfg, a.threads


def main(argv=None) -> int:
    import torch

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    try:
        cfg, threads = parse_args(argv)
        torch.set_num_threads(max(1, threads))
        out = predict_split(cfg)
    except (DataError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{out.num_samples} {cfg.split} samples\n{out.markdown()}", end="")
    figures = [f for f in out.files if f.parent.name == "figures"]
    print(f"predictions  {shown_path(out.out_dir / 'predictions.json')} (MapTR: nuscmap_results.json)")
    print(f"AP           {shown_path(out.out_dir / 'eval.md')} (eval.json)")
    if figures:
        print(f"figures      {shown_path(figures[0].parent)}/ ({len(figures)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
