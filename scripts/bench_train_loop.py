"""Samples per second of the real training loop: Trainer on a simulated world with its data pipeline.

Each configuration is a Trainer that mapping.train.run.build_trainer builds on the world, as
scripts/train.py would, named preset:mode:batch:data_path:accel:
- preset tiny (+exp=demo's tiny model: 2 decoder layers, 30 queries, BEV at 1 m) or r50;
- mode plain (+exp=demo: MapTRv2 losses, Hungarian) or mask_aware (+exp=singletrip's method:
  the hybrid assignment with its Dice cost, masked Dice / BEV / focal, self direction) on
  corridor pseudo-labels (below); PV targets projected in both (the segmenter's images would
  add a per-sample cost to the loader path only);
- data_path loader (DataLoader, data.num_workers) or device (mapping.train.device_data);
- accel eager, graphs (train.cuda_graphs) or compile (train.compile=default).
Steps run through Trainer.train_step on batches the trainer's own loader yields, epochs
included. The configurations take turns, `--chunk` steps each, after `--warmup` steps each, so
drift of the machine hits them alike; samples/s is a configuration's samples over the wall
seconds of its own turns (synchronised at each turn's end), and every configuration's ratio
is against the first one, measured in the same process. A configuration that fails is
reported with its error and the others go on.

Corridor pseudo-labels: every training keyframe observes a band of +-7.5 m across the ego's
path with three occluded boxes (seeded by its token), the GT split by that mask into its
observed runs (mapping.geometry.split_element_by_mask), so predictions and labels are cut as
the mask-aware assignment meets them; written once under <data root>/bench_labels.

--check runs correctness checks first (meant for CUDA, where the tests do not run): the
batched assignment equals CP-SAT's optimum on random problems on the device; the device data
path equals the loader path; a plain step makes no host synchronisation (counted with
torch.cuda.set_sync_debug_mode("warn"): ok only at 0); the synchronisations of a mask-aware
step are counted; CUDA graphs give the eager forward's outputs. A table is printed last; --out writes JSON.

    PYTHONPATH=. python scripts/bench_train_loop.py --device cuda --check --out loop.json \\
        --configs tiny:plain:32:loader:eager tiny:plain:32:device:eager tiny:plain:64:device:graphs
    PMT_DATA_ROOT=/work/data/shared PYTHONPATH=. python scripts/bench_train_loop.py --device cpu --steps 6   # CPU, small
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import statistics
import sys
import traceback
import warnings
from pathlib import Path

import numpy as np
import torch
from hydra import compose, initialize_config_dir

from benchmarks.harness import Stopwatch, device_name, sync, write_json
from mapping.configs import register_configs, to_dataclass
from mapping.conventions import POLYGON_CLASSES, pseudo_label_grid
from mapping.data.records import MapElement, VectorMap
from mapping.data.source import SourceConfig, open_source
from mapping.data.store import WorldStore
from mapping.data.synthetic import WorldConfig
from mapping.geometry import split_element_by_mask
from mapping.labels.post import PseudoLabel
from mapping.labels.store import LabelStore, write_label_store
from mapping.model.config import ModelConfig
from mapping.train.assign import AssignConfig
from mapping.train.config import DataConfig, TrainConfig
from mapping.train.dataset import keyframes

CONF = Path(__file__).resolve().parents[1] / "conf"
CPU_CONFIGS = ["tiny:plain:1:loader:eager", "tiny:plain:1:device:eager", "tiny:plain:4:device:eager",
               "tiny:mask_aware:4:device:eager"]  # fmt: skip


# ----------------------------------------------------------------------------- configuration


@dataclasses.dataclass(frozen=True)
class Spec:
    preset: str
    mode: str
    batch: int
    data_path: str
    accel: str

    @staticmethod
    def parse(text: str) -> "Spec":
        parts = text.split(":")
        if len(parts) != 5:
            raise ValueError(f"a configuration is preset:mode:batch:data_path:accel, got {text!r}")
        spec = Spec(parts[0], parts[1], int(parts[2]), parts[3], parts[4])
        choices = {"preset": ("tiny", "r50"), "mode": ("plain", "mask_aware"), "data_path": ("loader", "device"),
                   "accel": ("eager", "graphs", "compile")}  # fmt: skip
        for name, allowed in choices.items():
            if getattr(spec, name) not in allowed:
                raise ValueError(f"{text}: {name} must be one of {allowed}, got {getattr(spec, name)!r}")
        return spec

    @property
    def name(self) -> str:
        return f"{self.preset}:{self.mode}:{self.batch}:{self.data_path}:{self.accel}"


def composed(spec: Spec, data_root: str, labels: Path | None, world: str):
    """The run's typed configs, composed as scripts/train.py would for this configuration."""
    exp = "+exp=demo" if spec.mode == "plain" else "+exp=[demo,singletrip]"
    overrides = [exp, f"world={world}", f"data_root={data_root}", "train.log_dir=null", "train.epochs=1000",
                 "data.pv_targets=projected", f"train.batch_size={spec.batch}", f"train.data_path={spec.data_path}",
                 f"train.cuda_graphs={spec.accel == 'graphs'}", f"train.compile={'default' if spec.accel == 'compile' else 'off'}"]  # fmt: skip
    if spec.mode == "mask_aware":
        overrides += [f"data.label_store={labels}", "data.min_coverage=0.0"]
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=overrides)
        if spec.preset == "r50":  # the R50 preset as it is, not the demo's shrunk decoder and BEV
            cfg.model = compose("config", overrides=["model=r50"]).model
    return cfg


