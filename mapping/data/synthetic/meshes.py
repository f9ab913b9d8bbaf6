"""Triangle meshes of the world's objects, gathered into engine.sim.scene.TriangleMeshes.

Local object frames are x forward, y left, z up, metres, origin on the ground at the
object's centre (vehicles: centre of the footprint). Faces are counter-clockwise seen
from outside (outward normals), as TriangleMeshes requires. Bottom faces are omitted:
every object stands on (or is sunk into) the ground.
"""

from __future__ import annotations

import numpy as np

from engine.sim.scene import TriangleMeshes
from mapping.semantics.taxonomy import fine_id

CAR, TRUCK, BUS = fine_id("object--vehicle--car"), fine_id("object--vehicle--truck"), fine_id("object--vehicle--bus")
BUILDING, POLE = fine_id("construction--structure--building"), fine_id("object--support--pole")
STREET_LIGHT, VEGETATION = fine_id("object--street-light"), fine_id("nature--vegetation")

# (V, 3) unit cube [-0.5, 0.5]^3 and its 10 faces without the bottom, outward CCW
_CUBE_V = np.array([[x, y, z] for z in (-0.5, 0.5) for y in (-0.5, 0.5) for x in (-0.5, 0.5)], dtype=np.float64)
_CUBE_F = np.array(
    [[4, 5, 7], [4, 7, 6],  # top z+
     [0, 1, 5], [0, 5, 4],  # y-
     [2, 6, 7], [2, 7, 3],  # y+
     [0, 4, 6], [0, 6, 2],  # x-
     [1, 3, 7], [1, 7, 5]],  # x+
    dtype=np.int64,
)  # fmt: skip


