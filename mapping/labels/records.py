"""Frozen records of what crosses the label pipeline's stage borders, with their JSON form on disk.

Reconstruction stage (mapping.labels.reconstruct), per group folder:
- `FieldRecord` is field.json: the group, its trips and local origin, and `FieldStats`
  (how the field was optimised: engine.recon.optimize.OptimiseStats plus load / memory / sizes);
- `RenderRecord` is bev-<hash>/index.json: the `RenderSettings` (their JSON is what the
  render folder's hash covers), one `KeyframeRender` per keyframe and `RenderStats`;
- `GroupResult` joins a field and one render; `StoredBev` is one keyframe's stored render.
Label stage (mapping.labels.pipeline):
- `GroupMarker` is groups/<group>.json of a label store, written once a group's labels are;
- `LabelEval` is a run's label_eval.json (Tab. 1 AP per split, per-keyframe coverage, stage times).

`to_json` gives exactly the layout earlier versions wrote, and `from_json` reads those files
(fields added later read as None or their default), so existing caches stay valid; a missing
or malformed field is a DataError naming the file.
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from engine.recon.records import OptimiseStats
from mapping.conventions import BevGrid
from mapping.data.io import DataError, confined
from mapping.data.provenance import Provenance, optional

RECON_VERSION = 2  # 2: field kept, renders keyed by their own settings
LABEL_EVAL_VERSION = 1


def _opt(d: Mapping, key: str, kind):
    v = d.get(key)
    return None if v is None else kind(v)


def _floats(d: Mapping | None) -> dict[str, float] | None:
    return None if d is None else {str(k): float(v) for k, v in d.items()}


class _Parse:
    """Context: KeyError / TypeError / ValueError while parsing `what` become a DataError naming it."""

    def __init__(self, what):
        self.what = what

    def __enter__(self):
        return self

    def __exit__(self, kind, exc, tb):
        if kind is not None and issubclass(kind, (KeyError, TypeError, ValueError, AttributeError)) and \
                not issubclass(kind, DataError):
            raise DataError(f"{self.what}: missing or malformed field ({exc!r})") from exc
        return False


# ------------------------------------------------------------------------------------------------
# reconstruction stage


@dataclass(frozen=True)
class FieldStats:
    """How a group's surfel field was made (field.json "stats"; flat JSON: the optimiser's fields first)."""

    optimise: OptimiseStats
    segment_seconds: float | None  # this run's segmentation (~0 where an earlier run cached the trips')
    load_seconds: float | None  # images, segmentations, LiDAR, meshgrid, model
    peak_memory_mib: float | None  # peak RSS (CPU) or CUDA allocation while loading, optimising, rendering
    num_surfels: int | None
    num_views: int | None
    device: str | None
    lidar: bool | None  # the LiDAR z term was on

    def to_json(self) -> dict:
        return {**self.optimise.to_json(), "segment_seconds": self.segment_seconds, "load_seconds": self.load_seconds,
                "peak_memory_mib": self.peak_memory_mib, "num_surfels": self.num_surfels, "num_views": self.num_views,
                "device": self.device, "lidar": self.lidar}

    @classmethod
    def from_json(cls, d: Mapping) -> "FieldStats":
        return cls(OptimiseStats.from_json(d), _opt(d, "segment_seconds", float), _opt(d, "load_seconds", float),
                   _opt(d, "peak_memory_mib", float), _opt(d, "num_surfels", int), _opt(d, "num_views", int),
                   _opt(d, "device", str), _opt(d, "lidar", bool))


@dataclass(frozen=True)
class FieldRecord:
    """field.json of a group folder: written after field.pt, so its presence means the field is complete."""

    group: str
    location: str
    trips: tuple[str, ...]
    poses: str  # "recorded", or "true" (synthetic worlds' true poses)
    origin: tuple[float, float, float]  # the local frame's origin in the world (mean trip position)
    field: str  # the parameters' file, relative to the group folder
    stats: FieldStats
    version: int = RECON_VERSION
    provenance: Provenance | None = None  # what the field was built from (None: written before records existed)

    def to_json(self) -> dict:
        d = {"version": self.version, "group": self.group, "location": self.location, "trips": list(self.trips),
             "poses": self.poses, "origin": list(self.origin), "field": self.field, "stats": self.stats.to_json()}
        return d if self.provenance is None else {**d, "provenance": self.provenance.to_json()}

    @classmethod
    def from_json(cls, d: Mapping, where: str = "field.json") -> "FieldRecord":
        with _Parse(where):
            return cls(str(d["group"]), str(d["location"]), tuple(str(t) for t in d["trips"]), str(d["poses"]),
                       tuple(float(x) for x in d["origin"]), str(d["field"]), FieldStats.from_json(d["stats"]),
                       int(d["version"]), optional(d, where))


@dataclass(frozen=True)
class RenderGrid:
    """The unpadded BEV grid of a render and its margin."""

    x_range: tuple[float, float]
    y_range: tuple[float, float]
    resolution: float  # metres per pixel
    pad_px: int  # margin rendered on every side

    def grid(self) -> BevGrid:
        return BevGrid(tuple(self.x_range), tuple(self.y_range), self.resolution)

    def to_json(self) -> dict:
        return {"x_range": list(self.x_range), "y_range": list(self.y_range), "resolution": self.resolution,
                "pad_px": self.pad_px}

    @classmethod
    def from_json(cls, d: Mapping) -> "RenderGrid":
        return cls(tuple(float(x) for x in d["x_range"]), tuple(float(y) for y in d["y_range"]),
                   float(d["resolution"]), int(d["pad_px"]))


@dataclass(frozen=True)
class RenderSettings:
    """Everything a group's BEV renders depend on besides the optimised field (its JSON keys bev-<hash>)."""

    grid: RenderGrid
    alpha_threshold: float
    camera_height: float

    def to_json(self) -> dict:
        return {"grid": self.grid.to_json(), "alpha_threshold": self.alpha_threshold,
                "camera_height": self.camera_height}

    @classmethod
    def from_json(cls, d: Mapping) -> "RenderSettings":
        return cls(RenderGrid.from_json(d["grid"]), float(d["alpha_threshold"]), float(d["camera_height"]))


