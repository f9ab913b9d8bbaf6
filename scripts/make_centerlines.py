"""Lane centreline pseudo-labels from multi-trip ego trajectories, scored against the world's centrelines.

    python scripts/make_centerlines.py recon.multi_trip=true                 # the 3 trips of each location
    python scripts/make_centerlines.py                                       # every trip alone (single-trip)
    python scripts/make_centerlines.py recon.multi_trip=true +centerline=default centerline.true_poses=true
    python scripts/make_centerlines.py recon.multi_trip=true +figure=docs/figures/centerlines.png

The grouping is the reconstruction's (recon.multi_trip, group_distance, max_trips, splits);
the store lands beside the map label stores (mapping.labels.centerline). Prints the
centreline AP (full range, observed corridor, and the corridor's ceiling: its maximal GT
runs, mapping.labels.centerline.maximal_observed_runs) with precision / recall, and with
+figure draws every location's graph over the GT and a few keyframes' labels.
"""

from __future__ import annotations

import hydra
import numpy as np
from omegaconf import DictConfig, OmegaConf

from engine.recon.config import ReconConfig
from mapping.configs import register_configs, to_dataclass
from mapping.data.synthetic.config import WorldConfig
from mapping.labels.centerline import CenterlineConfig

register_configs()


def _tp(result) -> np.ndarray:
    """(T,) true positives: with every score equal, AP = precision x recall = TP^2 / (num_pred num_gt)."""
    return np.round(np.sqrt(result.ap[:, 0] * result.num_pred[0] * result.num_gt[0]))


def table_rows(name: str, ev: dict) -> str:
    rows = []
    for mode in ("full", "observed", "observed_ceiling"):
        r = ev[mode]
        tp = _tp(r)
        ap = " / ".join(f"{100 * a:.1f}" for a in r.ap[:, 0])
        prec = " / ".join(f"{100 * t / max(r.num_pred[0], 1):.0f}" for t in tp)
        rec = " / ".join(f"{100 * t / max(r.num_gt[0], 1):.0f}" for t in tp)
        counts = f"{r.num_pred[0]} | {r.num_gt[0]}"
        rows.append(f"| {name} | {mode} | {100 * r.mean_ap:.1f} | {ap} | {prec} | {rec} | {counts} |")
    return "\n".join(rows)


HEADER = (
    "| run | mode | AP | AP 0.5 / 1.0 / 1.5 m | precision % | recall % | pred | GT |\n"
    "|---|---|---:|---|---|---|---:|---:|"
)


