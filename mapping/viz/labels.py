"""Figures and tables of pseudo-label results (the paper's Tab. 1, Fig. 5, Fig. 6, Tab. S1).

Inputs are the label_eval.json files scripts/make_pseudolabels.py writes (fields in its
docstring) and the stores / BEV renders they name. BEV rasters follow mapping.conventions
(row 0 = front, column 0 = left); vectors are ego metres drawn with x up, y left.

    python -m mapping.viz.labels --single RUN/label_eval.json --multi RUN/label_eval.json \
        [--sweep MULTIRUN_DIR] [--tokens T1 T2 ...] --figures docs/figures
prints the markdown tables and writes coverage_single_vs_multi.png and labels_gt_single_multi.png.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mapping.conventions import BevGrid  # noqa: E402
from mapping.data.records import VectorMap  # noqa: E402
from mapping.viz.plots import plot_bev, save_figure  # noqa: E402

SHORT = {"ped_crossing": "ped.", "divider": "div.", "boundary": "bdry."}  # the paper's column names


def coverage_exceedance(coverage: Sequence[float], thresholds: np.ndarray) -> np.ndarray:
    """Percentage of samples whose coverage exceeds each threshold (the paper's Fig. 5 curve)."""
    c = np.asarray(list(coverage), dtype=np.float64)
    if c.size == 0:
        raise ValueError("coverage: need at least one sample")
    return 100.0 * (c[None, :] > np.asarray(thresholds, dtype=np.float64)[:, None]).mean(axis=1)


def plot_coverage(curves: Mapping[str, Sequence[float]], path, title: str = "") -> None:
    """Fig. 5: % of samples with coverage above tau_m, one curve per collection (legend shows the mean)."""
    tau = np.linspace(0.0, 1.0, 201)
    fig, ax = plt.subplots(figsize=(4.6, 3.2))
    for name, cov in curves.items():
        ax.plot(100 * tau, coverage_exceedance(cov, tau), label=f"{name} (mean {100 * np.mean(cov):.1f} %)")
    ax.set_xlabel(r"coverage threshold $\tau_m$ (%)")
    ax.set_ylabel("samples above (%)")
    ax.set_xlim(0, 100)
    ax.set_ylim(0, 101)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)


def dimmed(rgb: np.ndarray, observed: np.ndarray, factor: float = 0.35) -> np.ndarray:
    """The colour BEV with unobserved pixels darkened (masked area of the label)."""
    out = rgb.astype(np.float32)
    out[~observed] *= factor
    return out.astype(np.uint8)


def plot_label_rows(rows: Sequence[tuple[str, Sequence[tuple[str, VectorMap, np.ndarray]]]], grid: BevGrid,
                    path) -> None:
    """Fig. 6: one row per keyframe (name, panels of (title, vectors, RGB background over grid))."""
    ncol = max(len(p) for _, p in rows)
    fig, axes = plt.subplots(len(rows), ncol, figsize=(2.6 * ncol, 4.9 * len(rows)), squeeze=False)
    for r, (name, panels) in enumerate(rows):
        for c, (title, vmap, bg) in enumerate(panels):
            plot_bev(axes[r, c], vmap, bg, grid, f"{name}\n{title}" if c == 0 else title)
            if r or c:
                axes[r, c].get_legend().remove()
    fig.tight_layout()
    save_figure(fig, path)


def _ap_cells(d: dict) -> list[str]:
    return [f"{100 * d['AP'][n]['mean']:.1f}" for n in ("ped_crossing", "divider", "boundary")] + [
        f"**{100 * d['mAP']:.1f}**"]


