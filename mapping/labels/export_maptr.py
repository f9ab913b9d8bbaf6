"""Pseudo-labels and masks in the form MapTR-family code reads (MapTRv2's nuScenes info files).

An info file is a pickle of ``{"infos": [info, ...], "metadata": {"version": ...}}``, one
info dict per keyframe, as tools/maptrv2/custom_nusc_map_converter.py writes it:
token, prev, next, scene_token, frame_idx, timestamp, map_location, lidar_path, sweeps,
cams (per camera: data_path, type, sample_data_token, sensor2ego_*, ego2global_*,
timestamp, sensor2lidar_rotation / _translation, cam_intrinsic), can_bus (18 values),
lidar2ego_* and ego2global_* (translation [x, y, z], rotation [w, x, y, z]), and
``annotation``: {"divider": [...], "ped_crossing": [...], "boundary": [...]}, each a list
of (N, 2) float arrays in MapTR's map frame. That frame is the planar LiDAR frame of the
sample: origin at the LIDAR_TOP xy, rotated by the yaw of lidar2global's x axis, so x
points right and y forward; the patch is point_cloud_range's x in [-15, 15] by y in
[-30, 30] m. Ped crossings are closed rings (first == last), exteriors clockwise.

Pseudo-labels (this project's ego frame, mapping.labels.store) are moved into that frame
and clipped to the patch. Their observed mask goes to ``pseudo_masks/<token>.png``
(uint8, 255 = observed) on a canvas in the orientation of MapTRv2's gt_semantic_mask:
row r covers y in [-30 + r s, -30 + (r + 1) s), column c covers x in [-15 + c s, ...)
(s = canvas_resolution); cells outside the pseudo-label's range are unobserved. Each
exported info gains ``pseudo_mask_path`` (relative to the info file's folder) and
``pseudo_coverage`` (the store's coverage, over this project's BEV range).

The pickles reference numpy as ``numpy.core`` (not numpy 2's ``numpy._core``), so the
numpy 1.x environments MapTR runs in can load them.
"""

from __future__ import annotations

import copy
import io
import logging
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import shapely

from mapping.conventions import MAP_CLASS_NAMES, BevGrid
from mapping.data.io import DataError, atomic_write_bytes, write_image
from mapping.data.nuscenes.export import LIDAR_ROTATION
from mapping.data.nuscenes.format import LIDAR, pose_matrix
from mapping.data.records import MapElement, VectorMap
from mapping.data.synthetic.gt import planar_pose
from mapping.geometry import crop_vector_map
from mapping.labels.post import PseudoLabel
from mapping.labels.store import LabelStore

log = logging.getLogger(__name__)
MASK_DIR = "pseudo_masks"
CAN_BUS_DIMS = 18


@dataclass(frozen=True)
class MaptrExportConfig:
    """Hydra group `maptr` (scripts/export_maptr.py)."""

    label_store: str = ""  # pseudo-label store folder of the train split (mapping.labels.store); scripts: or "auto"
    out_dir: str = ""  # where the info files and pseudo_masks/ go
    point_cloud_range: tuple[float, ...] = (-15.0, -30.0, -2.0, 15.0, 30.0, 2.0)  # MapTRv2's nuScenes range
    canvas_resolution: float = 0.05  # m per mask pixel: a 1200 x 600 canvas, the pseudo-labels' own resolution
    min_coverage: float = 0.0  # samples whose pseudo-label covers less are left out (tau_m)
    info_prefix: str = "nuscenes"  # <prefix>_map_infos_temporal_<split>.pkl, MapTRv2's naming
    data_prefix: str = "./data/nuscenes"  # prepended to dataroot-relative file names, MapTR's layout
    max_sweeps: int = 10
    # samples to export without a pseudo-label (a store made for other scenes or splits, or on other data):
    # an error unless allowed, then a warning; a store holding none of them is always an error
    allow_missing: bool = False

    def __post_init__(self) -> None:
        if len(self.point_cloud_range) != 6:
            raise ValueError(f"point_cloud_range must be 6 numbers, got {self.point_cloud_range}")
        object.__setattr__(self, "point_cloud_range", tuple(float(v) for v in self.point_cloud_range))
        self.patch_grid  # noqa: B018 - BevGrid validates the ranges and the resolution
        if not 0.0 <= self.min_coverage <= 1.0:
            raise ValueError(f"min_coverage must be in [0, 1], got {self.min_coverage}")

    @property
    def patch_grid(self) -> BevGrid:
        """The patch as a grid over MapTR's map frame (x right, y forward)."""
        r = self.point_cloud_range
        return BevGrid((r[0], r[3]), (r[1], r[4]), self.canvas_resolution)

    def info_name(self, split: str) -> str:
        return f"{self.info_prefix}_map_infos_temporal_{split}.pkl"


