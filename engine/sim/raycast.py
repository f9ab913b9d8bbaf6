"""Scene geometry on the device and the ray queries every sensor shares.

Frames and units: metres. Geometry is uploaded in a *local* frame, the world frame
shifted by a float64 offset (the ground's centre), so that float32 coordinates keep
sub-millimetre precision however far a location lies from the world origin. Sensor
poses are moved into the same frame on the host; sensors return results in their
own frames, so the offset never leaks out.

Three triangle meshes with warp BVHs: the ground (the height grid triangulated
exactly as engine.sim.scene defines it), the static objects and, per frame, the
dynamic objects. A ray takes the nearest hit over all three; each later query is
bounded by the best hit so far, so the BVHs prune each other.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from engine.sim.scene import GroundSurface, TriangleMeshes

# Rendering is not differentiated: skip adjoint code generation (faster compiles).
wp.set_module_options({"enable_backward": False})

HIT_NONE = wp.constant(0)
HIT_GROUND = wp.constant(1)
HIT_STATIC = wp.constant(2)
HIT_DYNAMIC = wp.constant(3)

NO_MESH = wp.constant(wp.uint64(0))


@wp.struct
class SceneIds:
    """Mesh ids of the three layers; 0 where a layer has no triangles."""

    ground_mesh: wp.uint64
    static_mesh: wp.uint64  # not `static`: a C++ keyword in the generated code
    dynamic_mesh: wp.uint64


@wp.struct
class GroundRasters:
    """Label / albedo rasters, origin in the local frame, texels per metre."""

    label: wp.array2d(dtype=wp.uint8)
    albedo: wp.array3d(dtype=wp.uint8)
    origin: wp.vec2
    inv_res: float


@wp.struct
class ObjectTable:
    """Face -> object -> (label, albedo) of one mesh layer."""

    face_object: wp.array(dtype=wp.int32)
    label: wp.array(dtype=wp.uint8)
    albedo: wp.array2d(dtype=wp.uint8)


@wp.struct
class RayHit:
    kind: int  # HIT_*
    t: float  # distance along the unit ray direction
    face: int
    normal: wp.vec3  # unit, facing the ray origin


@wp.struct
class Surface:
    label: int
    albedo: wp.vec3  # reflectance in [0, 1]


@wp.func
def _facing(n: wp.vec3, d: wp.vec3) -> wp.vec3:
    # Thin or open objects may be seen from behind: shade the side the ray sees.
    if wp.dot(n, d) > 0.0:
        return -n
    return n


@wp.func
def trace_closest(ids: SceneIds, o: wp.vec3, d: wp.vec3, max_t: float) -> RayHit:
    """Nearest hit over ground, static and dynamic meshes; d must be unit length."""
    hit = RayHit()
    hit.kind = HIT_NONE
    hit.t = max_t
    hit.face = -1
    if ids.ground_mesh != NO_MESH:
        q = wp.mesh_query_ray(ids.ground_mesh, o, d, hit.t)
        if q.result:
            hit.kind = HIT_GROUND
            hit.t = q.t
            hit.face = q.face
            hit.normal = _facing(q.normal, d)
    if ids.static_mesh != NO_MESH:
        q = wp.mesh_query_ray(ids.static_mesh, o, d, hit.t)
        if q.result:
            hit.kind = HIT_STATIC
            hit.t = q.t
            hit.face = q.face
            hit.normal = _facing(q.normal, d)
    if ids.dynamic_mesh != NO_MESH:
        q = wp.mesh_query_ray(ids.dynamic_mesh, o, d, hit.t)
        if q.result:
            hit.kind = HIT_DYNAMIC
            hit.t = q.t
            hit.face = q.face
            hit.normal = _facing(q.normal, d)
    return hit


@wp.func
def trace_any(ids: SceneIds, o: wp.vec3, d: wp.vec3, max_t: float) -> bool:
    """Whether anything blocks the segment o .. o + max_t d (shadow rays)."""
    # Objects first: they cast nearly all shadows; the gentle ground rarely does.
    if ids.static_mesh != NO_MESH:
        if wp.mesh_query_ray_anyhit(ids.static_mesh, o, d, max_t):
            return True
    if ids.dynamic_mesh != NO_MESH:
        if wp.mesh_query_ray_anyhit(ids.dynamic_mesh, o, d, max_t):
            return True
    if ids.ground_mesh != NO_MESH:
        if wp.mesh_query_ray_anyhit(ids.ground_mesh, o, d, max_t):
            return True
    return False


@wp.func
def _albedo_texel(g: GroundRasters, iy: int, ix: int) -> wp.vec3:
    return wp.vec3(float(g.albedo[iy, ix, 0]), float(g.albedo[iy, ix, 1]), float(g.albedo[iy, ix, 2]))


@wp.func
def ground_surface_at(g: GroundRasters, p: wp.vec3) -> Surface:
    """Label of the texel containing p (nearest), albedo bilinear between texel centres."""
    h = g.label.shape[0]
    w = g.label.shape[1]
    u = (p[0] - g.origin[0]) * g.inv_res
    v = (p[1] - g.origin[1]) * g.inv_res
    s = Surface()
    s.label = int(g.label[wp.clamp(int(wp.floor(v)), 0, h - 1), wp.clamp(int(wp.floor(u)), 0, w - 1)])
    # Texel centres sit at index + 0.5.
    uc = u - 0.5
    vc = v - 0.5
    x0 = int(wp.floor(uc))
    y0 = int(wp.floor(vc))
    fx = uc - float(x0)
    fy = vc - float(y0)
    xa = wp.clamp(x0, 0, w - 1)
    xb = wp.clamp(x0 + 1, 0, w - 1)
    ya = wp.clamp(y0, 0, h - 1)
    yb = wp.clamp(y0 + 1, 0, h - 1)
    top = _albedo_texel(g, ya, xa) * (1.0 - fx) + _albedo_texel(g, ya, xb) * fx
    bottom = _albedo_texel(g, yb, xa) * (1.0 - fx) + _albedo_texel(g, yb, xb) * fx
    s.albedo = (top * (1.0 - fy) + bottom * fy) / 255.0
    return s


@wp.func
def object_surface_at(table: ObjectTable, face: int) -> Surface:
    obj = table.face_object[face]
    s = Surface()
    s.label = int(table.label[obj])
    s.albedo = wp.vec3(float(table.albedo[obj, 0]), float(table.albedo[obj, 1]), float(table.albedo[obj, 2])) / 255.0
    return s


@wp.func
def surface_of(hit: RayHit, p: wp.vec3, ground: GroundRasters, statics: ObjectTable, dynamics: ObjectTable) -> Surface:
    if hit.kind == HIT_GROUND:
        return ground_surface_at(ground, p)
    if hit.kind == HIT_STATIC:
        return object_surface_at(statics, hit.face)
    return object_surface_at(dynamics, hit.face)


def ground_mesh_arrays(ground: GroundSurface, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (Hh*Wh, 3) float32 in the local frame and faces (2*(Hh-1)*(Wh-1), 3) int32.

    Cell (ix, iy) .. (ix+1, iy+1) is split along its (ix, iy)-(ix+1, iy+1) diagonal into
    (00, 10, 11) and (00, 11, 01), both counter-clockwise seen from above, as in
    engine.sim.scene.ground_height_at.
    """
    hh, wh = ground.height.shape
    ix, iy = np.meshgrid(np.arange(wh), np.arange(hh))
    x = ground.origin[0] + ix * ground.height_resolution - offset[0]
    y = ground.origin[1] + iy * ground.height_resolution - offset[1]
    z = ground.height.astype(np.float64) - offset[2]
    vertices = np.stack([x, y, z], axis=-1).reshape(-1, 3).astype(np.float32)
    v00 = (np.arange(hh - 1)[:, None] * wh + np.arange(wh - 1)[None, :]).ravel()
    v10, v01, v11 = v00 + 1, v00 + wh, v00 + wh + 1
    faces = np.concatenate([np.stack([v00, v10, v11], -1), np.stack([v00, v11, v01], -1)]).astype(np.int32)
    return vertices, faces


