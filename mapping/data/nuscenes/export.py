"""Export a simulated synthetic world (mapping.data.store) as a nuScenes-format dataset.

Layout under the output root (what nuscenes-devkit reads)::

    <version>/<table>.json               the 13 tables (annotation tables empty)
    maps/<token>.png                     semantic prior: drivable area, 10 px/m
    maps/expansion/<map name>.json       map expansion: nodes, lines, polygons, layers
    samples/<CAM>/<scene>__<CAM>__<us>.png|jpg     keyframe images; sweeps/... the others
    samples/LIDAR_TOP/<scene>__LIDAR_TOP__<us>.pcd.bin
    labels/<image path>.png              the renderer's true fine labels (write_labels),
                                         read back by the label_dir segmenter
    splits/<split>.txt                   scene names per split (the location's split)
    export.json                          token and frame correspondences, offset, map names

Mapping of the world: location i becomes map MAP_NAMES[i] (the devkit accepts only the
four nuScenes map names, so at most four locations); a trip becomes one log and one
scene named by the trip token; a frame becomes one sample_data per camera and LiDAR,
each with its own ego_pose, and a keyframe also a sample. The world frame is shifted by
a whole-metre `offset` so the map lies in the positive quadrant, as nuScenes maps do.
Map layers: road_segment and drivable_area = the carriageway polygons, lane_divider =
the dividers, ped_crossing = the crosswalk outlines (all unclipped, so the devkit sees
the whole road net, beyond the mapped area). LiDAR points are written in a LIDAR_TOP
frame rotated like nuScenes' (x right, y forward) at the rig's mount; the ring column
is the beam index recovered from each point's elevation.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import shapely

from mapping.configs import to_dataclass
from mapping.data.io import DataError, atomic_directory, atomic_write_bytes, atomic_write_json, read_array, read_image, write_image
from mapping.data.nuscenes.format import LIDAR, MAP_MASK_RESOLUTION, MAP_NAMES, MAP_VERSION, TABLES, pose_record, token
from mapping.data.records import Frame, Trip
from mapping.data.store import WorldStore, vector_map_to_json
from mapping.data.synthetic import WorldConfig, build_location, make_lidar

MAP_MARGIN_M = 10.0  # the shifted map keeps this much room to the canvas edges
TIME_BASE_US = 1_533_000_000_000_000  # first trip's start (2018-07-31, like nuScenes logs)
TRIP_SPACING_US = 3_600_000_000  # trips start an hour apart
# LIDAR_TOP -> ego rotation of nuScenes (yaw -90 deg: sensor x = ego right, sensor y = ego forward)
LIDAR_ROTATION = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


class _Tables:
    def __init__(self):
        self.rows: dict[str, list[dict]] = {t: [] for t in TABLES}

    def add(self, table: str, **row) -> str:
        self.rows[table].append(row)
        return row["token"]


class _MapWriter:
    """Builds one map expansion JSON: geometric layers (node / line / polygon) and records."""

    def __init__(self, name: str):
        self.name = name
        self.layers: dict[str, list] = {k: [] for k in ("node", "line", "polygon", "drivable_area", "road_segment", "road_block",
                                                        "lane", "ped_crossing", "walkway", "stop_line", "carpark_area",
                                                        "road_divider", "lane_divider", "traffic_light", "lane_connector")}  # fmt: skip

    def _nodes(self, pts: np.ndarray) -> list[str]:
        out = []
        for x, y in np.asarray(pts, dtype=np.float64)[:, :2]:
            out.append(token(self.name, "node", len(self.layers["node"])))
            self.layers["node"].append({"token": out[-1], "x": float(x), "y": float(y)})
        return out

    def line(self, pts: np.ndarray) -> str:
        t = token(self.name, "line", len(self.layers["line"]))
        self.layers["line"].append({"token": t, "node_tokens": self._nodes(pts)})
        return t

    def polygon(self, poly: shapely.Polygon) -> str:
        t = token(self.name, "polygon", len(self.layers["polygon"]))
        ring = lambda r: np.asarray(r.coords)[:-1]  # noqa: E731 - nuScenes rings are not closed
        holes = [{"node_tokens": self._nodes(ring(h))} for h in poly.interiors]
        self.layers["polygon"].append({"token": t, "exterior_node_tokens": self._nodes(ring(poly.exterior)), "holes": holes})
        return t

    def record(self, layer: str, **fields) -> str:
        t = token(self.name, layer, len(self.layers[layer]))
        self.layers[layer].append({"token": t, **fields})
        return t

    def json(self, canvas: tuple[float, float]) -> dict:
        return {"version": MAP_VERSION, "canvas_edge": list(canvas), "arcline_path_3": {}, "connectivity": {}, **self.layers}


def _shift(geom, offset: np.ndarray):
    return shapely.affinity.translate(geom, float(offset[0]), float(offset[1]))


def _write_map(out: Path, name: str, scene, offset: np.ndarray, canvas: tuple[float, float], log_tokens: list[str]) -> dict:
    """Map expansion + semantic prior of one location; returns the map table row."""
    mw = _MapWriter(name)
    roads = [_shift(p, offset) for p in shapely.get_parts(scene.network.surface)]
    polys = [mw.polygon(p) for p in roads]
    area = mw.record("drivable_area", polygon_tokens=polys)
    segs = [mw.record("road_segment", polygon_token=p, is_intersection=False, drivable_area_token=area) for p in polys]
    for d in scene.markings.dividers:
        mw.record("lane_divider", line_token=mw.line(np.asarray(d) + offset), lane_divider_segments=[])
    for c in scene.markings.crosswalks:
        poly = shapely.Polygon(np.asarray(c) + offset)
        seg = segs[int(np.argmax([poly.intersection(r).area for r in roads]))]
        mw.record("ped_crossing", polygon_token=mw.polygon(poly), road_segment_token=seg)
    atomic_write_json(out / "maps" / "expansion" / f"{name}.json", mw.json(canvas))
    # semantic prior: row 0 is the canvas' top edge (y = height), as the devkit's MapMask expects
    h, w = (int(math.ceil(v / MAP_MASK_RESOLUTION)) for v in (canvas[1], canvas[0]))
    prior = np.zeros((h, w), np.uint8)
    for p in roads:
        px = lambda r: np.round(np.stack([np.asarray(r.coords)[:, 0], canvas[1] - np.asarray(r.coords)[:, 1]], 1) / MAP_MASK_RESOLUTION)  # noqa: E731
        cv2.fillPoly(prior, [px(p.exterior).astype(np.int32)], 255)
        for hole in p.interiors:
            cv2.fillPoly(prior, [px(hole).astype(np.int32)], 0)
    map_token = token(name, "map")
    write_image(out / "maps" / f"{map_token}.png", prior)
    return {"token": map_token, "log_tokens": log_tokens, "category": "semantic_prior", "filename": f"maps/{map_token}.png"}


def _to_sensor(ego_pts: np.ndarray, lidar_to_ego: np.ndarray, elevations_deg: np.ndarray) -> np.ndarray:
    """(P, >=4) ego-frame points -> (P, 5) float32 x, y, z, intensity, ring in the LiDAR frame."""
    p = ego_pts[:, :3].astype(np.float64) - lidar_to_ego[:3, 3]
    sensor = p @ lidar_to_ego[:3, :3]  # R^T p for row vectors
    elev = np.degrees(np.arctan2(sensor[:, 2], np.hypot(sensor[:, 0], sensor[:, 1])))
    ring = np.abs(elev[:, None] - elevations_deg[None, :]).argmin(1)
    return np.concatenate([sensor, ego_pts[:, 3:4], ring[:, None]], 1).astype(np.float32)


def _frame_pose(frame: Frame, poses: str) -> np.ndarray:
    return frame.ego_to_world_true if poses == "true" and frame.ego_to_world_true is not None else frame.ego_to_world


def _copy_image(src: Path, dst: Path, fmt: str) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "png" and src.suffix == ".png":
        shutil.copyfile(src, dst)
    else:
        write_image(dst, read_image(src, rgb=True))


def export_world(
    store: WorldStore, out: str | Path, version: str = "v1.0-trainval", image_format: str = "png",
    poses: str = "true", write_labels: bool = True,
) -> dict:
    """Write the world as nuScenes under `out`; returns the export manifest (also export.json).

    poses: 'true' writes the poses the sensors were rendered at (a consistent dataset);
    'observed' the poses a pipeline sees (with the synthetic multi-trip alignment error).
    """  # fmt: skip
    if image_format not in ("png", "jpg"):
        raise ValueError(f"image_format must be 'png' or 'jpg', got {image_format!r}")
    if poses not in ("true", "observed"):
        raise ValueError(f"poses must be 'true' or 'observed', got {poses!r}")
    out = Path(out)
    locations = store.locations()
    if len(locations) > len(MAP_NAMES):
        raise ValueError(f"nuScenes knows {len(MAP_NAMES)} map names; the world has {len(locations)} locations")
    cfg = to_dataclass(store.meta["config"], WorldConfig)
    lidar_rig = make_lidar(cfg)
    lidar_to_ego = np.eye(4)
    lidar_to_ego[:3, :3], lidar_to_ego[:3, 3] = LIDAR_ROTATION, lidar_rig.sensor_to_ego[:3, 3]
    scenes = [build_location(cfg, i) for i in range(len(locations))]
    for loc, scene in zip(locations, scenes):
        if scene.name != loc.name or vector_map_to_json(scene.map_world) != vector_map_to_json(store.map_world(loc.name)):
            raise DataError(f"{store.root}: location {loc.name} does not rebuild to its stored map (simulated by another generator version?)")
    pts = np.concatenate([np.asarray(p).reshape(-1, 2) for s in scenes for p in
                          (np.reshape(s.network.surface.bounds, (2, 2)), *s.markings.dividers, *s.markings.crosswalks)])  # fmt: skip
    lo, hi = pts.min(0), pts.max(0)
    offset = np.ceil(np.maximum(0.0, MAP_MARGIN_M - lo))
    canvas = tuple(float(v) for v in np.ceil(hi + offset + MAP_MARGIN_M))

    with atomic_directory(out) as tmp:
        manifest = _export(store, tmp, version, locations, scenes, offset, canvas, lidar_to_ego, lidar_rig.elevations_deg,
                           image_format, poses, write_labels)  # fmt: skip
    return manifest


def _export(
    store: WorldStore, out: Path, version: str, locations, scenes, offset: np.ndarray, canvas: tuple[float, float],
    lidar_to_ego: np.ndarray, elevations: np.ndarray, image_format: str, poses: str, write_labels: bool,
) -> dict:
    tables = _Tables()
    sensors: dict[str, str] = {}
    manifest = {"version": version, "offset": offset.tolist(), "maps": {}, "scenes": {}, "samples": {}, "sample_data": {}}
    splits: dict[str, list[str]] = {}
    trip_index = 0
    for loc, scene, name in zip(locations, scenes, MAP_NAMES):
        manifest["maps"][loc.name] = name
        log_tokens = []
        for trip_token in loc.trips:
            trip = store.trip(loc.name, trip_token)
            for cam in trip.cameras:
                if cam.name not in sensors:
                    sensors[cam.name] = tables.add("sensor", token=token("sensor", cam.name), channel=cam.name, modality="camera")
            if LIDAR not in sensors:
                sensors[LIDAR] = tables.add("sensor", token=token("sensor", LIDAR), channel=LIDAR, modality="lidar")
            log_tokens.append(_export_trip(out, store, trip, name, tables, sensors, manifest, offset, lidar_to_ego,
                                           elevations, TIME_BASE_US + trip_index * TRIP_SPACING_US,
                                           image_format, poses, write_labels))  # fmt: skip
            splits.setdefault(loc.split, []).append(trip.token)
            trip_index += 1
        tables.rows["map"].append(_write_map(out, name, scene, offset, canvas, log_tokens))
    for table, rows in tables.rows.items():
        atomic_write_json(out / version / f"{table}.json", rows)
    for split, names in splits.items():
        atomic_write_bytes(out / "splits" / f"{split}.txt", ("\n".join(names) + "\n").encode())
    atomic_write_json(out / "export.json", manifest)
    return manifest


def _export_trip(
    out: Path, store: WorldStore, trip: Trip, map_name: str, tables: _Tables, sensors: dict[str, str], manifest: dict,
    offset: np.ndarray, lidar_to_ego: np.ndarray, elevations: np.ndarray, t_start: int, fmt: str, poses: str,
    write_labels: bool,
) -> str:
    """One trip as a log + scene; returns the log token."""  # fmt: skip
    log_tok = tables.add("log", token=token(trip.token, "log"), logfile=trip.token, vehicle="synthetic",
                         date_captured="2018-07-31", location=map_name)  # fmt: skip
    scene_tok = token(trip.token, "scene")
    manifest["scenes"][trip.token] = scene_tok
    calib = {cam.name: tables.add("calibrated_sensor", token=token(trip.token, "calib", cam.name), sensor_token=sensors[cam.name],
                                  camera_intrinsic=cam.intrinsics.tolist(), **pose_record(cam.cam_to_ego))
             for cam in trip.cameras}  # fmt: skip
    calib[LIDAR] = tables.add("calibrated_sensor", token=token(trip.token, "calib", LIDAR), sensor_token=sensors[LIDAR],
                              camera_intrinsic=[], **pose_record(lidar_to_ego))  # fmt: skip
    stamps = [t_start + int(round(f.timestamp * 1e6)) for f in trip.frames]
    keys = [i for i, f in enumerate(trip.frames) if f.is_keyframe]
    if not keys:
        raise DataError(f"trip {trip.token}: no keyframe (a nuScenes scene needs samples)")
    sample_tok = {i: token(trip.token, "sample", trip.frames[i].token) for i in keys}
    for j, i in enumerate(keys):
        manifest["samples"][sample_tok[i]] = trip.frames[i].token
        tables.add("sample", token=sample_tok[i], timestamp=stamps[i], scene_token=scene_tok,
                   prev=sample_tok[keys[j - 1]] if j else "", next=sample_tok[keys[j + 1]] if j + 1 < len(keys) else "")  # fmt: skip
    tables.add("scene", token=scene_tok, log_token=log_tok, nbr_samples=len(keys), first_sample_token=sample_tok[keys[0]],
               last_sample_token=sample_tok[keys[-1]], name=trip.token,
               description=f"synthetic trip {trip.token}, {trip.time_of_day}")  # fmt: skip
    channels = [c.name for c in trip.cameras] + [LIDAR]
    sd_tok = {(ch, i): token(trip.token, "sd", ch, f.token) for ch in channels for i, f in enumerate(trip.frames)}
    for i, f in enumerate(trip.frames):
        owner = sample_tok[min(keys, key=lambda k: (abs(k - i), k))]  # the nearest keyframe's sample
        pose = _frame_pose(f, poses).copy()
        pose[:2, 3] += offset
        folder = "samples" if f.is_keyframe else "sweeps"
        for ch in channels:
            if ch == LIDAR and f.lidar is None:
                continue
            ep = tables.add("ego_pose", token=token(trip.token, "pose", ch, f.token), timestamp=stamps[i], **pose_record(pose))
            name = f"{trip.token}__{ch}__{stamps[i]}"
            if ch == LIDAR:
                rel = f"{folder}/{ch}/{name}.pcd.bin"
                pts = _to_sensor(read_array(store.path(f.lidar), ndim=2), lidar_to_ego, elevations)
                atomic_write_bytes(out / rel, pts.tobytes())
                width = height = 0
                fileformat = "pcd"
            else:
                rel = f"{folder}/{ch}/{name}.{fmt}"
                _copy_image(store.path(f.images[ch]), out / rel, fmt)
                if write_labels and ch in f.labels:
                    (out / "labels" / rel).parent.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(store.path(f.labels[ch]), (out / "labels" / rel).with_suffix(".png"))
                cam = trip.camera(ch)
                width, height, fileformat = cam.width, cam.height, fmt
            chain = [sd_tok[(ch, k)] for k in range(len(trip.frames)) if ch != LIDAR or trip.frames[k].lidar is not None]
            me = chain.index(sd_tok[(ch, i)])
            tables.add("sample_data", token=sd_tok[(ch, i)], sample_token=owner, ego_pose_token=ep,
                       calibrated_sensor_token=calib[ch], timestamp=stamps[i], fileformat=fileformat,
                       is_key_frame=bool(f.is_keyframe), height=height, width=width, filename=rel,
                       prev=chain[me - 1] if me else "", next=chain[me + 1] if me + 1 < len(chain) else "")  # fmt: skip
            manifest["sample_data"][sd_tok[(ch, i)]] = [f.token, ch]
    return log_tok