@dataclass(frozen=True)
class KeyframeRender:
    trip: str
    file: str  # the keyframe's StoredBev, relative to the group folder
    coverage: float  # observed fraction of the unpadded range


@dataclass(frozen=True)
class RenderStats:
    bev_seconds: float | None
    bev_per_keyframe_s: float | None


@dataclass(frozen=True)
class RenderRecord:
    """bev-<hash>/index.json: written after every keyframe's file."""

    name: str  # bev-<hash of settings>
    settings: RenderSettings
    keyframes: dict[str, KeyframeRender]
    stats: RenderStats
    version: int = RECON_VERSION
    provenance: Provenance | None = None  # the field's record and these settings (None: written before records)

    def to_json(self) -> dict:
        d = {"version": self.version, "name": self.name, "settings": self.settings.to_json(),
             "keyframes": {t: {"trip": k.trip, "file": k.file, "coverage": k.coverage}
                           for t, k in self.keyframes.items()},
             "stats": {"bev_seconds": self.stats.bev_seconds, "bev_per_keyframe_s": self.stats.bev_per_keyframe_s}}
        return d if self.provenance is None else {**d, "provenance": self.provenance.to_json()}

    @classmethod
    def from_json(cls, d: Mapping, where: str = "index.json") -> "RenderRecord":
        with _Parse(where):
            kf = {str(t): KeyframeRender(str(k["trip"]), str(k["file"]), float(k["coverage"]))
                  for t, k in d["keyframes"].items()}
            st = d.get("stats", {})
            return cls(str(d["name"]), RenderSettings.from_json(d["settings"]), kf,
                       RenderStats(_opt(st, "bev_seconds", float), _opt(st, "bev_per_keyframe_s", float)),
                       int(d["version"]), optional(d, where))