# ----------------------------------------------------------------------------- corridor pseudo-labels


def corridor_mask(token: str, half_width_m: float = 7.5, holes: int = 3):
    grid = pseudo_label_grid()
    rng = np.random.default_rng(int(hashlib.sha256(token.encode()).hexdigest()[:8], 16))
    mask = np.zeros(grid.shape, bool)
    cols = np.abs((np.arange(grid.shape[1]) + 0.5) * grid.resolution - (grid.y_range[1] - grid.y_range[0]) / 2)
    mask[:, cols <= half_width_m] = True
    for _ in range(holes):  # occluders: 3-7 m along x, 2-4 m across
        h, w = (rng.uniform([3.0, 2.0], [7.0, 4.0]) / grid.resolution).astype(int)
        r, c = rng.integers(0, grid.shape[0] - h), rng.integers(0, grid.shape[1] - w)
        mask[r : r + h, c : c + w] = False
    return mask, grid


def corridor_labels(store, split: str, root: Path) -> LabelStore:
    """The bench's pseudo-label store (module docstring), built once; it records the world it was made from
    (the trainer checks a label store's data), one written before stores recorded theirs is rebuilt."""
    if (root / "index.json").is_file():
        found = LabelStore.open(root)
        if found.provenance is not None:
            return found
    labels = {}
    for kf in keyframes(store, split):
        mask, grid = corridor_mask(kf.sample.token)
        elements = []
        for e in kf.sample.map_ego.elements:
            closed = int(e.cls) in POLYGON_CLASSES
            for run in split_element_by_mask(e.points, closed, mask, grid, reclose_cut_polygons=True):
                elements.append(MapElement(e.cls, run.points))
        labels[kf.sample.token] = PseudoLabel(VectorMap(tuple(elements)), mask, float(mask.mean()))
    return write_label_store(root, "bench-corridor-v1", labels,
                             provenance=store.provenance.derived("labels", labels="bench-corridor-v1", split=split))


# ----------------------------------------------------------------------------- timing