def _icosahedron() -> tuple[np.ndarray, np.ndarray]:
    p = (1 + 5**0.5) / 2
    v = np.array([[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p],
                  [0, -1, -p], [0, 1, -p], [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]], dtype=np.float64)  # fmt: skip
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
                  [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
                  [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64)  # fmt: skip
    return v / np.linalg.norm(v, axis=1, keepdims=True), f


_ICO_V, _ICO_F = _icosahedron()


def box(centre, size, yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """An oriented box: centre (3,), size (length, width, height), yaw about z."""
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return (_CUBE_V * np.asarray(size)) @ rot.T + np.asarray(centre, dtype=np.float64), _CUBE_F.copy()


def prism(base, radius: float, height: float, sides: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """A vertical regular prism (pole, trunk) from base (3,) up by height, with a top cap."""
    a = np.arange(sides) * 2 * np.pi / sides
    ring = np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros(sides)], 1)
    v = np.concatenate([ring, ring + [0.0, 0.0, height], [[0.0, 0.0, height]]]) + np.asarray(base, dtype=np.float64)
    f = []
    for i in range(sides):
        j = (i + 1) % sides
        f += [[i, j, sides + j], [i, sides + j, sides + i], [sides + i, sides + j, 2 * sides]]
    return v, np.array(f, dtype=np.int64)


def blob(centre, radii, rng: np.random.Generator, jitter: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """A lumpy ellipsoid (tree crown): an icosahedron with radially jittered vertices."""
    scale = 1.0 + rng.uniform(-jitter, jitter, size=(len(_ICO_V), 1))
    return _ICO_V * scale * np.asarray(radii) + np.asarray(centre, dtype=np.float64), _ICO_F.copy()


class MeshBuilder:
    """Accumulates objects (each one label and one colour) made of triangle parts."""

    def __init__(self) -> None:
        self._v: list[np.ndarray] = []
        self._f: list[np.ndarray] = []
        self._obj: list[np.ndarray] = []
        self._label: list[int] = []
        self._albedo: list[np.ndarray] = []
        self._nv = 0

    def add(self, parts: list[tuple[np.ndarray, np.ndarray]], label: int, albedo) -> int:
        """Add one object made of (vertices, faces) parts; returns its object index."""
        k = len(self._label)
        for v, f in parts:
            self._v.append(v)
            self._f.append(f + self._nv)
            self._obj.append(np.full(len(f), k, dtype=np.int32))
            self._nv += len(v)
        self._label.append(int(label))
        self._albedo.append(np.clip(np.asarray(albedo, dtype=np.float64), 0, 255).astype(np.uint8))
        return k

    def build(self) -> TriangleMeshes:
        if not self._label:
            return empty_meshes()
        return TriangleMeshes(
            vertices=np.concatenate(self._v).astype(np.float32),
            faces=np.concatenate(self._f).astype(np.int32),
            face_object=np.concatenate(self._obj),
            object_label=np.array(self._label, dtype=np.uint8),
            object_albedo=np.stack(self._albedo),
        )


def empty_meshes() -> TriangleMeshes:
    return TriangleMeshes(
        np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros(0, np.int32),
        np.zeros(0, np.uint8), np.zeros((0, 3), np.uint8),
    )


def merge_meshes(*meshes: TriangleMeshes) -> TriangleMeshes:
    """One TriangleMeshes holding all objects of the given ones (object indices renumbered)."""
    meshes = tuple(m for m in meshes if m.num_objects)
    if not meshes:
        return empty_meshes()
    v_off = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    o_off = np.cumsum([0] + [m.num_objects for m in meshes[:-1]])
    return TriangleMeshes(
        vertices=np.concatenate([m.vertices for m in meshes]),
        faces=np.concatenate([m.faces + int(o) for m, o in zip(meshes, v_off)]).astype(np.int32),
        face_object=np.concatenate([m.face_object + int(o) for m, o in zip(meshes, o_off)]).astype(np.int32),
        object_label=np.concatenate([m.object_label for m in meshes]),
        object_albedo=np.concatenate([m.object_albedo for m in meshes]),
    )


# ---------------------------------------------------------------- vehicles


VEHICLE_DIMS = {CAR: (4.5, 1.85, 1.5), TRUCK: (7.5, 2.4, 3.2), BUS: (12.0, 2.55, 3.1)}  # length, width, height


def vehicle_parts(label: int, length: float, width: float, height: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """A vehicle in its local frame (x forward, origin at the footprint centre on the ground).

    The body starts 0.25 m above the ground (the road shows between the wheels); cars get
    a narrower cabin, trucks a cab and a cargo box, buses one tall box.
    """
    clear = 0.25
    if label == CAR:
        body_h = 0.5 * height
        return [
            box((0, 0, clear + (body_h - clear) / 2), (length, width, body_h - clear)),
            box((-0.1 * length, 0, body_h + (height - body_h) / 2), (0.55 * length, 0.9 * width, height - body_h)),
        ]
    if label == TRUCK:
        cab = 0.25 * length
        return [
            box((length / 2 - cab / 2, 0, clear + (0.8 * height - clear) / 2), (cab, width, 0.8 * height - clear)),
            box((-cab / 2, 0, clear + (height - clear) / 2), (length - cab - 0.2, width, height - clear)),
        ]
    return [box((0, 0, clear + (height - clear) / 2), (length, width, height - clear))]


def transform_parts(parts, ego_like_pose: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Apply a 4x4 local -> world pose to every part's vertices."""
    rot, trans = ego_like_pose[:3, :3], ego_like_pose[:3, 3]
    return [(v @ rot.T + trans, f) for v, f in parts]


CAR_COLOURS = np.array(
    [[235, 235, 232], [25, 25, 28], [150, 152, 156], [95, 97, 100], [160, 25, 28], [30, 55, 120],
     [35, 70, 45], [200, 185, 150], [120, 20, 30], [60, 110, 160]], dtype=np.float64,
)  # fmt: skip


def vehicle_colour(label: int, rng: np.random.Generator) -> np.ndarray:
    if label == BUS:
        base = np.array([[200, 40, 35], [235, 190, 40], [40, 90, 170], [230, 230, 230]], float)[rng.integers(4)]
    else:
        base = CAR_COLOURS[rng.integers(len(CAR_COLOURS))]
    return np.clip(base * rng.uniform(0.9, 1.1) + rng.normal(0, 6, 3), 0, 255)