# ----------------------------------------------------------------------------- frames


def _pose(info: dict, prefix: str) -> np.ndarray:
    try:
        return pose_matrix(info[f"{prefix}_translation"], info[f"{prefix}_rotation"])
    except KeyError as e:
        raise DataError(f"info {info.get('token')!r}: missing field {e.args[0]!r}") from e


def maptr_from_ego(info: dict) -> np.ndarray:
    """(3, 3) planar transform from the sample's ego frame (this project's GT / pseudo-label
    frame) to MapTR's map frame."""
    return maptr_from_ego_pose(_pose(info, "ego2global"), _pose(info, "lidar2ego"))


def maptr_from_ego_pose(ego_to_world: np.ndarray, lidar_to_ego: np.ndarray | None) -> np.ndarray:
    """maptr_from_ego from the sample's poses; lidar_to_ego None (a synthetic sample, whose LiDAR is in
    the ego frame): nuScenes' LIDAR_TOP mounting (x right, y forward) at the ego origin."""
    if lidar_to_ego is None:
        lidar_to_ego = np.eye(4)
        lidar_to_ego[:3, :3] = LIDAR_ROTATION
    world_from_ego = planar_pose(ego_to_world)
    world_from_maptr = planar_pose(np.asarray(ego_to_world) @ lidar_to_ego)
    return np.linalg.inv(world_from_maptr) @ world_from_ego


def maptr_results(predictions: dict[str, Sequence], maptr_from: dict[str, np.ndarray]) -> dict:
    """Predictions (token -> ScoredElements in the ego frame) as MapTR's results file (nuscmap_results.json,
    NuScenesMapDataset._format_bbox): {"meta", "results": [{"sample_token", "vectors": [{"pts", "pts_num",
    "cls_name", "type", "confidence_level"}]}]}, points in each sample's map frame (maptr_from[token])."""
    out = []
    for token, elements in predictions.items():
        m = maptr_from[token]
        vectors = []
        for e in elements:
            pts = np.asarray(e.points, np.float64) @ m[:2, :2].T + m[:2, 2]
            vectors.append({"pts": pts.tolist(), "pts_num": len(pts), "cls_name": MAP_CLASS_NAMES[int(e.cls)],
                            "type": int(e.cls), "confidence_level": float(e.score)})  # fmt: skip
        out.append({"sample_token": token, "vectors": vectors})
    meta = {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False, "use_external": False}
    return {"meta": meta, "results": out}


def annotation_from_vectors(vectors: VectorMap, maptr_from_frame: np.ndarray, cfg: MaptrExportConfig) -> dict:
    """Elements of a frame -> MapTR's annotation dict (map frame, clipped to the patch)."""
    moved = crop_vector_map(vectors.transformed(maptr_from_frame), cfg.patch_grid)
    out: dict[str, list[np.ndarray]] = {name: [] for name in MAP_CLASS_NAMES}
    for e in moved.elements:
        pts = np.asarray(e.points, dtype=np.float64)
        if e.is_polygon:
            pts = pts if not shapely.LinearRing(pts).is_ccw else pts[::-1]  # MapTR's exteriors run clockwise
        out[MAP_CLASS_NAMES[int(e.cls)]].append(pts)
    return out


def vectors_from_annotation(annotation: dict, frame_from_maptr: np.ndarray | None = None) -> VectorMap:
    """MapTR's annotation dict -> VectorMap (optionally moved into another frame)."""
    elements = []
    for cls, name in enumerate(MAP_CLASS_NAMES):
        for pts in annotation.get(name, []):
            elements.append(MapElement(cls, np.asarray(pts, dtype=np.float64)[:, :2]))
    vm = VectorMap(tuple(elements))
    return vm if frame_from_maptr is None else vm.transformed(frame_from_maptr)