class Loop:
    """One configuration's trainer stepping through its own loader, epoch after epoch."""

    def __init__(self, spec: Spec, trainer):
        self.spec, self.trainer = spec, trainer
        self.epoch, self.batches = -1, iter(())
        self.samples, self.seconds, self.turns = 0, 0.0, []

    def _next(self):
        try:
            return next(self.batches)
        except StopIteration:
            self.epoch += 1
            t = self.trainer
            t.sampler.set_epoch(self.epoch)
            t.train_set.set_epoch(self.epoch)
            t.net.train()
            self.batches = iter(t.loader)
            return next(self.batches)

    def run(self, steps: int, record: bool) -> None:
        n = 0
        with Stopwatch(self.trainer.device) as turn:
            for _ in range(steps):
                batch = self._next()
                self.trainer.train_step(batch)
                n += batch.size
        dt = turn.seconds
        if record:
            self.samples += n
            self.seconds += dt
            self.turns.append(n / dt)

    def result(self) -> dict:
        return {"samples_per_s": self.samples / self.seconds if self.seconds else float("nan"),
                "turn_median_samples_per_s": statistics.median(self.turns) if self.turns else float("nan"),
                "samples": self.samples, "seconds": self.seconds, "data_path": type(self.trainer.loader).__name__,
                "left_to_host": getattr(self.trainer.assigner, "left_to_host", None),
                "graphs": None if not hasattr(self.trainer.forward, "failed") else
                (self.trainer.forward.failed or "captured")}  # fmt: skip


# ----------------------------------------------------------------------------- checks


def check_assignment(device: torch.device, count: int) -> dict:
    from mapping.train.assign.checks import KINDS, batched_objectives, cpsat_objective, random_problem  # noqa: PLC0415

    rng = np.random.default_rng(0)
    problems = [random_problem(rng, KINDS[k % len(KINDS)] if k % 3 == 0 else "random") for k in range(count)]
    cfg = AssignConfig()
    with Stopwatch() as sw:
        got, left = batched_objectives(problems, cfg, str(device))
        want = [cpsat_objective(p, cfg) for p in problems]
    wrong = sum(a != b for a, b in zip(got, want))
    return {"problems": count, "wrong": wrong, "left_to_host": left, "ok": wrong == 0, "seconds": sw.seconds}


def check_data_path(t, steps: int = 3) -> dict:
    """The device path's batches equal the trainer's loader's (mapping.train.device_data), on its device."""
    from mapping.train.device_data import DeviceData  # noqa: PLC0415

    trainer_device = t.device
    device = DeviceData(t.train_set, t.cfg.batch_size, t.sampler, trainer_device)
    t.sampler.set_epoch(0), t.train_set.set_epoch(0)
    worst, names_ok = 0.0, True
    for k, (ref, got) in enumerate(zip(t.loader, device)):
        if k >= steps:
            break
        ref = ref.to(trainer_device)
        worst = max(worst, float((got.images - ref.images).abs().max()))
        g = ref.label_classes.shape[1]
        names_ok &= got.tokens == ref.tokens and torch.equal(got.label_classes[:, :g], ref.label_classes)
        for name in ("bev_seg", "bev_mask", "pv_seg", "pv_valid", "depth", "img_aug"):
            names_ok &= torch.equal(getattr(got, name), getattr(ref, name))
    return {"max_image_diff": worst, "targets_equal": bool(names_ok), "ok": bool(names_ok) and worst <= 1.0 / 255 + 1e-6}


def check_syncs(trainer, steps: int, expect_none: bool) -> dict:
    """Host synchronisations in `steps` training steps (CUDA only): counted with the sync debug mode's warnings."""
    loop = Loop(Spec("tiny", "plain", 1, "device", "eager"), trainer)
    loop.run(2, record=False)  # warm-up outside the count (first launches, cuDNN autotuning)
    sync(trainer.device)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            loop.run(steps, record=False)
        finally:
            torch.cuda.set_sync_debug_mode("default")
    syncs = [str(w.message).splitlines()[0] for w in caught if "synchroniz" in str(w.message).lower()]
    out = {"steps": steps, "syncs": len(syncs), "per_step": len(syncs) / steps, "first": syncs[:3]}
    return {**out, "ok": not syncs} if expect_none else out