@dataclass(frozen=True)
class StoredBev:
    """One keyframe's stored BEV render over the padded grid (engine.recon.bev.BevRender without alpha)."""

    classes: np.ndarray  # (H, W) uint8 road classes, MASK where not observed
    observed: np.ndarray  # (H, W) bool
    rgb: np.ndarray  # (H, W, 3) uint8
    height: np.ndarray  # (H, W) float32 world z, NaN where nothing was rendered

    FIELDS = ("classes", "observed", "rgb", "height")

    @classmethod
    def read(cls, path: str | os.PathLike) -> "StoredBev":
        try:
            with np.load(path, allow_pickle=False) as z:
                return cls(*(z[k] for k in cls.FIELDS))
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:  # BadZipFile: truncated
            raise DataError(f"{path}: not a readable BEV render ({type(e).__name__}: {e})") from e


@dataclass(frozen=True)
class GroupResult:
    """A finished group: its folder, its field and one of its renders."""

    root: Path
    field: FieldRecord
    render: RenderRecord

    @property
    def group(self) -> str:
        return self.field.group

    @property
    def keyframes(self) -> dict[str, KeyframeRender]:
        return self.render.keyframes

    def bev(self, token: str) -> StoredBev:
        entry = self.render.keyframes.get(token)
        if entry is None:
            raise KeyError(f"{self.root}: no keyframe {token!r} in render {self.render.name!r}")
        return StoredBev.read(self.bev_path(token))

    def bev_path(self, token: str) -> Path:
        """The stored render of a keyframe of this render (its reference must stay inside the group folder)."""
        return confined(self.root, self.render.keyframes[token].file, f"{self.root}: keyframe {token!r} file")


# ------------------------------------------------------------------------------------------------
# label stage


@dataclass(frozen=True)
class GroupMarker:
    """groups/<group>.json of a label store: the group's labels are written (JSON: recon {folder, render,
    stats} with the field's and the render's stats in one flat dict, as before)."""

    group: str
    trips: tuple[str, ...]
    coverage: dict[str, float]  # keyframe -> post-processed coverage m
    post_seconds: dict[str, float]  # keyframe -> post-processing wall clock
    post_cpu_seconds: dict[str, float] | None  # keyframe -> its process CPU time (None: markers before the field)
    recon_folder: str  # the group's reconstruction folder
    render: str  # the render folder (bev-<hash>) the labels came from
    field_stats: FieldStats
    render_stats: RenderStats

    def to_json(self) -> dict:
        stats = {**self.field_stats.to_json(), "bev_seconds": self.render_stats.bev_seconds,
                 "bev_per_keyframe_s": self.render_stats.bev_per_keyframe_s}
        out = {"group": self.group, "trips": list(self.trips), "coverage": dict(self.coverage),
               "post_seconds": dict(self.post_seconds)}
        if self.post_cpu_seconds is not None:
            out["post_cpu_seconds"] = dict(self.post_cpu_seconds)
        return {**out, "recon": {"folder": self.recon_folder, "render": self.render, "stats": stats}}

    @classmethod
    def from_json(cls, d: Mapping, where: str = "group marker") -> "GroupMarker":
        with _Parse(where):
            st = d["recon"]["stats"]
            return cls(str(d["group"]), tuple(str(t) for t in d["trips"]), _floats(d["coverage"]),
                       _floats(d.get("post_seconds", {})), _floats(d.get("post_cpu_seconds")),
                       str(d["recon"]["folder"]), str(d["recon"]["render"]), FieldStats.from_json(st),
                       RenderStats(_opt(st, "bev_seconds", float), _opt(st, "bev_per_keyframe_s", float)))