def canvas_centres(cfg: MaptrExportConfig) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) map-frame x and y of every canvas cell centre (rows along +y, columns along +x)."""
    r, s = cfg.point_cloud_range, cfg.canvas_resolution
    rows, cols = int(round((r[4] - r[1]) / s)), int(round((r[3] - r[0]) / s))
    return np.meshgrid(r[0] + (np.arange(cols) + 0.5) * s, r[1] + (np.arange(rows) + 0.5) * s)


def mask_to_canvas(mask: np.ndarray, grid: BevGrid, maptr_from_frame: np.ndarray, cfg: MaptrExportConfig) -> np.ndarray:
    """(H, W) bool observed mask over `grid` (this project's raster convention) -> MapTR canvas
    (rows along +y, columns along +x of the map frame), nearest cell."""
    if mask.shape != grid.shape or mask.dtype != bool:
        raise ValueError(f"mask must be a bool array of the grid's shape {grid.shape}, got {mask.shape} {mask.dtype}")
    x, y = canvas_centres(cfg)
    frame_from_maptr = np.linalg.inv(maptr_from_frame)
    fx = frame_from_maptr[0, 0] * x + frame_from_maptr[0, 1] * y + frame_from_maptr[0, 2]
    fy = frame_from_maptr[1, 0] * x + frame_from_maptr[1, 1] * y + frame_from_maptr[1, 2]
    rc = np.floor(grid.xy_to_pixel(np.stack([fx, fy], -1))).astype(np.int64)
    inside = (rc[..., 0] >= 0) & (rc[..., 0] < grid.height) & (rc[..., 1] >= 0) & (rc[..., 1] < grid.width)
    out = np.zeros(x.shape, bool)
    out[inside] = mask[rc[..., 0][inside], rc[..., 1][inside]]
    return out


# ----------------------------------------------------------------------------- pickles


class _Numpy1Pickler(pickle._Pickler):  # the pure-Python pickler lets save_global be overridden
    def save_global(self, obj, name=None):
        module = getattr(obj, "__module__", None) or ""
        if module == "numpy._core" or module.startswith("numpy._core."):
            self.save("numpy.core" + module[len("numpy._core"):])
            self.save(name or obj.__qualname__)
            self.write(pickle.STACK_GLOBAL)
            self.memoize(obj)
            return
        super().save_global(obj, name)


def write_info_file(path: str | Path, infos: list[dict], metadata: dict) -> None:
    """{"infos", "metadata"} pickled (protocol 4) loadable by numpy 1.x and 2.x; atomic."""
    buf = io.BytesIO()
    _Numpy1Pickler(buf, protocol=4).dump({"infos": list(infos), "metadata": dict(metadata)})
    atomic_write_bytes(path, buf.getvalue())


# what an info file's pickle may name: numpy arrays, dtypes and scalars (numpy 1.x and 2.x module names)
_INFO_GLOBALS = {(m, n) for m in ("numpy.core.multiarray", "numpy._core.multiarray")
                 for n in ("_reconstruct", "scalar")}
_INFO_GLOBALS |= {("numpy", "ndarray"), ("numpy", "dtype"), ("collections", "OrderedDict")}


class _InfoUnpickler(pickle.Unpickler):
    """Builds plain containers, numbers, strings and numpy arrays only: any other global (a class, os.system, ...)
    is refused before it is called, so a crafted info file cannot run code."""

    def find_class(self, module: str, name: str):
        if (module, name) not in _INFO_GLOBALS:
            raise pickle.UnpicklingError(f"refused global {module}.{name} (an info file holds numpy arrays and "
                                         "plain containers only)")
        return super().find_class(module, name)


def read_info_file(path: str | Path) -> tuple[list[dict], dict]:
    """An info file written here or by MapTR's converters (numpy arrays and plain containers; nothing else is
    unpickled, so the file need not be trusted)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: info file not found")
    try:
        with open(path, "rb") as f:
            data = _InfoUnpickler(f).load()
    except (pickle.UnpicklingError, EOFError, AttributeError, ModuleNotFoundError, ValueError, TypeError,
            IndexError, KeyError) as e:  # fmt: skip
        raise DataError(f"{path}: not a readable info pickle ({e})") from e
    if not isinstance(data, dict) or not isinstance(data.get("infos"), list):
        raise DataError(f"{path}: expected a dict with a list 'infos'")
    return data["infos"], dict(data.get("metadata", {}))


