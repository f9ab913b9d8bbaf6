"""Tables and the coverage figure of the realism study (issue 17): Tab. 1 per segmenter preset and
post-processing, Fig. 5 per preset, and Tab. 1 under pose error with and without the correction.

Inputs are label_eval.json files (scripts/make_pseudolabels.py, scripts/score_labels.py), named
on the command line as NAME=PATH; names read best as <preset> / <collection> / <post>:

    python -m mapping.viz.realism --run "clean / single / reference=RUN/label_eval.json" ... \
        [--pose "none / off=RUN/label_eval.json" ...] [--split val] [--figure docs/figures/coverage_presets.png]

prints Tab. 1 of every run (mapping.viz.labels.table_1), a compact mAP table (full / observed
per split), the Fig. 5 exceedance at tau_m = 30 / 50 % (training keyframes) and, for --pose
runs, mAP with each group's mean misalignment to its first trip before and after the correction.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from mapping.viz.labels import coverage_exceedance, plot_coverage, table_1


def _named(items: Sequence[str]) -> dict[str, dict]:
    out = {}
    for item in items:
        name, sep, path = item.rpartition("=")
        if not sep or not name:
            raise SystemExit(f"expected NAME=PATH, got {item!r}")
        out[name.strip()] = json.loads(Path(path).read_text())
    return out


def compact_table(runs: Mapping[str, dict], splits: Sequence[str] = ("val", "train")) -> str:
    """mAP (full / observed) per run and split, with per-class observed AP of the first split."""
    head = " | ".join(f"{s} full | {s} observed" for s in splits)
    lines = [f"| run | {head} | {splits[0]} observed ped. / div. / bdry. |",
             "|---|" + "---:|" * (2 * len(splits)) + "---|"]
    for name, ev in runs.items():
        cells = []
        for s in splits:
            ap = ev["ap"].get(s)
            cells += ["-", "-"] if ap is None else [f"{100 * ap[a]['mAP']:.1f}" for a in ("full", "observed")]
        first = ev["ap"].get(splits[0])
        per = "-" if first is None else " / ".join(f"{100 * first['observed']['AP'][c]['mean']:.1f}"
                                                   for c in ("ped_crossing", "divider", "boundary"))
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {per} |")
    return "\n".join(lines)


def coverage_rows(runs: Mapping[str, dict], split: str = "train") -> tuple[dict[str, list[float]], str]:
    """(coverage per run of the split's keyframes, a table of mean and % above 30 / 50 %)."""
    cov = {n: [k["coverage"] for k in ev["keyframes"].values() if k["split"] == split] for n, ev in runs.items()}
    lines = [f"| run | {split} keyframes | mean coverage | >= 30 % | >= 50 % |", "|---|---:|---:|---:|---:|"]
    for name, c in cov.items():
        if not c:
            continue
        above = coverage_exceedance(c, np.array([0.3, 0.5]) - 1e-12)
        lines.append(f"| {name} | {len(c)} | {100 * np.mean(c):.1f} % | {above[0]:.1f} % | {above[1]:.1f} % |")
    return {n: c for n, c in cov.items() if c}, "\n".join(lines)


def pose_table(runs: Mapping[str, dict], split: str = "val") -> str:
    """mAP of multi-trip runs with the mean misalignment of the groups' other trips to their first trip."""
    lines = [f"| run | {split} full mAP | {split} observed mAP | observed ped. / div. / bdry. | "
             "misalignment before: xy m / yaw deg / z m | after |", "|---|---:|---:|---|---|---|"]
    for name, ev in runs.items():
        ap = ev["ap"][split]
        rows = {"before": [], "after": []}
        for g in ev["timings"]["groups"].values():
            for trip, r in list((g.get("pose_residual") or {}).items())[1:]:  # the first trip is the reference
                for k in rows:
                    if k in r:
                        rows[k].append(np.abs(r[k]))
        cell = {k: " / ".join(f"{x:.3f}" for x in np.mean(v, axis=0)) if v else "-" for k, v in rows.items()}
        per = " / ".join(f"{100 * ap['observed']['AP'][c]['mean']:.1f}" for c in ("ped_crossing", "divider", "boundary"))
        lines.append(f"| {name} | {100 * ap['full']['mAP']:.1f} | {100 * ap['observed']['mAP']:.1f} | {per} | "
                     f"{cell['before']} | {cell['after']} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", action="append", default=[], help="NAME=label_eval.json (repeatable)")
    ap.add_argument("--pose", action="append", default=[], help="NAME=label_eval.json of a multi-trip pose run")
    ap.add_argument("--split", default="val", help="split of the pose table")
    ap.add_argument("--figure", help="Fig. 5 of the --run collections (training keyframes)")
    args = ap.parse_args(argv)
    runs, poses = _named(args.run), _named(args.pose)
    if runs:
        splits = [s for s in ("val", "train") if any(s in ev["ap"] for ev in runs.values())]
        print("Tab. 1\n" + table_1(runs, splits))
        print("\nmAP\n" + compact_table(runs, splits))
        cov, table = coverage_rows(runs, "train" if "train" in splits else splits[0])
        print("\nFig. 5 (coverage)\n" + table)
        if args.figure and cov:
            plot_coverage(cov, args.figure, "BEV coverage per preset")
            print(f"wrote {args.figure}")
    if poses:
        print(f"\nPose error\n" + pose_table(poses, args.split))


if __name__ == "__main__":
    main()
