"""Chamfer AP of predicted map elements against ground truth (MapTR protocol).

    python scripts/evaluate.py --pred preds.json --gt gt.json --out results/eval \
        [--masks masks.npz] [--mode full observed]

File formats: mapping/eval/io.py. Writes <out>.json ({mode: result}) and <out>.md (the
table) and prints the table. --masks enables the observed-area mode (default: both
modes when masks are given, else full range only). Inputs that record which data they
were made from (mapping.eval.io provenance) must name the same data; a token named twice
in one file is an error.
"""

from __future__ import annotations

import argparse
import sys

from mapping.eval.chamfer_ap import evaluate_chamfer_ap, markdown_table
from mapping.eval.io import (
    EvalInputError, check_same_data, load_ground_truth, load_masks, load_predictions, write_results,
)  # fmt: skip


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pred", required=True, help="predictions JSON {token: [{cls, points, score}]}")
    p.add_argument("--gt", required=True, help="ground truth JSON {token: [{cls, points}]}")
    p.add_argument("--masks", help=".npz of one (H, W) bool observed mask per token")
    p.add_argument("--mode", nargs="+", choices=("full", "observed"), help="default: full (+ observed with --masks)")
    p.add_argument("--out", required=True, help="output path without extension: writes .json and .md")
    p.add_argument("--mask-predictions", action="store_true", help="observed mode: also split predictions by the mask")
    p.add_argument("--open-cut-polygons", action="store_true", help="observed mode: keep cut GT polygons open")
    p.add_argument(
        "--no-buffer-filter", action="store_true", help="score every pair, not only MapTR's buffer-overlapping ones"
    )
    p.add_argument("--missing", choices=("error", "empty"), default="error", help="GT tokens without predictions")
    p.add_argument("--resample-all", action="store_true",
                   help="resample every prediction to 100 points, also one of exactly 100 (MapTR leaves those as they are)")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    modes = args.mode or (["full", "observed"] if args.masks else ["full"])
    if "observed" in modes and not args.masks:
        print("error: --mode observed needs --masks", file=sys.stderr)
        return 2
    try:
        preds, gts = load_predictions(args.pred), load_ground_truth(args.gt)
        masks = load_masks(args.masks) if args.masks else None
        check_same_data([args.gt, args.pred, args.masks])  # inputs that record their data must agree
        results = []
        for mode in modes:
            results.append(
                evaluate_chamfer_ap(
                    preds,
                    gts,
                    masks=masks if mode == "observed" else None,
                    mask_predictions=args.mask_predictions,
                    reclose_cut_polygons=not args.open_cut_polygons,
                    buffer_filter=not args.no_buffer_filter,
                    missing=args.missing,
                    keep_exact_count=not args.resample_all,
                )
            )
    except EvalInputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:  # token pairing and mask coverage problems
        print(f"error: {e} (predictions {args.pred}, ground truth {args.gt})", file=sys.stderr)
        return 2
    table = markdown_table(results, per_threshold=True)
    write_results(f"{args.out}.json", {r.mode: r.to_dict() for r in results}, f"{args.out}.md", table)
    print(table, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