# ----------------------------------------------------------------------------- export


def pseudo_label_info(info: dict, label: PseudoLabel, grid: BevGrid, cfg: MaptrExportConfig, mask_path: str) -> tuple[dict, np.ndarray]:
    """(info with the pseudo-label as its annotation, canvas mask) for one sample."""
    m = maptr_from_ego(info)
    out = copy.copy(info)
    out["annotation"] = annotation_from_vectors(label.vectors, m, cfg)
    out["pseudo_mask_path"] = mask_path
    out["pseudo_coverage"] = float(label.coverage)
    return out, mask_to_canvas(label.mask, grid, m, cfg)


def export_pseudo_labels(
    out_dir: str | Path, split: str, infos: Iterable[dict], labels: LabelStore, cfg: MaptrExportConfig = MaptrExportConfig(),
    metadata: dict | None = None,
) -> Path:
    """Write <prefix>_map_infos_temporal_<split>.pkl with pseudo-label annotations and their masks.

    infos: base info dicts (maptr_infos, or read_info_file of MapTR's own converter output), keyed
    like the store by nuScenes sample tokens (a store made with source=nuscenes); samples below
    cfg.min_coverage are left out, order kept. Samples without a pseudo-label: DataError, unless
    cfg.allow_missing (then left out with a warning); DataError when the store labels none of them.
    """  # fmt: skip
    out_dir = Path(out_dir)
    infos = list(infos)
    _check_tokens(infos, labels, split, cfg.allow_missing)
    kept = []
    for info in infos:
        tok = info.get("token")
        if tok not in labels or labels.coverage[tok] < cfg.min_coverage:
            continue
        rel = f"{MASK_DIR}/{tok}.png"
        new, canvas = pseudo_label_info(info, labels.read(tok), labels.grid, cfg, rel)
        write_image(out_dir / rel, canvas.astype(np.uint8) * 255)
        kept.append(new)
    meta = {"version": "v1.0-trainval", **(metadata or {})}
    meta["pseudo_labels"] = {"store": str(labels.root), "config_hash": labels.config_hash, "min_coverage": cfg.min_coverage,
                             "canvas_resolution": cfg.canvas_resolution, "point_cloud_range": list(cfg.point_cloud_range),
                             "samples": len(infos), "unlabelled": sum(i.get("token") not in labels for i in infos)}  # fmt: skip
    path = out_dir / cfg.info_name(split)
    write_info_file(path, kept, meta)
    return path


def _check_tokens(infos: list[dict], labels: LabelStore, split: str, allow_missing: bool) -> None:
    missing = [i.get("token") for i in infos if i.get("token") not in labels]
    if not missing:
        return
    what = f"{labels.root}: no pseudo-label for {len(missing)} of the {len(infos)} {split} samples (e.g. {missing[:3]})"
    if len(missing) == len(infos):
        raise DataError(f"{what}: the store labels none of them. Its keys are the sample tokens of the data it was "
                        "made from: make it from this dataset (scripts/make_pseudolabels.py source=nuscenes with the "
                        "same nuscenes.* settings)")
    if not allow_missing:
        raise DataError(f"{what}; make labels for the split's every scene (recon.splits, all labels.shard jobs), or "
                        "pass maptr.allow_missing=true to export the labelled ones")
    log.warning("%s: left out (maptr.allow_missing)", what)


# ----------------------------------------------------------------------------- base infos from the devkit