def table_1(runs: Mapping[str, dict], splits: Sequence[str] = ("val", "train")) -> str:
    """Tab. 1: per collection (name -> label_eval dict), split and evaluation area, AP per class and mean."""
    lines = ["| collection | split | area | ped. | div. | bdry. | mean | GT (ped/div/bdry) | coverage mean |",
             "|---|---|---|---:|---:|---:|---:|---|---:|"]
    for name, ev in runs.items():
        for split in splits:
            if split not in ev["ap"]:
                continue
            for area, label in (("full", "full BEV range"), ("observed", "observed area only")):
                d = ev["ap"][split][area]
                gt = "/".join(str(d["num_gt"][n]) for n in ("ped_crossing", "divider", "boundary"))
                cov = f"{100 * ev['ap'][split]['coverage']['mean']:.1f} %"
                lines.append(f"| {name} | {split} ({d['num_samples']}) | {label} | " + " | ".join(_ap_cells(d))
                             + f" | {gt} | {cov} |")
    return "\n".join(lines)


def timing_table(runs: Mapping[str, dict]) -> str:
    """Whole-scene label generation time per collection: stage seconds per group (median, min-max)."""
    def cell(groups, key, fmt="{:.1f}"):
        v = np.array([g[key] for g in groups if g.get(key) is not None], dtype=np.float64)
        if not v.size:
            return "-"
        return fmt.format(np.median(v)) + " (" + fmt.format(v.min()) + "-" + fmt.format(v.max()) + ")"

    lines = ["| collection | groups | keyframes / group | segment s | load s | optimise s | it/s | BEV s / keyframe "
             "| post ms / keyframe (wall) | post ms / keyframe (CPU) | total s / group | total s |",
             "|---|---:|---|---|---|---|---|---|---|---|---|---:|"]
    for name, ev in runs.items():
        t, groups = ev["timings"], list(ev["timings"]["groups"].values())
        post, post_cpu = t["post_per_keyframe_s"], t["post_cpu_per_keyframe_s"]
        ms = lambda d: f"{1e3 * d['median']:.0f} ({1e3 * d['min']:.0f}-{1e3 * d['max']:.0f})" if d["n"] else "-"  # noqa: E731
        lines.append(f"| {name} | {len(groups)} | {cell(groups, 'num_keyframes', '{:.0f}')} | "
                     f"{cell(groups, 'segment_s')} | {cell(groups, 'load_s')} | {cell(groups, 'optimise_s')} | "
                     f"{cell(groups, 'it_per_s')} | {cell(groups, 'bev_per_keyframe_s', '{:.2f}')} | {ms(post)} | "
                     f"{ms(post_cpu)} | {cell(groups, 'total_s')} | {t['total_s']:.0f} |")
    return "\n".join(lines)


def sweep_rows(sweep_dir: str | Path) -> dict[str, dict]:
    """label_eval.json of every job of a multirun directory, keyed by its +sweep/tab_s1 variant (or overrides)."""
    out = {}
    for p in sorted(Path(sweep_dir).glob("*/label_eval.json")):
        ev = json.loads(p.read_text())
        key = next((o.split("=", 1)[1] for o in ev["overrides"] if o.startswith("+sweep/tab_s1=")),
                   " ".join(ev["overrides"]))
        out[key] = ev
    return out


