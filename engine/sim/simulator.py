"""The sensor simulator: a static world uploaded once, cameras and LiDAR rendered per frame.

Frames: inputs are world-frame numpy arrays (engine.sim.scene). Poses are 4x4
``world_from_<sensor>`` matrices; cameras use the OpenCV frame, the LiDAR x forward /
y left / z up. Outputs are in the sensors' own frames (image planes, camera depth,
LiDAR points), so callers never see the simulator's internal local frame
(engine.sim.raycast). Everything runs as warp kernels on `device`; no per-pixel Python.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from engine.kernels.device import init_warp
from engine.sim.camera import CameraFrame, check_cameras, launch_cameras
from engine.sim.lidar import beam_directions, check_lidar, launch_lidar
from engine.sim.raycast import (
    DynamicLayer,
    GroundRasters,
    SceneIds,
    build_mesh,
    check_meshes,
    ground_mesh_arrays,
    object_table,
)
from engine.sim.scene import SKY_LABEL, GroundSurface, Lighting, TriangleMeshes
from engine.sim.shading import shade_params


_NO_OBJECTS = TriangleMeshes(
    vertices=np.zeros((0, 3), np.float32),
    faces=np.zeros((0, 3), np.int32),
    face_object=np.zeros(0, np.int32),
    object_label=np.zeros(0, np.uint8),
    object_albedo=np.zeros((0, 3), np.uint8),
)


def _seed32(seed: int) -> int:
    # warp's rand_init takes a 32-bit seed; fold larger seeds rather than overflow.
    return int(np.int64(seed) & 0x7FFFFFFF)


class SensorSimulator:
    """Ray-cast cameras and LiDAR over one location.

    The ground (its height grid triangulated exactly as engine.sim.scene defines it, so
    every ground hit lies on ground_height_at's surface) and the static objects become
    warp meshes with BVHs once; each render call takes the moving objects of its instant
    and refits or rebuilds their mesh.
    """

    def __init__(self, ground: GroundSurface, static: TriangleMeshes, device: str = "cpu"):
        init_warp()
        if not isinstance(ground, GroundSurface):
            raise TypeError(f"ground must be a GroundSurface, got {type(ground).__name__}")
        check_meshes(static, "static")
        self.device = wp.get_device(device)
        # Local frame: world shifted to the ground's centre keeps float32 precise (raycast.py).
        centre = ground.origin + 0.5 * (ground.extent - ground.origin)
        self.offset = np.array([centre[0], centre[1], float(np.median(ground.height))], dtype=np.float64)
        self.ground = ground

        vertices, faces = ground_mesh_arrays(ground, self.offset)
        # A regular grid needs no SAH: warp's default (LBVH on CUDA, SAH on CPU) builds fast and well.
        self._ground_mesh = build_mesh(vertices, faces, self.device)
        self._rasters = GroundRasters()
        self._rasters.label = wp.array(np.ascontiguousarray(ground.label), dtype=wp.uint8, device=self.device)
        self._rasters.albedo = wp.array(np.ascontiguousarray(ground.albedo), dtype=wp.uint8, device=self.device)
        self._rasters.origin = wp.vec2(*(ground.origin - self.offset[:2]))
        self._rasters.inv_res = 1.0 / float(ground.resolution)

        static_vertices = (np.asarray(static.vertices, dtype=np.float64) - self.offset).astype(np.float32)
        # SAH once for the static world: best traversal, built a single time.
        self._static_mesh = build_mesh(static_vertices, np.asarray(static.faces), self.device, "sah")
        self._static_table = object_table(static, self.device)
        self._dynamic = DynamicLayer(self.device)
        self._beam_cache: dict[tuple, wp.array] = {}

    def _local(self, world_from_x: np.ndarray) -> np.ndarray:
        local = np.array(world_from_x, dtype=np.float64, copy=True)
        local[..., :3, 3] -= self.offset
        return local

    def _prepare(self, dynamic: TriangleMeshes | None) -> SceneIds:
        if dynamic is None:
            dynamic = _NO_OBJECTS
        check_meshes(dynamic, "dynamic")
        self._dynamic.update(dynamic, self.offset)
        ids = SceneIds()
        ids.ground_mesh = self._ground_mesh.id if self._ground_mesh is not None else wp.uint64(0)
        ids.static_mesh = self._static_mesh.id if self._static_mesh is not None else wp.uint64(0)
        ids.dynamic_mesh = self._dynamic.id
        return ids

    def render_cameras(
        self,
        dynamic: TriangleMeshes | None,
        world_from_cams: np.ndarray,
        intrinsics: np.ndarray,
        width: int,
        height: int,
        lighting: Lighting,
        ego_to_world: np.ndarray,
        seed: int,
        sky_label: int = SKY_LABEL,
    ) -> CameraFrame:
        """RGB, fine labels and depth of C cameras (engine.sim.camera).

        dynamic: the moving objects of this instant (None: none). world_from_cams (C, 4, 4)
        OpenCV camera -> world; intrinsics (C, 3, 3) for width x height images; ego_to_world
        places the headlights; seed drives the sensor noise; sky_label is given to rays
        that hit nothing.
        """
        world_from_cams = np.asarray(world_from_cams, dtype=np.float64)
        intrinsics = np.asarray(intrinsics, dtype=np.float64)
        check_cameras(world_from_cams, intrinsics, width, height)
        ego_to_world = np.asarray(ego_to_world, dtype=np.float64)
        if ego_to_world.shape != (4, 4) or not np.all(np.isfinite(ego_to_world)):
            raise ValueError(f"ego_to_world must be a finite (4, 4) pose, got {ego_to_world.shape}")
        if not isinstance(lighting, Lighting):
            raise TypeError(f"lighting must be a Lighting, got {type(lighting).__name__}")
        if not 0 <= int(sky_label) <= 255:
            raise ValueError(f"sky_label must fit uint8, got {sky_label}")
        ids = self._prepare(dynamic)
        sp = shade_params(lighting, self._local(ego_to_world), sky_label)
        return launch_cameras(
            ids,
            self._rasters,
            self._static_table,
            self._dynamic.table,
            self._local(world_from_cams),
            intrinsics,
            int(width),
            int(height),
            sp,
            _seed32(seed),
            self.device,
        )

    def render_lidar(
        self,
        dynamic: TriangleMeshes | None,
        world_from_lidar: np.ndarray,
        elevations_deg: np.ndarray,
        azimuth_steps: int,
        max_range: float,
        range_noise_std: float,
        seed: int,
    ) -> np.ndarray:
        """(P, 5) float32 x, y, z, intensity, is_ground in the LiDAR frame (engine.sim.lidar).

        One sweep of len(elevations_deg) beams x azimuth_steps; returns within max_range
        metres, Gaussian range noise of range_noise_std metres drawn from `seed`.
        """
        world_from_lidar = np.asarray(world_from_lidar, dtype=np.float64)
        el = check_lidar(world_from_lidar, elevations_deg, azimuth_steps, max_range, range_noise_std)
        key = (tuple(el.tolist()), int(azimuth_steps))
        if key not in self._beam_cache:
            dirs = beam_directions(el, int(azimuth_steps)).astype(np.float32)
            self._beam_cache[key] = wp.array(dirs, dtype=wp.vec3, device=self.device)
        ids = self._prepare(dynamic)
        return launch_lidar(
            ids,
            self._rasters,
            self._static_table,
            self._dynamic.table,
            self._local(world_from_lidar),
            self._beam_cache[key],
            float(max_range),
            float(range_noise_std),
            _seed32(seed),
            self.device,
        )
