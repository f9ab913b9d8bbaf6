"""Vehicles of one trip: parked cars along the curbs and moving traffic on the lanes.

World frame, metres, seconds. A vehicle's pose is x forward, y left, z up with the
origin on the ground at the centre of its footprint; z comes from ground_height_at,
pitch and roll from the ground under its four wheels (the ego uses the same rule
with its origin below the rear axle). Boxes are (x, y, yaw, length, width) footprints;
every accepted vehicle keeps `clearance` from the ego and from every other vehicle at
every frame, so no mesh ever intersects the ego (whose cameras sit on it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from engine.sim.scene import GroundSurface, TriangleMeshes, ground_height_at
from mapping.data.synthetic.config import WorldConfig
from mapping.data.synthetic.curves import Curve
from mapping.data.synthetic.meshes import (
    BUS, CAR, TRUCK, VEHICLE_DIMS, MeshBuilder, transform_parts, vehicle_colour, vehicle_parts,
)  # fmt: skip

EGO_LENGTH, EGO_WIDTH = 4.6, 1.9
EGO_REAR_OVERHANG, EGO_WHEELBASE, EGO_TRACK = 0.9, 2.6, 1.6
EGO_CENTRE_X = EGO_LENGTH / 2 - EGO_REAR_OVERHANG  # footprint centre ahead of the rear axle


def ground_poses(ground: GroundSurface, xy: np.ndarray, yaw: np.ndarray, x_front: float, x_rear: float, track: float) -> np.ndarray:
    """(N, 4, 4) poses standing on the ground: z at xy, pitch / roll from the wheel contact heights."""
    xy, yaw = np.atleast_2d(xy), np.atleast_1d(yaw)
    c, s = np.cos(yaw), np.sin(yaw)
    fwd, left = np.stack([c, s], -1), np.stack([-s, c], -1)
    h = track / 2
    wheels = {(fx, sy): xy + fx * fwd + sy * h * left for fx in (x_front, x_rear) for sy in (-1, 1)}
    z = {k: ground_height_at(ground, v) for k, v in wheels.items()}
    z_front = 0.5 * (z[(x_front, -1)] + z[(x_front, 1)])
    z_rear = 0.5 * (z[(x_rear, -1)] + z[(x_rear, 1)])
    z_left = 0.5 * (z[(x_front, 1)] + z[(x_rear, 1)])
    z_right = 0.5 * (z[(x_front, -1)] + z[(x_rear, -1)])
    pitch = -np.arctan2(z_front - z_rear, x_front - x_rear)  # nose up -> negative rotation about y (y left)
    roll = np.arctan2(z_left - z_right, track)
    cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    rz = np.zeros((len(yaw), 3, 3))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1
    ry = np.zeros_like(rz)
    ry[:, 0, 0], ry[:, 0, 2], ry[:, 1, 1], ry[:, 2, 0], ry[:, 2, 2] = cp, sp, 1, -sp, cp
    rx = np.zeros_like(rz)
    rx[:, 0, 0], rx[:, 1, 1], rx[:, 1, 2], rx[:, 2, 1], rx[:, 2, 2] = 1, cr, -sr, sr, cr
    out = np.tile(np.eye(4), (len(yaw), 1, 1))
    out[:, :3, :3] = rz @ ry @ rx
    out[:, :2, 3] = xy
    out[:, 2, 3] = ground_height_at(ground, xy)
    return out


def boxes_overlap(a: np.ndarray, b: np.ndarray, clearance: float) -> np.ndarray:
    """Separating-axis test of footprints a, b (..., 5) = (x, y, yaw, length, width), grown by clearance / 2 each."""
    a, b = np.broadcast_arrays(np.asarray(a, float), np.asarray(b, float))
    d = b[..., :2] - a[..., :2]
    axes = []
    for box in (a, b):
        c, s = np.cos(box[..., 2]), np.sin(box[..., 2])
        axes += [np.stack([c, s], -1), np.stack([-s, c], -1)]
    half_a = [(a[..., 3] + clearance) / 2, (a[..., 4] + clearance) / 2]
    half_b = [(b[..., 3] + clearance) / 2, (b[..., 4] + clearance) / 2]
    separated = np.zeros(d.shape[:-1], bool)
    for u in axes:
        ra = half_a[0] * np.abs((axes[0] * u).sum(-1)) + half_a[1] * np.abs((axes[1] * u).sum(-1))
        rb = half_b[0] * np.abs((axes[2] * u).sum(-1)) + half_b[1] * np.abs((axes[3] * u).sum(-1))
        separated |= np.abs((d * u).sum(-1)) > ra + rb
    return ~separated


def random_route(
    net, rng: np.random.Generator, lane: int, s0: float, length: float, allow_dead_end: bool = False
) -> tuple[tuple[int, ...], Curve, np.ndarray] | None:
    """Follow random successors from (lane, s0) for `length` m: (lane ids, path, (K,) start s of each lane on the path).

    A walk that reaches a dead end (a road leaving the area) first is returned as it
    is when allow_dead_end, else None.
    """
    pieces, ids, starts, total = [], [], [], 0.0
    cur = net.lanes[lane]
    pts = cur.curve.offset(0.0, s0, cur.curve.length, 0.25)
    while True:
        ids.append(cur.index)
        starts.append(total)
        pieces.append(pts)
        total += float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
        if total >= length:
            break
        if not cur.successors:
            if not allow_dead_end:
                return None
            break
        cur = net.lanes[int(rng.choice(cur.successors))]
        pts = cur.curve.offset(0.0, 0.0, cur.curve.length, 0.25)
    return tuple(ids), Curve.from_points(np.concatenate(pieces)), np.array(starts)


@dataclass(frozen=True)
class Traffic:
    parked: TriangleMeshes  # static for the trip, world frame
    parked_boxes: np.ndarray  # (P, 5)
    vehicles_local: TriangleMeshes  # moving vehicles in their own frames; object k = vehicle k
    vertex_vehicle: np.ndarray  # (V,) int32 vehicle of each vertex of vehicles_local
    vehicle_poses: np.ndarray  # (F, N, 4, 4) vehicle -> world
    vehicle_visible: np.ndarray  # (F, N) bool: False once a vehicle has driven off its route
    vehicle_boxes: np.ndarray  # (F, N, 5)


def _vehicle_kind(cfg: WorldConfig, rng) -> tuple[int, np.ndarray]:
    r = rng.random()
    label = BUS if r < cfg.traffic.bus_prob else TRUCK if r < cfg.traffic.bus_prob + cfg.traffic.truck_prob else CAR
    dims = np.array(VEHICLE_DIMS[label]) * rng.uniform(0.93, 1.07, size=3)
    return label, dims


def plan_parked(cfg: WorldConfig, location, ego_boxes: np.ndarray, rng) -> tuple[TriangleMeshes, np.ndarray]:
    """Cars in the parking strips, clear of junction approaches, driveways and the ego's path."""
    net, approach = location.network, location.markings.approach
    gaps = location.roadside.parking_gaps
    xmin, ymin, xmax, ymax = location.area
    fill = min(1.0, cfg.traffic.parked_per_100m * 6.5 / 100.0)
    mb, boxes = MeshBuilder(), []
    for road in net.roads:
        for side, (has, sign) in enumerate(zip(road.parking, (-1.0, 1.0))):
            if not has:
                continue
            t_curb = sign * road.half_widths[side]
            s, s_end = approach[road.index, 0] + 2.0, road.length - approach[road.index, 1] - 2.0
            blocked = [(g[2], g[3]) for g in gaps if g[0] == road.index and g[1] == side]
            while True:
                dims = np.array(VEHICLE_DIMS[CAR]) * rng.uniform(0.93, 1.07, size=3)
                s_mid = s + dims[0] / 2
                if s + dims[0] > s_end:
                    break
                free = not any(a - dims[0] / 2 < s_mid < b + dims[0] / 2 for a, b in blocked)
                if free and rng.random() < fill:
                    t = t_curb - sign * (0.25 + dims[1] / 2 + rng.uniform(0.0, 0.15))
                    xy = road.curve.to_world(np.array(s_mid), np.array(t))
                    yaw = float(road.curve.heading(np.array(s_mid))) + (0.0 if side == 0 else np.pi)
                    yaw += np.deg2rad(rng.normal(0.0, 1.5))
                    box = np.array([xy[0], xy[1], yaw, dims[0], dims[1]])
                    inside = xmin + 2 < xy[0] < xmax - 2 and ymin + 2 < xy[1] < ymax - 2  # on the ground raster
                    if inside and not boxes_overlap(ego_boxes, box, cfg.traffic.clearance).any():
                        pose = ground_poses(location.ground, xy, np.array(yaw), 1.35, -1.35, 1.6)[0]
                        mb.add(transform_parts(vehicle_parts(CAR, *dims), pose), CAR, vehicle_colour(CAR, rng))
                        boxes.append(box)
                s += dims[0] + rng.uniform(0.6, 2.5)
    return mb.build(), np.array(boxes).reshape(-1, 5)


