"""Score a label store against the GT of another world with the same sensor data (Tab. 1 under other GT).

A world that differs from another only in records-only fields (mapping.data.synthetic.config:
the GT annotation conventions, the trips' alignment error) has the same images, so the label
store made on one can be scored against the other's GT without generating the labels again,
e.g. today's labels against HD-map-style annotations (world.annotation.enabled=true):

    python scripts/score_labels.py --labels data/labels/default-e2c5ea5d49a6/single_trip-8de32d95c25f \\
        --world data/worlds/default-<hash of the annotated world> --out label_eval_annotated.json

The worlds must share their sensor data (mapping.data.simulate.sensor_key) and the GT world
must hold every labelled keyframe. Prints the AP tables and writes the report of
mapping.labels.pipeline.label_eval (fields: scripts/make_pseudolabels.py) with `gt_world` added.
Label stores made under another alignment error are refused too: their keyframes' recorded
poses differ, so the labels sit in other ego frames than the GT world's samples.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mapping.data.io import DataError, atomic_write_json
from mapping.data.simulate import sensor_key
from mapping.data.store import WorldStore
from mapping.labels.pipeline import label_eval
from mapping.labels.store import LabelStore


def _sensors(store: WorldStore) -> str:
    meta = store.meta
    return meta.get("sensors") or sensor_key(meta["config"], meta["sim_version"])


def _poses(store: WorldStore) -> dict:
    return {f.token: f.ego_to_world.round(9).tolist() for t in store.trips() for f in t.keyframes}


def score(labels_dir: str | Path, world_dir: str | Path) -> dict:
    """label_eval of the store against the world's GT (DataError when the worlds' sensors or poses differ)."""
    labels = LabelStore.open(labels_dir)
    gt = WorldStore.open(world_dir)
    made_on = WorldStore.open(Path(labels.root).parents[2] / "worlds" / Path(labels.root).parent.name)
    if _sensors(made_on) != _sensors(gt):
        raise DataError(f"{world_dir}: its sensor data differ from {made_on.root}'s, where {labels_dir} was made")
    if _poses(made_on) != _poses(gt):
        raise DataError(f"{world_dir}: its recorded keyframe poses differ from {made_on.root}'s (another pose "
                        "error level): the labels' ego frames are not its samples'")
    missing = set(labels.coverage) - {s.token for s in gt.samples()}
    if missing:
        raise DataError(f"{world_dir}: no GT for {len(missing)} labelled keyframes, e.g. {sorted(missing)[0]}")
    return {**label_eval(labels, gt, made_on=made_on).to_json(), "gt_world": str(gt.root)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--labels", required=True, help="a complete label store (data/labels/<world>/<mode>-<hash>)")
    ap.add_argument("--world", required=True, help="the world whose GT scores it (same sensor data)")
    ap.add_argument("--out", help="write the report as JSON")
    args = ap.parse_args()
    report = score(args.labels, args.world)
    print(f"{args.labels} against the GT of {report['gt_world']}\n")
    print(report["markdown"])
    if args.out:
        atomic_write_json(Path(args.out), report)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
