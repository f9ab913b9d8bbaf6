"""Benchmark of the synthetic segmenter: ms per image of each preset against segmenter=synthetic in one process.

Reads the first `--images` camera images of a simulated world's first trip once (RGB, fine labels,
depth, poses: mapping.labels.segment_cache.segment_image's request), then times
`SyntheticSegmenter.segment` per preset over `--repeat` rounds, presets interleaved within a round
(so load from other jobs falls on every preset alike), and prints the median ms per image and the
ratio to the baseline `synthetic` (today's stand-in). Presets are conf/segmenter/<name>.yaml, their
defaults chain followed; the script uses only APIs that predate the error models, so
`PYTHONPATH=<an older checkout> python scripts/bench_segmenter.py --presets synthetic` times that
checkout's stand-in on the same images (the switch-off speed check, back to back).

Usage: PYTHONPATH=. python scripts/bench_segmenter.py --world data/worlds/default-<hash> \\
           --presets synthetic_clean synthetic_realistic synthetic_hard [--out bench_segmenter.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
from pathlib import Path

from omegaconf import OmegaConf

from benchmarks.harness import device_name, interleaved_times, write_json
from mapping.configs import to_dataclass
from mapping.data.io import read_depth, read_image
from mapping.data.store import WorldStore
from mapping.semantics.segmenters import SegmenterConfig, SegmentRequest

try:
    from mapping.semantics.factory import make_segmenter
except ImportError:  # checkouts before the factory module
    from mapping.semantics.segmenters import make_segmenter

CONF = Path(__file__).resolve().parents[1] / "conf" / "segmenter"


def load_preset(name: str):
    """conf/segmenter/<name>.yaml merged over its defaults chain (the schema entries left to the dataclass)."""
    path = CONF / f"{name}.yaml"
    if not path.is_file():
        raise SystemExit(f"--presets: no preset {path}")
    node = OmegaConf.load(path)
    base = OmegaConf.create({})
    for entry in node.get("defaults", []):
        if isinstance(entry, str) and entry not in ("_self_", "segmenter_schema"):
            base = OmegaConf.merge(base, load_preset(entry))
    return OmegaConf.merge(base, {k: v for k, v in node.items() if k != "defaults"})


def requests(store: WorldStore, count: int) -> list[SegmentRequest]:
    """The first `count` requests of the world's first trip, as segment_image builds them (the camera fields only
    where this checkout's SegmentRequest has them)."""
    posed = "cam_to_world" in {f.name for f in dataclasses.fields(SegmentRequest)}
    trip = store.trips()[0]
    out = []
    for frame in trip.frames:
        for cam in trip.cameras:
            if len(out) == count:
                return out
            name = cam.name
            if name not in frame.images:
                continue
            ego = frame.ego_to_world_true if frame.ego_to_world_true is not None else frame.pose_of(name)
            pose = dict(intrinsics=cam.intrinsics, cam_to_world=ego @ cam.cam_to_ego, location=trip.location)
            out.append(SegmentRequest(
                read_image(store.path(frame.images[name]), rgb=True), f"{frame.token}/{name}",
                read_image(store.path(frame.labels[name]), rgb=False) if name in frame.labels else None,
                read_depth(store.path(frame.depths[name])) if name in frame.depths else None,
                night=trip.time_of_day == "night", image_path=frame.images[name], **(pose if posed else {})))
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--world", required=True, help="a simulated world folder")
    ap.add_argument("--presets", nargs="+", default=["synthetic_realistic"], help="besides the baseline synthetic")
    ap.add_argument("--images", type=int, default=24)
    ap.add_argument("--repeat", type=int, default=5, help="rounds (the median is over rounds)")
    ap.add_argument("--out", help="write the results as JSON")
    args = ap.parse_args(argv)
    names = ["synthetic"] + [p for p in args.presets if p != "synthetic"]
    segmenters = {n: make_segmenter(to_dataclass(load_preset(n), SegmenterConfig)) for n in names}
    reqs = requests(WorldStore.open(args.world), args.images)
    if not reqs:
        raise SystemExit(f"{args.world}: no camera images in its first trip")
    for s in segmenters.values():  # warm-up: lazy imports, caches of the world-anchored models
        s.segment(reqs[0])
    rounds = {n: (lambda s=s: [s.segment(r) for r in reqs]) for n, s in segmenters.items()}  # presets take turns
    ms = {n: [1e3 * t / len(reqs) for t in v] for n, v in interleaved_times(rounds, None, 0, args.repeat).items()}
    h, w = reqs[0].rgb.shape[:2]
    res = {"machine": device_name("cpu"), "world": str(args.world),
           "images": len(reqs), "size": [w, h], "repeat": args.repeat,
           "presets": {n: {"ms_per_image_median": statistics.median(v), "ms_rounds": v} for n, v in ms.items()}}
    base = res["presets"]["synthetic"]["ms_per_image_median"]
    for r in res["presets"].values():
        r["ratio_to_synthetic"] = r["ms_per_image_median"] / base
    write_json(args.out, res)
    print(json.dumps(res, indent=1))
    print(f"\n{len(reqs)} images {w}x{h} of {args.world}, median of {args.repeat} rounds")
    for n, r in res["presets"].items():
        print(f"  {n:20s} {r['ms_per_image_median']:8.2f} ms/image  {r['ratio_to_synthetic']:.2f}x synthetic")
    return res


if __name__ == "__main__":
    main()