@dataclass(frozen=True)
class Spread:
    """Summary of a list of values; n = 0: the others are None."""

    n: int
    mean: float | None = None
    median: float | None = None
    p95: float | None = None
    min: float | None = None
    max: float | None = None

    @classmethod
    def of(cls, values) -> "Spread":
        v = np.asarray(list(values), dtype=np.float64)
        if not v.size:
            return cls(0)
        return cls(int(v.size), float(v.mean()), float(np.median(v)), float(np.quantile(v, 0.95)), float(v.min()),
                   float(v.max()))

    def to_json(self) -> dict:
        if self.n == 0:
            return {"n": 0}
        return {"n": self.n, "mean": self.mean, "median": self.median, "p95": self.p95, "min": self.min,
                "max": self.max}

    @classmethod
    def from_json(cls, d: Mapping) -> "Spread":
        if int(d["n"]) == 0:
            return cls(0)
        return cls(int(d["n"]), *(float(d[k]) for k in ("mean", "median", "p95", "min", "max")))


@dataclass(frozen=True)
class GroupTiming:
    """One group's stage times as recorded when each stage ran (cached stages keep their first run's)."""

    trips: tuple[str, ...]
    num_keyframes: int
    segment_s: float | None
    load_s: float | None
    optimise_s: float | None
    optimise_steps: int | None
    it_per_s: float | None
    bev_s: float | None
    bev_per_keyframe_s: float | None
    post_s: float
    post_cpu_s: float | None
    num_surfels: int | None
    num_views: int | None
    peak_memory_mib: float | None
    device: str | None
    concurrent: int = 1  # groups optimised together with it

    @property
    def total_s(self) -> float:
        return sum(t or 0.0 for t in (self.segment_s, self.load_s, self.optimise_s, self.bev_s, self.post_s))

    @classmethod
    def of(cls, marker: GroupMarker) -> "GroupTiming":
        f, o = marker.field_stats, marker.field_stats.optimise
        cpu = sum(marker.post_cpu_seconds.values()) if marker.post_cpu_seconds is not None else None
        return cls(marker.trips, len(marker.coverage), f.segment_seconds, f.load_seconds, o.seconds, o.steps,
                   o.it_per_s, marker.render_stats.bev_seconds, marker.render_stats.bev_per_keyframe_s,
                   sum(marker.post_seconds.values()), cpu, f.num_surfels, f.num_views, f.peak_memory_mib, f.device,
                   o.concurrent)

    def to_json(self) -> dict:
        return {"trips": list(self.trips), "num_keyframes": self.num_keyframes, "segment_s": self.segment_s,
                "load_s": self.load_s, "optimise_s": self.optimise_s, "optimise_steps": self.optimise_steps,
                "it_per_s": self.it_per_s, "bev_s": self.bev_s, "bev_per_keyframe_s": self.bev_per_keyframe_s,
                "post_s": self.post_s, "post_cpu_s": self.post_cpu_s, "num_surfels": self.num_surfels,
                "num_views": self.num_views, "peak_memory_mib": self.peak_memory_mib, "device": self.device,
                "concurrent": self.concurrent, "total_s": self.total_s}

    @classmethod
    def from_json(cls, d: Mapping) -> "GroupTiming":
        return cls(tuple(d["trips"]), int(d["num_keyframes"]), _opt(d, "segment_s", float), _opt(d, "load_s", float),
                   _opt(d, "optimise_s", float), _opt(d, "optimise_steps", int), _opt(d, "it_per_s", float),
                   _opt(d, "bev_s", float), _opt(d, "bev_per_keyframe_s", float), float(d["post_s"]),
                   _opt(d, "post_cpu_s", float), _opt(d, "num_surfels", int), _opt(d, "num_views", int),
                   _opt(d, "peak_memory_mib", float), _opt(d, "device", str), int(d.get("concurrent", 1)))


