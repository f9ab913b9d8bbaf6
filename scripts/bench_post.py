"""Benchmark the pseudo-label post-processing: time per keyframe, per step and in total.

Input: the synthetic padded BEV class map of tests/_bev_fixtures.py (1360 x 760 at
20 px/m: a curved three-lane road with curbs, sidewalks, solid / dashed / edge lines,
a zebra crosswalk, an arrow, a parked car and noise; `--junction` adds a crossing
road, so that the bounding-box crops of the raster steps save less), or a saved class map
(`--class-map bev.npy`, uint8 RoadClass over the padded grid; `--observed obs.npy`).
Each configuration is run `--warmup` times, then `--repeats` times; medians are
printed per step and for the whole call (the steps' median sum differs slightly from
the median total). The ratio column compares with the reference configuration
(conf/post/reference.yaml: no extensions) timed in the same process. Wall clock and
process CPU time are both printed: on a shared machine the CPU time is the steadier.
OpenCV runs single-threaded by default (`--threads`), as label generation runs one
keyframe per worker process.

    python -m scripts.bench_post                 # from the repository root
    python -m scripts.bench_post --junction      # a crossing road: rasters fill the image
    python -m scripts.bench_post --repeats 50 --out bench_post.json
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics

import cv2
import numpy as np

from benchmarks.harness import Stopwatch, device_name, write_json
from mapping.conventions import PSEUDO_LABEL_PAD_PX, pseudo_label_grid
from mapping.labels.post import PostConfig, StepTimes, postprocess
from tests._bev_fixtures import make_scene

REFERENCE = dict(
    symbol_width_ratio=0.0, crosswalk_close_px=0, boundary_includes_markings=False, join_gap_px=0.0,
    mask_touch_spares_lanes=False, lane_min_skeleton_px=50.0, crosswalk_clip_min_area_px=0.0,
)  # fmt: skip


def time_config(class_map: np.ndarray, observed: np.ndarray | None, cfg: PostConfig, warmup: int, repeats: int) -> dict:
    for _ in range(warmup):
        postprocess(class_map, observed, cfg)
    wall, cpu, steps, steps_cpu = [], [], {}, {}
    for _ in range(repeats):
        times = StepTimes()
        with Stopwatch() as sw:
            label = postprocess(class_map, observed, cfg, times=times)
        wall.append(sw.seconds)
        cpu.append(sw.cpu_seconds)
        for name in times.seconds:
            steps.setdefault(name, []).append(times.seconds[name])
            steps_cpu.setdefault(name, []).append(times.cpu_seconds[name])
    med = lambda d: {k: 1e3 * statistics.median(v) for k, v in d.items()}  # noqa: E731
    return {
        "total_ms": 1e3 * statistics.median(wall),
        "total_cpu_ms": 1e3 * statistics.median(cpu),
        "steps_ms": med(steps),
        "steps_cpu_ms": med(steps_cpu),
        "elements": len(label.vectors.elements),
        "coverage": label.coverage,
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--class-map", help="padded uint8 class map (.npy); default: the synthetic scene")
    ap.add_argument("--observed", help="padded bool observed mask (.npy)")
    ap.add_argument("--junction", action="store_true", help="add a crossing road (bounding-box crops help less)")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1, help="OpenCV threads (label generation: one keyframe a worker)")
    ap.add_argument("--out", help="write the results as JSON here")
    args = ap.parse_args(argv)
    cv2.setNumThreads(args.threads)

    if args.class_map:
        class_map = np.load(args.class_map)
        observed = np.load(args.observed) if args.observed else None
    else:
        scene = make_scene(junction=args.junction)
        class_map, observed = scene.class_map, scene.observed
    default = PostConfig()
    runs = {
        "default": time_config(class_map, observed, default, args.warmup, args.repeats),
        "reference": time_config(
            class_map, observed, dataclasses.replace(default, **REFERENCE), args.warmup, args.repeats
        ),
    }
    machine = f"{device_name('cpu')}, load {os.getloadavg()[0]:.1f}, cv2 threads {cv2.getNumThreads()}"
    print(f"post-processing of a {class_map.shape[0]}x{class_map.shape[1]} padded BEV "
          f"({pseudo_label_grid().pixels_per_metre:.0f} px/m, pad {PSEUDO_LABEL_PAD_PX}); {machine}")
    print(f"median of {args.repeats} after {args.warmup} warm-up calls, milliseconds (wall clock | process CPU time)")
    d, r = runs["default"], runs["reference"]
    print(f"{'step':<18}{'default':>9}{'ref':>8}{'ratio':>7} |{'default':>9}{'ref':>8}{'ratio':>7}")
    rows = [(k, d["steps_ms"][k], r["steps_ms"][k], d["steps_cpu_ms"][k], r["steps_cpu_ms"][k]) for k in d["steps_ms"]]
    rows.append(("total", d["total_ms"], r["total_ms"], d["total_cpu_ms"], r["total_cpu_ms"]))
    for name, w, wr, c, cr in rows:
        print(f"{name:<18}{w:>9.1f}{wr:>8.1f}{w / wr:>7.2f} |{c:>9.1f}{cr:>8.1f}{c / max(cr, 1e-9):>7.2f}")
    for name, run in runs.items():
        print(f"{name}: {run['elements']} elements, coverage {run['coverage']:.3f}")
    res = {"machine": machine, "shape": list(class_map.shape), "runs": runs}
    write_json(args.out, res)
    return res


if __name__ == "__main__":
    main()