def table_s1(variants: Mapping[str, dict], split: str = "val", area: str = "observed",
             order: Sequence[str] = ("default", "res5", "res10", "res40", "k1", "k5", "k25",
                                     "eps1", "eps5", "eps20", "eps100")) -> str:
    """Tab. S1: AP per class (rows) per variant (columns) for one split and evaluation area."""
    names = [v for v in order if v in variants] + sorted(set(variants) - set(order))
    lines = ["| AP | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
    for cls in ("ped_crossing", "divider", "boundary"):
        cells = [f"{100 * variants[v]['ap'][split][area]['AP'][cls]['mean']:.1f}" for v in names]
        lines.append(f"| {SHORT[cls]} | " + " | ".join(cells) + " |")
    lines.append("| **mean** | " + " | ".join(f"**{100 * variants[v]['ap'][split][area]['mAP']:.1f}**"
                                              for v in names) + " |")
    return "\n".join(lines)


def _render_of(ev: dict, token: str):
    """The stored BEV render (mapping.labels.records.StoredBev) a label of `ev` was made from."""
    from mapping.labels.pipeline import group_markers  # noqa: PLC0415 (heavy imports)
    from mapping.labels.records import StoredBev  # noqa: PLC0415
    from mapping.labels.store import LabelStore  # noqa: PLC0415

    group = ev["keyframes"][token]["group"]
    marker = next(m for m in group_markers(LabelStore.open(ev["store"])) if m.group == group)
    return StoredBev.read(Path(marker.recon_folder) / marker.render / f"{token}.npz")


def figure_6(single: dict, multi: dict, tokens: Sequence[str], path) -> None:
    """GT, single-trip and multi-trip vectors over each collection's colour BEV (unobserved dimmed)."""
    from mapping.data.store import WorldStore  # noqa: PLC0415
    from mapping.labels.store import LabelStore  # noqa: PLC0415

    world = WorldStore.open(single["world"])
    gt = {s.token: s.map_ego for s in world.samples()}
    rows, grid = [], None
    for token in tokens:
        panels = []
        for name, ev in (("single-trip", single), ("multi-trip", multi)):
            labels = LabelStore.open(ev["store"])
            grid = labels.grid
            bev, label = _render_of(ev, token), labels.read(token)
            pad = (bev.rgb.shape[0] - grid.height) // 2
            rgb = bev.rgb[pad: pad + grid.height, pad: pad + grid.width]
            if not panels:
                panels.append(("GT (over the single-trip colour BEV)", gt[token], rgb))
            cov = f"coverage {100 * label.coverage:.0f} %"
            panels.append((f"{name} ({cov})", label.vectors, dimmed(rgb, label.mask)))
        rows.append((token, panels))
    plot_label_rows(rows, grid, path)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--single", required=True, help="label_eval.json of the single-trip run")
    ap.add_argument("--multi", required=True, help="label_eval.json of the multi-trip run")
    ap.add_argument("--sweep", help="multirun folder of `-m +sweep=s1` (Tab. S1)")
    ap.add_argument("--tokens", nargs="*", default=None, help="keyframes of Fig. 6 (default: 3 val keyframes)")
    ap.add_argument("--figures", default="docs/figures")
    args = ap.parse_args(argv)
    single, multi = (json.loads(Path(p).read_text()) for p in (args.single, args.multi))
    runs = {"single-trip": single, "multi-trip": multi}
    print("Tab. 1\n" + table_1(runs))
    print("\nLabel generation time (medians over groups, min-max)\n" + timing_table(runs))
    if args.sweep:
        variants = sweep_rows(args.sweep)
        for split in ("val", "train"):
            if all(split in v["ap"] for v in variants.values()):
                print(f"\nTab. S1 ({split}, observed area)\n" + table_s1(variants, split))
                print(f"\nTab. S1 ({split}, full range)\n" + table_s1(variants, split, "full"))
    out = Path(args.figures)
    train = {n: [k["coverage"] for k in ev["keyframes"].values() if k["split"] == "train"]
             for n, ev in (("single-trip", single), ("multi-trip", multi))}
    plot_coverage(train, out / "coverage_single_vs_multi.png", "BEV coverage, training keyframes")
    tokens = args.tokens
    if tokens is None:
        val = sorted(t for t, k in single["keyframes"].items() if k["split"] == "val" and t in multi["keyframes"])
        tokens = val[len(val) // 6:: max(len(val) // 3, 1)][:3]
    figure_6(single, multi, tokens, out / "labels_gt_single_multi.png")
    print(f"\nwrote {out / 'coverage_single_vs_multi.png'}, {out / 'labels_gt_single_multi.png'} ({', '.join(tokens)})")
    for name, cov in train.items():
        c = np.asarray(cov)
        print(f"{name}: train coverage mean {100 * c.mean():.1f} %, >= 30 %: {100 * np.mean(c >= 0.3):.1f} %, "
              f">= 50 %: {100 * np.mean(c >= 0.5):.1f} %")


if __name__ == "__main__":
    main()