def check_meshes(meshes: TriangleMeshes, name: str) -> None:
    """ValueError naming `name` unless the soup's arrays are consistent."""
    if not isinstance(meshes, TriangleMeshes):
        raise TypeError(f"{name} must be a TriangleMeshes, got {type(meshes).__name__}")
    v, f, fo = np.asarray(meshes.vertices), np.asarray(meshes.faces), np.asarray(meshes.face_object)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"{name}.vertices must be (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"{name}.faces must be (F, 3), got {f.shape}")
    if fo.shape != (len(f),):
        raise ValueError(f"{name}.face_object must be ({len(f)},), got {fo.shape}")
    albedo_shape = np.shape(meshes.object_albedo)
    if albedo_shape != (meshes.num_objects, 3):
        raise ValueError(f"{name}.object_albedo must be ({meshes.num_objects}, 3), got {albedo_shape}")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"{name}.faces index vertices outside [0, {len(v)})")
    if len(f) and (fo.min() < 0 or fo.max() >= meshes.num_objects):
        raise ValueError(f"{name}.face_object indexes objects outside [0, {meshes.num_objects})")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name}.vertices contain non-finite values")


def object_table(meshes: TriangleMeshes, device) -> ObjectTable:
    """Upload face -> object -> (label, albedo); one dummy row keeps empty layers valid."""
    table = ObjectTable()
    fo = np.asarray(meshes.face_object, dtype=np.int32)
    labels = np.asarray(meshes.object_label, dtype=np.uint8)
    albedo = np.asarray(meshes.object_albedo, dtype=np.uint8).reshape(-1, 3)
    table.face_object = wp.array(fo if len(fo) else np.zeros(1, np.int32), dtype=wp.int32, device=device)
    table.label = wp.array(labels if len(labels) else np.zeros(1, np.uint8), dtype=wp.uint8, device=device)
    table.albedo = wp.array(albedo if len(albedo) else np.zeros((1, 3), np.uint8), dtype=wp.uint8, device=device)
    return table