def check_graphs(trainer) -> dict:
    """The graphed forward's outputs equal the eager forward's on one batch (same parameters)."""
    from mapping.train.accelerate import GraphedModel  # noqa: PLC0415

    batch = next(iter(trainer.loader)).to(trainer.device)
    graphed = GraphedModel(trainer.model, batch.size, trainer.amp)
    args = (batch.images, batch.intrinsics, batch.cam_to_ego, batch.img_aug)
    with trainer.autocast():
        out_g = graphed(*args)
        out_e = trainer.model(*args)
    if graphed.failed:
        return {"ok": False, "failed": graphed.failed}
    diff = max(float((a.float() - b.float()).abs().max()) for a, b in
               ((out_g.cls_logits, out_e.cls_logits), (out_g.points, out_e.points), (out_g.bev_seg, out_e.bev_seg)))  # fmt: skip
    return {"ok": diff < 1e-3, "max_abs_diff": diff}


# ----------------------------------------------------------------------------- main


def build(spec: Spec, args, store, labels_root: Path | None):
    from mapping.semantics.segmenters import SegmenterConfig  # noqa: PLC0415
    from mapping.train.run import build_trainer  # noqa: PLC0415

    cfg = composed(spec, args.data_root, labels_root, args.world)
    seg = to_dataclass(cfg.segmenter, SegmenterConfig)
    return build_trainer(store, to_dataclass(cfg.data, DataConfig), to_dataclass(cfg.train, TrainConfig),
                         to_dataclass(cfg.model, ModelConfig), to_dataclass(cfg.assign, AssignConfig), seg,
                         device=str(args.device), seed=0)  # fmt: skip