def _sensor2lidar(nusc, sd_token: str, lidar2ego: np.ndarray, ego2global: np.ndarray, kind: str, prefix: str) -> dict:
    """MapTR's obtain_sensor2top: one sensor's sample_data with its transform into the keyframe LiDAR."""
    sd = nusc.get("sample_data", sd_token)
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    ep = nusc.get("ego_pose", sd["ego_pose_token"])
    s2l = np.linalg.inv(lidar2ego) @ np.linalg.inv(ego2global) @ pose_matrix(ep["translation"], ep["rotation"]) \
        @ pose_matrix(cs["translation"], cs["rotation"])  # fmt: skip
    return {
        "data_path": f"{prefix}/{sd['filename']}", "type": kind, "sample_data_token": sd["token"],
        "sensor2ego_translation": cs["translation"], "sensor2ego_rotation": cs["rotation"],
        "ego2global_translation": ep["translation"], "ego2global_rotation": ep["rotation"], "timestamp": sd["timestamp"],
        "sensor2lidar_rotation": s2l[:3, :3], "sensor2lidar_translation": s2l[:3, 3],
    }  # fmt: skip


def maptr_infos(adapter, scenes: Iterable[str], cfg: MaptrExportConfig = MaptrExportConfig(), with_gt: bool = True) -> list[dict]:
    """MapTRv2-style info dicts for every keyframe of the scenes (a NuScenesAdapter's names), in
    scene and time order; with_gt adds the GT annotation from the map expansion (MapTR's rules
    in MapTR's patch). can_bus is zeros (no CAN bus expansion read), as MapTR writes for scenes
    without CAN bus data."""
    nusc, prefix, cams = adapter.nusc, cfg.data_prefix.rstrip("/"), adapter.cfg.cameras
    infos = []
    for name in scenes:
        scene = adapter.scene(name)
        location = adapter.location_of(name)
        tok, idx = scene["first_sample_token"], 0
        while tok:
            sample = nusc.get("sample", tok)
            lidar_sd = nusc.get("sample_data", sample["data"][LIDAR])
            cs = nusc.get("calibrated_sensor", lidar_sd["calibrated_sensor_token"])
            ep = nusc.get("ego_pose", lidar_sd["ego_pose_token"])
            l2e, e2g = pose_matrix(cs["translation"], cs["rotation"]), pose_matrix(ep["translation"], ep["rotation"])
            info = {
                "lidar_path": f"{prefix}/{lidar_sd['filename']}", "token": tok, "prev": sample["prev"], "next": sample["next"],
                "can_bus": np.zeros(CAN_BUS_DIMS), "frame_idx": idx, "sweeps": [], "cams": {}, "map_location": location,
                "scene_token": scene["token"], "lidar2ego_translation": cs["translation"], "lidar2ego_rotation": cs["rotation"],
                "ego2global_translation": ep["translation"], "ego2global_rotation": ep["rotation"], "timestamp": sample["timestamp"],
            }  # fmt: skip
            for cam in cams:
                cam_info = _sensor2lidar(nusc, sample["data"][cam], l2e, e2g, cam, prefix)
                cam_cs = nusc.get("calibrated_sensor", nusc.get("sample_data", sample["data"][cam])["calibrated_sensor_token"])
                cam_info["cam_intrinsic"] = np.asarray(cam_cs["camera_intrinsic"], dtype=np.float64)
                info["cams"][cam] = cam_info
            sd = lidar_sd
            while len(info["sweeps"]) < cfg.max_sweeps and sd["prev"]:
                info["sweeps"].append(_sensor2lidar(nusc, sd["prev"], l2e, e2g, "lidar", prefix))
                sd = nusc.get("sample_data", sd["prev"])
            if with_gt:
                world_from_maptr = planar_pose(e2g @ l2e)
                gt = adapter.map_geometry(location).elements(world_from_maptr, cfg.patch_grid)
                info["annotation"] = annotation_from_vectors(gt, np.eye(3), cfg)
            infos.append(info)
            tok, idx = sample["next"], idx + 1
    return infos


def export_gt(out_dir: str | Path, split: str, adapter, scenes: Iterable[str], cfg: MaptrExportConfig = MaptrExportConfig()) -> Path:
    """<prefix>_map_infos_temporal_<split>.pkl with GT annotations (the evaluation split)."""
    path = Path(out_dir) / cfg.info_name(split)
    write_info_file(path, maptr_infos(adapter, scenes, cfg, with_gt=True), {"version": adapter.cfg.version})
    return path
