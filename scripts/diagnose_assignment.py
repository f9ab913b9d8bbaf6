"""How a training recipe treats a perfect model: the world's GT as predictions against the pseudo-labels.

    python scripts/diagnose_assignment.py "+exp=[demo,multitrip]" recon=cpu --compare "+exp=[demo,naive_multi]"

For every training keyframe a recipe keeps (its tau_m), each GT element becomes a confident prediction
(the right class at logit +6, its points exact); the free queries are far-away background (logit -6).
The recipe's assigner and map losses (focal, point L1, direction, rendered Dice; no BEV / PV / depth)
then say, per class, what happens to a prediction that is exactly right:
- how it is assigned: one-to-one to a label, one-to-many to label pieces, unmatched where the label is
  observed (its class target is background: the focal loss teaches the model not to draw it), or
  unmatched and fully masked (excluded with cls_exclude_masked);
- its point L1 (one-to-one), and d length / dt and d end-to-end / dt: how fast gradient descent on the
  map loss would change the element's length and the distance between its ends (per unit step; < 0:
  the loss shrinks a correct element; the length also changes when the loss bends it), next to how far
  it would move it (the gradient's norm).
A recipe that shrinks or suppresses correct boundaries teaches the model to stop drawing them: the
boundary collapse of issue 20. No training, no GPU: minutes on a CPU.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from mapping.conventions import BEV, MAP_CLASS_NAMES

EXTENT = torch.tensor([BEV.x_range[1] - BEV.x_range[0], BEV.y_range[1] - BEV.y_range[0]], dtype=torch.float64)


def _length(points: torch.Tensor) -> torch.Tensor:
    """(P, L, 2) normalised -> (P,) polyline length in metres."""
    d = torch.diff(points.double() * EXTENT, dim=1)
    return torch.sqrt((d * d).sum(-1) + 1e-12).sum(-1)


def _chord(points: torch.Tensor) -> torch.Tensor:
    """(P, L, 2) normalised -> (P,) distance between the first and the last point in metres (a ring: 0)."""
    d = (points[:, -1] - points[:, 0]).double() * EXTENT
    return torch.sqrt((d * d).sum(-1) + 1e-12)


def perfect_outputs(batch, gt_classes, gt_points, queries: int, rng):
    """MapOutputs-like tensors (1 layer): the GT first, then background queries far outside the range."""
    from mapping.model.model import MapOutputs  # noqa: PLC0415

    bsz = batch.size
    logits = torch.full((1, bsz, queries, len(MAP_CLASS_NAMES)), -6.0, dtype=torch.float64)
    points = torch.tensor(rng.uniform(-0.3, -0.1, (1, bsz, queries, gt_points[0].shape[1] if gt_points[0].shape[0]
                                                   else 20, 2)), dtype=torch.float64)  # fmt: skip
    for b in range(bsz):
        n = min(len(gt_classes[b]), queries)
        logits[0, b, torch.arange(n), torch.as_tensor(gt_classes[b][:n])] = 6.0
        points[0, b, :n] = torch.as_tensor(gt_points[b][:n], dtype=torch.float64)
    points.requires_grad_(True)
    dummy = torch.zeros(1)
    return MapOutputs(logits.float(), points, dummy, dummy, dummy, None, BEV, 1), points


def diagnose(overrides: list[str], samples: int, batch_size: int, seed: int = 0) -> dict:
    from mapping.data.source import open_source  # noqa: PLC0415
    from mapping.model.model import MapModel  # noqa: PLC0415
    from mapping.run_config import compose_run  # noqa: PLC0415
    from mapping.train.dataset import MapDataset, TargetSpec, collate, keyframes  # noqa: PLC0415
    from mapping.train.losses import MapCriterion  # noqa: PLC0415
    from mapping.train.assign.matching import make_assigner  # noqa: PLC0415
    from mapping.train.run import pseudo_label_store  # noqa: PLC0415
    from mapping.train.targets import element_targets  # noqa: PLC0415

    torch.set_num_threads(1)
    run = compose_run([*overrides, "data.pv_targets=none", "data.depth_targets=false", "data.augment.enabled=false"])
    store = open_source(run.source, run.data_root, world=run.world, nuscenes=run.nuscenes, device="cpu")
    labels = pseudo_label_store(store, run.data, run.recon, run.segmenter, run.post, run.data_root) \
        if run.data.targets == "pseudo" else None  # fmt: skip
    spec = TargetSpec.of(MapModel(run.model))
    data = MapDataset(store.root, keyframes(store, run.data.train_split), run.data, spec, label_store=labels, train=False)
    loss_cfg = dataclasses.replace(run.train.loss, bev_weight=0.0, pv_weight=0.0, depth_weight=0.0)
    criterion, assigner = MapCriterion(loss_cfg), make_assigner(run.assign)
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(data))[:samples]
    stats: dict = defaultdict(lambda: defaultdict(float))
    for start in range(0, len(order), batch_size):
        idx = order[start : start + batch_size]
        batch = collate([data[int(i)] for i in idx])
        gts = [element_targets(data.frames[int(i)].sample.map_ego, spec.num_points) for i in idx]
        outputs, points = perfect_outputs(batch, [g[0] for g in gts], [g[1] for g in gts], run.model.decoder.num_queries,
                                          rng)  # fmt: skip
        matchings = assigner(outputs, batch)
        losses = criterion(outputs, batch, matchings)
        grad = torch.autograd.grad(losses.total, points)[0][0]  # (B, Q, L, 2)
        flat = points[0].reshape(-1, *points.shape[3:])
        length, chord = _length(flat), _chord(flat)
        dlen = torch.autograd.grad(length.sum(), points, retain_graph=True)[0][0]
        dchord = torch.autograd.grad(chord.sum(), points)[0][0]
        rate = -(grad * dlen).flatten(2).sum(-1)  # d length / dt under gradient descent on the map loss
        chord_rate = -(grad * dchord).flatten(2).sum(-1)  # ... of the end-to-end distance (shrinking, not wiggling)
        for b, m in enumerate(matchings[0]):
            groups = m.result.label_groups()
            for q, cls in enumerate(gts[b][0][: points.shape[2]]):
                c = MAP_CLASS_NAMES[int(cls)]
                s = stats[c]
                s["n"] += 1
                s["length_m"] += float(length.detach().reshape(batch.size, -1)[b, q])
                if m.result.o2o[q] >= 0:
                    s["o2o"] += 1
                    g = batch.label_points[b, m.result.o2o[q]]
                    s["o2o_label_length_m"] += float(_length(g[None])[0])
                    s["o2o_l1"] += float((points[0, b, q].detach().float() - g).abs().sum())
                elif groups[q]:
                    s["o2m"] += 1
                    s["o2m_pieces"] += len(groups[q])
                elif m.fully_masked[q]:
                    s["masked"] += 1
                else:
                    s["negative"] += 1
                s["dlen_dt"] += float(rate[b, q])
                s["dchord_dt"] += float(chord_rate[b, q])
                s["grad_norm"] += float(grad[b, q].norm())
        stats["_"]["samples"] += batch.size
        stats["_"]["loss"] += float(losses.total) * batch.size
    return {k: dict(v) for k, v in stats.items()}


def table(name: str, stats: dict) -> str:
    lines = [f"### {name} ({int(stats['_']['samples'])} samples, map loss {stats['_']['loss'] / stats['_']['samples']:.3f})",
             "", "| class | GT elements | o2o | o2m (pieces) | unmatched, observed (background target) | fully masked | "
             "mean length m | o2o label length m | o2o point L1 | d length / dt | d end-to-end / dt | gradient norm |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for c in MAP_CLASS_NAMES:
        s = stats.get(c)
        if not s:
            continue
        n, o = s["n"], max(s.get("o2o", 0), 1)
        pct = lambda k: f"{100 * s.get(k, 0) / n:.0f} %"  # noqa: E731
        pieces = f" ({s['o2m_pieces'] / s['o2m']:.1f})" if s.get("o2m") else ""
        lines.append(f"| {c} | {int(n)} | {pct('o2o')} | {pct('o2m')}{pieces} | {pct('negative')} | {pct('masked')} | "
                     f"{s['length_m'] / n:.1f} | {s.get('o2o_label_length_m', 0) / o:.1f} | {s.get('o2o_l1', 0) / o:.2f} | "
                     f"{s['dlen_dt'] / n:+.3g} | {s['dchord_dt'] / n:+.3g} | {s['grad_norm'] / n:.3g} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--compare", action="append", default=[], help="another recipe's overrides (one string)")
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--out", type=Path)
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_intermixed_args(argv)
    common = [o for o in args.overrides if not o.startswith("+exp=")]
    recipes = [args.overrides] + [[*c.split(), *common] for c in args.compare]
    md = []
    for overrides in recipes:
        md.append(table(" ".join(overrides), diagnose(overrides, args.samples, args.batch)))
        print(md[-1] + "\n", flush=True)
    if args.out:
        from mapping.data.io import atomic_write_bytes  # noqa: PLC0415

        atomic_write_bytes(args.out, ("\n\n".join(md) + "\n").encode())


if __name__ == "__main__":
    main()