def _track(net, rng, cfg: WorldConfig, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """A moving vehicle on a random lane route: (xy (F, 2), yaw (F,), visible (F,)).

    Visible while on its route and over the ground raster (roads leaving the area end 15 m beyond it).
    """
    real = [lane.index for lane in net.lanes if lane.road >= 0]
    lane = net.lanes[int(rng.choice(real))]
    speed = float(rng.uniform(*cfg.traffic.vehicle_speed))
    s0 = float(rng.uniform(0.0, lane.curve.length))
    need = speed * float(times[-1]) + 1.0
    if lane.curve.length - s0 < 0.5:
        return None
    _, path, _ = random_route(net, rng, lane.index, s0, need, allow_dead_end=True)  # may leave the world
    s = speed * times
    pos, tan = path.frame(s)
    xmin, ymin, xmax, ymax = net.area
    visible = (s <= path.length) & (pos[:, 0] > xmin) & (pos[:, 0] < xmax) & (pos[:, 1] > ymin) & (pos[:, 1] < ymax)
    return pos, np.arctan2(tan[:, 1], tan[:, 0]), visible


def plan_moving(cfg, location, ego_boxes, parked_boxes, times, lead_path, ego_speed, rng):
    """Moving vehicles (lead vehicle first, if drawn) that never come within clearance of anything."""
    tc, net = cfg.traffic, location.network
    tracks = []  # (label, dims, xy, yaw, visible)
    if lead_path is not None and rng.random() < tc.lead_vehicle_prob:
        label, dims = _vehicle_kind(cfg, rng)
        s = ego_speed * times + EGO_CENTRE_X + EGO_LENGTH / 2 + dims[0] / 2 + rng.uniform(8.0, 20.0)
        pos, tan = lead_path.frame(s)
        tracks.append((label, dims, pos, np.arctan2(tan[:, 1], tan[:, 0]), s <= lead_path.length))
    target, attempts = len(tracks) + tc.moving_vehicles, 0
    while len(tracks) < target and attempts < 20 * tc.moving_vehicles:
        attempts += 1
        label, dims = _vehicle_kind(cfg, rng)
        tr = _track(net, rng, cfg, times)
        if tr is None:
            continue
        tracks.append((label, dims, *tr))
        box = _boxes(tracks[-1])
        vis = tracks[-1][4]
        ok = not (boxes_overlap(ego_boxes, box, tc.clearance) & vis).any()
        ok = ok and not (len(parked_boxes) and boxes_overlap(box[:, None], parked_boxes[None], tc.clearance)[vis].any())
        for other in tracks[:-1]:
            ok = ok and not (boxes_overlap(_boxes(other), box, tc.clearance) & vis & other[4]).any()
        if not ok:
            tracks.pop()
    return tracks


def _boxes(track) -> np.ndarray:
    label, dims, xy, yaw, _ = track
    return np.concatenate([xy, yaw[:, None], np.broadcast_to(dims[:2], (len(yaw), 2))], 1)


def plan_traffic(cfg: WorldConfig, location, ego_boxes: np.ndarray, times: np.ndarray, lead_path, ego_speed, rng) -> Traffic:
    parked, parked_boxes = plan_parked(cfg, location, ego_boxes, rng)
    tracks = plan_moving(cfg, location, ego_boxes, parked_boxes, times, lead_path, ego_speed, rng)
    mb, owners = MeshBuilder(), []
    poses, visible, boxes = [], [], []
    for k, (label, dims, xy, yaw, vis) in enumerate(tracks):
        parts = vehicle_parts(label, *dims)
        mb.add(parts, label, vehicle_colour(label, rng))
        owners.append(np.full(sum(len(v) for v, _ in parts), k, np.int32))
        last = int(np.flatnonzero(vis)[-1]) if vis.any() else 0
        xy, yaw = xy.copy(), yaw.copy()
        xy[~vis], yaw[~vis] = xy[last], yaw[last]  # parked at the end of its route, and hidden
        poses.append(ground_poses(location.ground, xy, yaw, 0.3 * dims[0], -0.3 * dims[0], 0.85 * dims[1]))
        visible.append(vis)
        boxes.append(_boxes((label, dims, xy, yaw, vis)))
    f = len(times)
    return Traffic(
        parked, parked_boxes, mb.build(),
        np.concatenate(owners) if owners else np.zeros(0, np.int32),
        np.stack(poses, 1) if poses else np.zeros((f, 0, 4, 4)),
        np.stack(visible, 1) if visible else np.zeros((f, 0), bool),
        np.stack(boxes, 1) if boxes else np.zeros((f, 0, 5)),
    )


def place_vehicles(traffic: Traffic, frame: int) -> TriangleMeshes:
    """The moving vehicles at one frame, in the world frame; hidden vehicles keep their object slot
    (labels and colours stay aligned across frames) but have no vertices or faces."""
    local = traffic.vehicles_local
    if local.num_objects == 0:
        return local
    vis_v = traffic.vehicle_visible[frame][traffic.vertex_vehicle]
    pose = traffic.vehicle_poses[frame][traffic.vertex_vehicle[vis_v]]  # (V', 4, 4)
    v = np.einsum("vij,vj->vi", pose[:, :3, :3], local.vertices[vis_v].astype(np.float64)) + pose[:, :3, 3]
    remap = np.cumsum(vis_v) - 1
    keep = traffic.vehicle_visible[frame][local.face_object]
    faces = remap[local.faces[keep]].astype(np.int32)
    return TriangleMeshes(v.astype(np.float32), faces, local.face_object[keep], local.object_label, local.object_albedo)