def table(results: dict, base: str | None) -> str:
    lines = ["| configuration | samples/s | step ms | x first | notes |", "|---|---|---|---|---|"]
    ref = results.get(base, {}).get("samples_per_s") if base else None
    for name, r in results.items():
        if "error" in r:
            lines.append(f"| {name} | - | - | - | {r['error'][:80]} |")
            continue
        batch = int(name.split(":")[2])
        sps = r["samples_per_s"]
        ratio = f"{sps / ref:.2f}" if ref else "-"
        notes = [f"left to host {r['left_to_host']}" if r.get("left_to_host") else "",
                 f"graphs: {r['graphs'][:40]}" if r.get("graphs") else ""]  # fmt: skip
        lines.append(f"| {name} | {sps:.1f} | {1e3 * batch / sps:.1f} | {ratio} | {' '.join(n for n in notes if n)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--configs", nargs="+", default=None, help="preset:mode:batch:data_path:accel (first: baseline)")
    p.add_argument("--world", default="default", help="conf/world option, simulated under the data root if missing")
    p.add_argument("--world-dir", type=Path, default=None, help="an existing world folder instead (scripts/simulate.py)")
    p.add_argument("--data-root", default=os.environ.get("PMT_DATA_ROOT", "data"))
    p.add_argument("--labels-root", type=Path, default=None, help="corridor labels (default <data root>/bench_labels)")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps per configuration")
    p.add_argument("--steps", type=int, default=20, help="timed steps per configuration")
    p.add_argument("--chunk", type=int, default=5, help="steps per turn")
    p.add_argument("--check", action="store_true", help="correctness checks first (module docstring)")
    p.add_argument("--check-problems", type=int, default=300)
    p.add_argument("--threads", type=int, default=1, help="torch threads on a CPU")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cpu":
        torch.set_num_threads(args.threads)
    specs = list(dict.fromkeys(Spec.parse(c) for c in (args.configs or CPU_CONFIGS)))  # each once, in order
    register_configs()
    with Stopwatch() as ready:
        if args.world_dir is not None:
            store = WorldStore.open(args.world_dir)
        else:
            with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
                world_cfg = to_dataclass(compose("config", overrides=[f"world={args.world}"]).world, WorldConfig)
            store = open_source(SourceConfig(), args.data_root, world=world_cfg, device=str(device), progress=False)
        labels_root = args.labels_root or Path(args.data_root) / "bench_labels" / Path(store.root).name
        if any(s.mode == "mask_aware" for s in specs) or args.check:
            corridor_labels(store, "train", labels_root)
    name = device_name(device)
    print(f"world {Path(store.root).name} ready in {ready.seconds:.1f} s; device {name}", flush=True)
    record: dict = {"device": name, "args": {k: str(v) for k, v in vars(args).items()}, "checks": {}, "loops": {}}
    if args.check:
        checks = record["checks"]
        checks["assignment_vs_cpsat"] = check_assignment(device, args.check_problems)
        print("check assignment:", checks["assignment_vs_cpsat"], flush=True)
        plain = build(Spec("tiny", "plain", 8, "loader", "eager"), args, store, labels_root)
        checks["device_data_vs_loader"] = check_data_path(plain)
        print("check data path:", checks["device_data_vs_loader"], flush=True)
        if device.type == "cuda":
            plain_dev = build(Spec("tiny", "plain", 8, "device", "eager"), args, store, labels_root)
            checks["syncs_plain"] = check_syncs(plain_dev, 4, expect_none=True)
            masked = build(Spec("tiny", "mask_aware", 8, "device", "eager"), args, store, labels_root)
            checks["syncs_mask_aware"] = check_syncs(masked, 4, expect_none=False)
            checks["graphs_forward"] = check_graphs(plain_dev)
            for k in ("syncs_plain", "syncs_mask_aware", "graphs_forward"):
                print(f"check {k}:", checks[k], flush=True)
            del plain_dev, masked
        del plain

    def save(loops: dict[str, Loop], final: bool) -> None:  # after every round: a run cut short keeps what it timed
        partial = {} if final else {k: {**v.result(), "partial": True} for k, v in loops.items() if v.turns}
        write_json(args.out, {**record, "loops": {**record["loops"], **partial}})

    save({}, final=False)
    loops: dict[str, Loop] = {}
    for spec in specs:
        try:
            with Stopwatch() as built:
                loops[spec.name] = Loop(spec, build(spec, args, store, labels_root))
            with Stopwatch() as warm:
                loops[spec.name].run(args.warmup, record=False)
            print(f"{spec.name}: built in {built.seconds:.1f} s, {args.warmup} warm-up steps in {warm.seconds:.1f} s",
                  flush=True)  # fmt: skip
        except Exception as e:  # noqa: BLE001 (report it, time the others)
            record["loops"][spec.name] = {"error": f"{type(e).__name__}: {e}"}
            traceback.print_exc()
            loops.pop(spec.name, None)
    done = 0
    while done < args.steps:
        n = min(args.chunk, args.steps - done)
        for name_, loop in list(loops.items()):
            try:
                loop.run(n, record=True)
            except Exception as e:  # noqa: BLE001
                record["loops"][name_] = {"error": f"{type(e).__name__}: {e}"}
                traceback.print_exc()
                loops.pop(name_)
        done += n
        save(loops, final=False)
    for name_, loop in loops.items():
        record["loops"][name_] = loop.result()
    ordered = {s.name: record["loops"][s.name] for s in specs if s.name in record["loops"]}
    record["loops"] = ordered
    save({}, final=True)
    print(f"\nreal training loop, {args.steps} timed steps per configuration (after {args.warmup}), device {name}")
    for k, v in record["checks"].items():
        print(f"check {k}: {'ok' if v.get('ok', True) else 'FAILED'} {json.dumps(v, default=str)[:160]}")
    print(table(ordered, specs[0].name if specs else None))
    sys.stdout.flush()
    return record


if __name__ == "__main__":
    main()
