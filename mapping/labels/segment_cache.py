"""Road-class segmentations of every trip image, cached on disk per segmenter config.

Each image goes through the segmenter (mapping.semantics.segmenters; the synthetic
stand-in also sees the stored true labels and depth, and the trip's night flag) and the
remap to road classes (mapping.semantics.taxonomy.remap_to_road) with the movable-object
mask grown by movable_dilation_px at reference_width (scaled to the image width) and the
bottom rear_mask_fraction of the rear cameras masked (ego body).

Layout::

    <data_root>/segmentations/<world folder>/<kind>-<hash>/<location>/<trip>/<CAM>/<frame>.png

uint8 road classes (mapping.conventions.RoadClass); <hash> covers the segmenter config
and the remap parameters. A trip folder is built under a temporary name and renamed
when complete, so an interrupted run resumes at the first missing trip. Each trip folder
holds provenance.json (mapping.data.provenance: the data, the cache's key, the trip),
checked when the folder is reused.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from engine.recon.config import ReconConfig
from mapping.data.io import (
    atomic_directory, atomic_write_json, config_hash, read_depth, read_image, read_json, write_image,
)  # fmt: skip
from mapping.data.provenance import Provenance, check
from mapping.data.records import Trip
from mapping.data.store import WorldStore
from mapping.semantics.factory import make_segmenter
from mapping.semantics.segmenters import SegmenterConfig, SegmentRequest
from mapping.semantics.taxonomy import remap_to_road

SEG_CACHE_VERSION = 1
PROVENANCE_FILE = "provenance.json"


def _remap_key(cfg: ReconConfig) -> dict:
    return {"movable_dilation_px": cfg.movable_dilation_px, "reference_width": cfg.reference_width,
            "rear_mask_fraction": cfg.rear_mask_fraction, "rear_cameras": list(cfg.rear_cameras)}


def segmentation_root(store: WorldStore, seg_cfg: SegmenterConfig, recon_cfg: ReconConfig, data_root) -> Path:
    key = {"version": SEG_CACHE_VERSION, "segmenter": seg_cfg.cache_dict(), "remap": _remap_key(recon_cfg)}
    return Path(data_root) / "segmentations" / store.name / f"{seg_cfg.kind}-{config_hash(key)}"


def remap_params(cfg: ReconConfig, camera: str, width: int) -> tuple[int, float]:
    """(movable dilation in pixels at this width, masked bottom fraction) for one camera."""
    dilation = int(round(cfg.movable_dilation_px * width / cfg.reference_width))
    return dilation, cfg.rear_mask_fraction if camera in cfg.rear_cameras else 0.0


def true_camera_pose(frame, camera) -> np.ndarray:
    """(4, 4) where the camera really was: the true ego pose where the data has one (synthetic worlds)."""
    ego = frame.ego_to_world_true if frame.ego_to_world_true is not None else frame.pose_of(camera.name)
    return ego @ camera.cam_to_ego


def segment_image(store: WorldStore, trip: Trip, frame, camera, segmenter, cfg: ReconConfig) -> np.ndarray:
    """(H, W) uint8 road classes of one stored image."""
    name = camera.name
    rgb = read_image(store.path(frame.images[name]), rgb=True)
    label = read_image(store.path(frame.labels[name]), rgb=False) if name in frame.labels else None
    depth = read_depth(store.path(frame.depths[name])) if name in frame.depths else None
    request = SegmentRequest(rgb, f"{frame.token}/{name}", label, depth, night=trip.time_of_day == "night",
                             image_path=frame.images[name], intrinsics=camera.intrinsics,
                             cam_to_world=true_camera_pose(frame, camera), location=trip.location)
    dilation, bottom = remap_params(cfg, name, rgb.shape[1])
    return remap_to_road(segmenter.segment(request), dilation, bottom)


def segment_trip(store: WorldStore, trip: Trip, seg_cfg: SegmenterConfig, recon_cfg: ReconConfig, data_root) -> Path:
    """The trip's cached segmentation folder, computed first if missing."""
    cache = segmentation_root(store, seg_cfg, recon_cfg, data_root)
    final = cache / trip.location / trip.token
    provenance = store.provenance.derived("segmentation", cache=cache.name, trip=trip.token)
    if final.is_dir():
        recorded = final / PROVENANCE_FILE
        if recorded.is_file():  # folders written before the records existed have none
            check(Provenance.from_json(read_json(recorded), str(recorded)), provenance, f"segmentations {final}")
        return final
    segmenter = make_segmenter(seg_cfg)
    with atomic_directory(final) as tmp:
        atomic_write_json(tmp / PROVENANCE_FILE, provenance.to_json())
        for frame in trip.frames:
            for cam in trip.cameras:
                if cam.name not in frame.images:  # nuScenes sweeps: no image of this camera close enough in time
                    continue
                write_image(tmp / cam.name / f"{frame.token}.png", segment_image(store, trip, frame, cam, segmenter,
                                                                                 recon_cfg))
    return final


def read_segmentation(trip_dir: Path, frame_token: str, camera: str) -> np.ndarray:
    return read_image(Path(trip_dir) / camera / f"{frame_token}.png", rgb=False)


def _segment_one(args: tuple) -> str:
    root, location, token, seg_cfg, recon_cfg, data_root = args
    store = WorldStore.open(root)
    return str(segment_trip(store, store.trip(location, token), seg_cfg, recon_cfg, data_root))


def segment_trips(store: WorldStore, trips: Sequence[Trip], seg_cfg: SegmenterConfig, recon_cfg: ReconConfig, data_root,
                  processes: int = 1) -> list[Path]:  # fmt: skip
    """segment_trip for every trip, `processes` of them at a time (spawned workers reopen the world store).

    The segmenter runs on the CPU one image after another; a world of ~80 trips is minutes on one
    core, so a fresh GPU machine fills the cache with every core before labels and training need it.
    """
    if processes <= 1 or len(trips) <= 1:
        return [segment_trip(store, t, seg_cfg, recon_cfg, data_root) for t in trips]
    import multiprocessing  # noqa: PLC0415

    jobs = [(str(store.root), t.location, t.token, seg_cfg, recon_cfg, str(data_root)) for t in trips]
    with multiprocessing.get_context("spawn").Pool(min(processes, len(jobs))) as pool:
        return [Path(p) for p in pool.map(_segment_one, jobs, chunksize=1)]