def draw_figure(path: str, store, labels, instances: str, tokens: list[str]) -> None:
    """Top: every location's pseudo graph (colour = trips averaged) over the GT; bottom: keyframe labels."""
    from mapping.viz.plots import plt, save_figure  # noqa: PLC0415 (matplotlib with the Agg backend)
    from mapping.eval.observed import mask_elements  # noqa: PLC0415
    from mapping.geometry import BevMask  # noqa: PLC0415
    from mapping.labels.centerline import (  # noqa: PLC0415
        group_graphs, gt_centerlines, trip_trajectory, world_centerlines,
    )  # fmt: skip

    by_location: dict[str, list] = {}
    for group in group_graphs(labels):
        by_location.setdefault(group.location, []).append(group)
    cols = max(len(by_location), len(tokens))
    fig, axes = plt.subplots(2, cols, figsize=(3.2 * cols, 7.5), gridspec_kw={"height_ratios": [1, 1.3]})
    colours = {1: "tab:orange", 2: "tab:blue", 3: "tab:green"}
    for ax, (loc, groups) in zip(axes[0], sorted(by_location.items())):
        for line in world_centerlines(store, loc).lines:
            ax.plot(line[:, 0], line[:, 1], color="0.75", lw=0.8)
        for group in groups:
            graph = group.graph
            for t in group.trips:
                xy = trip_trajectory(store.trip(loc, t))
                ax.plot(xy[:, 0], xy[:, 1], ":", color="0.3", lw=0.8)
            for line, members in zip(graph.lines, graph.trips):
                ax.plot(line[:, 0], line[:, 1], color=colours.get(len(members), "tab:purple"), lw=1.8)
                ax.annotate("", line[-1], line[-2], arrowprops={"arrowstyle": "-|>", "color": "k", "lw": 0.6})
            nodes = np.array([graph.lines[i][-1] for i, _ in graph.edges]).reshape(-1, 2)
            ax.plot(nodes[:, 0], nodes[:, 1], "k.", ms=5)
        allxy = np.concatenate([p for g in groups for p in g.graph.lines] or [np.zeros((1, 2))])
        lo, hi = allxy.min(0) - 8, allxy.max(0) + 8
        ax.set_xlim(lo[0], hi[0]), ax.set_ylim(lo[1], hi[1]), ax.set_aspect("equal")
        ax.set_title(f"{loc}: {sum(len(g.graph.lines) for g in groups)} lines", fontsize=9)
        ax.tick_params(labelsize=7)
    gt = gt_centerlines(store, tokens=tokens, instances=instances)
    for ax, token in zip(axes[1], tokens):
        label = labels.read(token)
        g = labels.grid
        ax.imshow(label.mask, extent=(g.y_range[1], g.y_range[0], g.x_range[0], g.x_range[1]), cmap="Greys", alpha=0.25)
        for e in gt[token].elements:
            ax.plot(e.points[:, 1], e.points[:, 0], color="0.6", lw=0.8)
        for e in mask_elements(gt[token].elements, BevMask(label.mask, g)):
            ax.plot(e.points[:, 1], e.points[:, 0], color="tab:green", lw=3, alpha=0.45)
        for e in label.vectors.elements:
            ax.plot(e.points[:, 1], e.points[:, 0], ".-", color="tab:red", lw=1.0, ms=2.5)
        ax.set_xlim(g.y_range[1], g.y_range[0]), ax.set_ylim(*g.x_range), ax.set_aspect("equal")
        ax.set_title(token, fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in list(axes[0][len(by_location):]) + list(axes[1][len(tokens):]):
        ax.axis("off")
    fig.suptitle(
        "top: pseudo centreline graph (orange/blue/green = 1/2/3 trips averaged; dots: graph nodes) over the GT "
        "lanes (grey), trajectories dotted;\nbottom: keyframe labels (red, ego frame, x up) vs GT paths (grey), "
        "GT in the observed corridor (green band: the corridor mask)", fontsize=9)  # fmt: skip
    fig.tight_layout()
    save_figure(fig, path)


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from mapping.data.simulate import resolve_device, simulate_world  # noqa: PLC0415 (heavy imports)
    from mapping.labels.centerline import evaluate_centerlines, make_centerlines  # noqa: PLC0415

    OmegaConf.resolve(cfg)
    store = simulate_world(to_dataclass(cfg.world, WorldConfig), cfg.data_root, device=resolve_device(str(cfg.device)))
    recon = to_dataclass(cfg.recon, ReconConfig)
    cl = to_dataclass(cfg.centerline, CenterlineConfig) if "centerline" in cfg else CenterlineConfig()
    labels = make_centerlines(store, recon, cl, cfg.data_root)
    ev = evaluate_centerlines(labels, store, cl.instances)
    cov = np.mean(list(ev["coverage"].values()))
    name = f"{'multi' if recon.multi_trip else 'single'}-trip {cl.instances}"
    name += ", true poses" if cl.true_poses else ""
    print(f"centreline store {labels.root}: {len(ev['coverage'])} keyframes, mean corridor coverage {cov:.3f}")
    print(HEADER)
    print(table_rows(name, ev))
    if "figure" in cfg:
        every = labels.tokens[:: max(len(labels.tokens) // 4, 1)][:4]
        tokens = [str(t) for t in cfg.get("figure_tokens", [])] or list(every)
        draw_figure(str(cfg.figure), store, labels, cl.instances, tokens)
        print(f"figure: {cfg.figure}")


if __name__ == "__main__":
    main()
