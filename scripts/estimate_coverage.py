"""Estimate a world's single- and multi-trip pseudo-label coverage from its trajectories alone (no GPU).

    python scripts/estimate_coverage.py world=bench                    # trip planning only: ~7 s a location
    python scripts/estimate_coverage.py --simulated                    # the simulated default world's poses
    python scripts/estimate_coverage.py --simulated --single <store> --multi <store>   # against real labels

The estimate is the share of each keyframe's 60 x 30 m BEV range within the reconstruction's L-inf
corridor (recon.radius, 7 m) of its group's poses (mapping.labels.coverage_estimate); with label
stores it is compared keyframe by keyframe with their coverage m. Overrides compose conf/config.yaml
(world, recon, data_root); --simulated reads the world folder they name under data_root (simulated
before, e.g. by scripts/simulate.py), else the trips are planned without rendering. Prints the
coverage histogram single vs multi and the shares above tau_m per split; --out writes the markdown.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def _hist_table(est, split: str | None) -> list[str]:
    from mapping.labels.coverage_estimate import histogram  # noqa: PLC0415

    m = est.select(split)
    hs, hm = histogram(est.single[m]), histogram(est.multi[m])
    lines = ["| coverage m | " + " | ".join(f"{10 * k}-{10 * (k + 1)} %" for k in range(10)) + " |",
             "|---|" + "---:|" * 10,
             "| single-trip keyframes | " + " | ".join(str(int(x)) for x in hs) + " |",
             "| multi-trip keyframes | " + " | ".join(str(int(x)) for x in hm) + " |"]  # fmt: skip
    return lines


def _share_table(est) -> list[str]:
    from mapping.labels.coverage_estimate import coverage_shares  # noqa: PLC0415

    lines = ["| split | labels | keyframes | mean | median | >= 30 % | >= 50 % |", "|---|---|---:|---:|---:|---:|---:|"]
    for split in ("train", "val", "all"):
        m = est.select(split)
        for name, values in (("single-trip", est.single[m]), ("multi-trip", est.multi[m])):
            s = coverage_shares(values)
            if s["n"]:
                lines.append(f"| {split} | {name} | {s['n']} | {100 * s['mean']:.1f} % | {100 * s['median']:.1f} % | "
                             f"{100 * s['>=0.3']:.1f} % | {100 * s['>=0.5']:.1f} % |")  # fmt: skip
    return lines


def _compare(est, name: str, values: np.ndarray, store: Path) -> list[str]:
    from mapping.labels.coverage_estimate import CoverageComparison, coverage_shares  # noqa: PLC0415
    from mapping.labels.store import LabelStore  # noqa: PLC0415

    labels = LabelStore.open(store)
    c = CoverageComparison.of(dict(zip(est.tokens, values.tolist())), dict(labels.coverage))
    real = np.array([labels.coverage[t] for t in est.tokens if t in labels.coverage])
    ours = np.array([v for t, v in zip(est.tokens, values) if t in labels.coverage])
    a, b = coverage_shares(ours), coverage_shares(real)
    return [f"| {name} | {c.n} | {100 * c.estimate_mean:.1f} % | {100 * c.real_mean:.1f} % | {c.ratio:.3f} | "
            f"{c.correlation:.3f} | {100 * c.mean_abs_error:.1f} | {100 * c.estimate_over_real:.0f} % | "
            f"{100 * a['>=0.3']:.1f} / {100 * b['>=0.3']:.1f} % | {100 * a['>=0.5']:.1f} / {100 * b['>=0.5']:.1f} % |"]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--simulated", action="store_true", help="read the simulated world's poses (else: plan trips)")
    parser.add_argument("--single", type=Path, help="a single-trip label store of that world, to compare with")
    parser.add_argument("--multi", type=Path, help="a multi-trip label store of that world, to compare with")
    parser.add_argument("--out", type=Path, help="write the tables as markdown")
    parser.add_argument("overrides", nargs="*", help="conf/config.yaml overrides (world=..., recon.radius=...)")
    args = parser.parse_intermixed_args(argv)

    from mapping.labels.coverage_estimate import estimate_coverage, tracks_from_plans, tracks_from_store  # noqa: PLC0415
    from mapping.run_config import compose_run  # noqa: PLC0415

    run = compose_run(args.overrides)
    t0 = time.perf_counter()
    if args.simulated:
        from mapping.data.simulate import world_dir  # noqa: PLC0415
        from mapping.data.store import WorldStore  # noqa: PLC0415

        tracks = tracks_from_store(WorldStore.open(world_dir(run.world, run.data_root)))
    else:
        tracks = tracks_from_plans(run.world)
    t1 = time.perf_counter()
    est = estimate_coverage(tracks, run.recon.radius, run.recon.group_distance, run.recon.max_trips)
    t2 = time.perf_counter()
    source = "simulated poses" if args.simulated else "planned trips (no rendering)"
    md = [f"# Estimated pseudo-label coverage of world `{run.world.name}`", "",
          f"{len(tracks)} trips, {len(est.tokens)} keyframes, {est.multi_groups} multi-trip groups; {source} in "
          f"{t1 - t0:.0f} s, estimate in {t2 - t1:.0f} s. Corridor: L-inf {run.recon.radius:g} m of the group's poses "
          f"(recon.radius); groups: trips within {run.recon.group_distance:g} m (recon.group_distance).", "",
          *_share_table(est), "", "All keyframes:", "", *_hist_table(est, None), ""]  # fmt: skip
    if args.single or args.multi:
        md += ["Against real label stores (estimate / real; ratio = real mean / estimate mean; error: |ratio x "
               "estimate - real| per keyframe, points):", "",
               "| labels | keyframes | estimate mean | real mean | ratio | correlation | mean abs error | estimate >= real "
               "| >= 30 % | >= 50 % |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
        if args.single:
            md += _compare(est, "single-trip", est.single, args.single)
        if args.multi:
            md += _compare(est, "multi-trip", est.multi, args.multi)
        md.append("")
    text = "\n".join(md)
    print(text)
    if args.out:
        from mapping.data.io import atomic_write_bytes  # noqa: PLC0415

        atomic_write_bytes(args.out, text.encode())


if __name__ == "__main__":
    main()