def build_mesh(vertices: np.ndarray, faces: np.ndarray, device, constructor: str | None = None) -> wp.Mesh | None:
    """A warp Mesh of the soup (None when it has no faces)."""
    if len(faces) == 0:
        return None
    points = wp.array(np.ascontiguousarray(vertices, dtype=np.float32), dtype=wp.vec3, device=device)
    indices = wp.array(np.ascontiguousarray(faces, dtype=np.int32).ravel(), dtype=wp.int32, device=device)
    return wp.Mesh(points=points, indices=indices, bvh_constructor=constructor)


class DynamicLayer:
    """The per-frame mesh of moving objects: refit while the topology stays, else rebuilt.

    A refit keeps the tree of the frame it was built in; vehicles that drive apart make
    its boxes overlap, so the tree is rebuilt every `rebuild_every` frames regardless.
    """

    def __init__(self, device, rebuild_every: int = 16):
        self.device = device
        self.rebuild_every = rebuild_every
        self.mesh: wp.Mesh | None = None
        self.table: ObjectTable | None = None
        self._faces: np.ndarray | None = None
        self._refits = 0

    def update(self, meshes: TriangleMeshes, offset: np.ndarray) -> None:
        vertices = (np.asarray(meshes.vertices, dtype=np.float64) - offset).astype(np.float32)
        faces = np.asarray(meshes.faces, dtype=np.int32)
        same_topology = (
            self.mesh is not None
            and self._faces is not None
            and self._faces.shape == faces.shape
            and len(self.mesh.points) == len(vertices)
            and np.array_equal(self._faces, faces)
        )
        if same_topology and self._refits < self.rebuild_every:
            self.mesh.points.assign(vertices)
            self.mesh.refit()
            self._refits += 1
        else:
            # Small soups: the GPU LBVH builds in microseconds; on CPU warp uses SAH.
            self.mesh = build_mesh(vertices, faces, self.device, "lbvh" if self.device.is_cuda else None)
            self._faces = faces.copy()
            self._refits = 0
        self.table = object_table(meshes, self.device)

    @property
    def id(self):
        return self.mesh.id if self.mesh is not None else wp.uint64(0)