@dataclass(frozen=True)
class LabelTimings:
    groups: dict[str, GroupTiming]
    post_per_keyframe_s: Spread
    post_cpu_per_keyframe_s: Spread
    wall_s: float | None = None  # the run's own wall clock, when the process that finished the store measured it

    @property
    def total_s(self) -> float:
        """Sum over groups of their stage times (the sequential cost; wall_s is the elapsed time)."""
        return sum(g.total_s for g in self.groups.values())

    def to_json(self) -> dict:
        return {"groups": {n: g.to_json() for n, g in self.groups.items()},
                "post_per_keyframe_s": self.post_per_keyframe_s.to_json(),
                "post_cpu_per_keyframe_s": self.post_cpu_per_keyframe_s.to_json(),
                "group_total_s": Spread.of(g.total_s for g in self.groups.values()).to_json(),
                "total_s": self.total_s, "wall_s": self.wall_s}

    @classmethod
    def from_json(cls, d: Mapping) -> "LabelTimings":
        return cls({str(n): GroupTiming.from_json(g) for n, g in d["groups"].items()},
                   Spread.from_json(d["post_per_keyframe_s"]), Spread.from_json(d["post_cpu_per_keyframe_s"]),
                   _opt(d, "wall_s", float))


@dataclass(frozen=True)
class KeyframeEval:
    split: str | None  # None: a keyframe of no split the world lists
    group: str
    coverage: float
    post_s: float | None
    post_cpu_s: float | None


@dataclass(frozen=True)
class SplitAp:
    """Chamfer AP of the labels as predictions (score 1) over one split's keyframes (or "all")."""

    full: dict  # mapping.eval.chamfer_ap.ChamferApResult.to_dict(): mAP, AP per class and threshold, counts
    observed: dict  # the same over each label's observed area only
    coverage: Spread


@dataclass(frozen=True)
class LabelEval:
    """label_eval.json: what scripts/make_pseudolabels.py writes into its run directory."""

    store: str  # the label store folder
    world: str  # the world folder
    mode: str  # single_trip | multi_trip
    overrides: tuple[str, ...]  # the run's Hydra task overrides
    grid: BevGrid  # the label grid
    ap: dict[str, SplitAp]  # per split and "all"
    keyframes: dict[str, KeyframeEval]
    timings: LabelTimings
    markdown: str  # the AP tables as printed
    version: int = LABEL_EVAL_VERSION

    def to_json(self) -> dict:
        return {
            "version": self.version, "store": self.store, "world": self.world, "mode": self.mode,
            "overrides": list(self.overrides),
            "grid": {"x_range": list(self.grid.x_range), "y_range": list(self.grid.y_range),
                     "resolution": self.grid.resolution},
            "ap": {s: {"full": a.full, "observed": a.observed, "coverage": a.coverage.to_json()}
                   for s, a in self.ap.items()},
            "keyframes": {t: {"split": k.split, "group": k.group, "coverage": k.coverage, "post_s": k.post_s,
                              "post_cpu_s": k.post_cpu_s} for t, k in self.keyframes.items()},
            "timings": self.timings.to_json(), "markdown": self.markdown,
        }

    @classmethod
    def from_json(cls, d: Mapping, where: str = "label_eval.json") -> "LabelEval":
        with _Parse(where):
            if d.get("version") != LABEL_EVAL_VERSION:
                raise DataError(f"{where}: unsupported label_eval version {d.get('version')!r}")
            g = d["grid"]
            ap = {str(s): SplitAp(dict(a["full"]), dict(a["observed"]), Spread.from_json(a["coverage"]))
                  for s, a in d["ap"].items()}
            kf = {str(t): KeyframeEval(_opt(k, "split", str), str(k["group"]), float(k["coverage"]),
                                       _opt(k, "post_s", float), _opt(k, "post_cpu_s", float))
                  for t, k in d["keyframes"].items()}
            return cls(str(d["store"]), str(d["world"]), str(d["mode"]), tuple(d.get("overrides", ())),
                       BevGrid(tuple(g["x_range"]), tuple(g["y_range"]), float(g["resolution"])), ap, kf,
                       LabelTimings.from_json(d["timings"]), str(d.get("markdown", "")), int(d["version"]))
