"""Sensor simulator: ray-cast cameras and LiDAR against analytic answers on hand-made scenes.

The scene lies far from the world origin so the simulator's local frame is exercised.
Expected values come from float64 ray-plane / ray-box intersections in numpy.
"""

from __future__ import annotations

import numpy as np
import pytest

from engine.sim.scene import SKY_LABEL, GroundSurface, Lighting, TriangleMeshes, ground_height_at
from engine.sim.simulator import SensorSimulator
from mapping.semantics.taxonomy import fine_id

ORIGIN = np.array([1200.0, -800.0])  # ground lower corner, world xy
SIZE = 40.0  # metres
PLANE = (0.05, 0.02, 3.0)  # z = a (x - ORIGIN_x) + b (y - ORIGIN_y) + c
ROAD, SIDEWALK, BUILDING, CAR = fine_id("road"), fine_id("sidewalk"), fine_id("building"), fine_id("car")
CAM_XY = ORIGIN + np.array([10.0, 20.0])
NO_NOISE_DAY = Lighting(
    sun_direction=np.array([0.3, 0.2, 0.9]),
    sun_intensity=1.0,
    ambient=0.3,
    sky_colour=np.array([0.7, 0.8, 0.9]),
    headlights=0.0,
    exposure=1.5,
    noise_std=0.0,
    shadows=False,
)


def plane_z(xy: np.ndarray) -> np.ndarray:
    a, b, c = PLANE
    return a * (xy[..., 0] - ORIGIN[0]) + b * (xy[..., 1] - ORIGIN[1]) + c


def make_ground(height: np.ndarray | None = None, height_res: float = 1.0) -> GroundSurface:
    res = 0.25
    n = int(SIZE / res)
    iy, ix = np.mgrid[0:n, 0:n]
    label = np.where(((ix // 8) + (iy // 8)) % 2 == 0, ROAD, SIDEWALK).astype(np.uint8)  # 2 m checkerboard
    albedo = np.where((label == ROAD)[..., None], np.array([60, 60, 65]), np.array([150, 140, 130])).astype(np.uint8)
    if height is None:
        m = int(SIZE / height_res) + 1
        vy, vx = np.mgrid[0:m, 0:m] * height_res
        height = plane_z(np.stack([vx + ORIGIN[0], vy + ORIGIN[1]], -1)).astype(np.float32)
    return GroundSurface(ORIGIN.copy(), res, label, albedo, height_res, height)


def box_meshes(boxes: list[tuple[np.ndarray, np.ndarray]], labels: list[int]) -> TriangleMeshes:
    """Axis-aligned boxes (lo, hi) in world coordinates, faces counter-clockwise from outside."""
    corners = np.array([[(i >> k) & 1 for k in range(3)] for i in range(8)], dtype=np.float64)
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    tri = np.array([[q[0], q[1], q[2]] for q in quads] + [[q[0], q[2], q[3]] for q in quads], dtype=np.int32)
    vertices = [lo + corners * (hi - lo) for lo, hi in boxes]
    faces = [tri + 8 * i for i in range(len(boxes))]
    return TriangleMeshes(
        vertices=np.concatenate(vertices).astype(np.float32),
        faces=np.concatenate(faces),
        face_object=np.repeat(np.arange(len(boxes), dtype=np.int32), len(tri)),
        object_label=np.array(labels, dtype=np.uint8),
        object_albedo=np.full((len(boxes), 3), 180, dtype=np.uint8),
    )


def no_objects() -> TriangleMeshes:
    return TriangleMeshes(
        np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros(0, np.int32),
        np.zeros(0, np.uint8), np.zeros((0, 3), np.uint8),
    )  # fmt: skip


def look(position: np.ndarray, forward: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera -> world: z along `forward`, x to the right, y down."""
    z = np.asarray(forward, float) / np.linalg.norm(forward)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    pose[:3, 3] = position
    return pose


def pixel_rays(pose: np.ndarray, k: np.ndarray, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """World directions (H, W, 3), unnormalised with camera z = 1, through pixel centres."""
    v, u = np.mgrid[0:h, 0:w] + 0.5
    cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(k).T
    return cam @ pose[:3, :3].T, cam


def intrinsics(w: int, h: int, f: float) -> np.ndarray:
    return np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])


def ground_camera(pitch_deg: float) -> np.ndarray:
    p = np.deg2rad(pitch_deg)
    pos = np.array([*CAM_XY, plane_z(CAM_XY) + 1.6])
    return look(pos, np.array([np.cos(p), 0.0, -np.sin(p)]))


def test_ground_pixels_carry_raster_label_and_camera_depth(device):
    w, h = 40, 30
    k = intrinsics(w, h, 24.0)
    pose = ground_camera(pitch_deg=15.0)
    sim = SensorSimulator(make_ground(), no_objects(), device)
    frame = sim.render_cameras(None, pose[None], k[None], w, h, NO_NOISE_DAY, np.eye(4), seed=0)

    dirs, cam = pixel_rays(pose, k, w, h)
    a, b, _ = PLANE
    normal = np.array([-a, -b, 1.0])
    origin = pose[:3, 3]
    t = -(origin[2] - plane_z(origin[:2])) / (dirs @ normal)  # plane: n . (p - p0) = 0 along the ray
    hit_xy = origin[:2] + t[..., None] * dirs[..., :2]
    inside = (t > 0) & np.all((hit_xy > ORIGIN + 1e-3) & (hit_xy < ORIGIN + SIZE - 1e-3), axis=-1)
    assert inside.sum() > 200 and (~inside).sum() > 50, "the view must hold ground and sky"

    # Depth along the optical axis = camera z of the hit point = t (rays have camera z = 1).
    # 1e-4 relative: float32 BVH intersection at ~30 m in the local frame.
    np.testing.assert_allclose(frame.depth[0][inside], t[inside], rtol=1e-4, atol=1e-4)
    # Nearest-texel label, away from texel borders where float32 error could flip the texel.
    texel = (hit_xy - ORIGIN) / 0.25
    clear = inside & np.all(np.abs(texel - np.round(texel)) > 1e-2, axis=-1)
    idx = np.floor(texel[clear]).astype(int)
    expected = make_ground().label[idx[:, 1], idx[:, 0]]
    np.testing.assert_array_equal(frame.label[0][clear], expected)
    assert set(np.unique(expected)) == {ROAD, SIDEWALK}
    # What the camera does not hit is sky: label sky, depth 0.
    assert np.all(frame.label[0][~inside & (t < 0)] == SKY_LABEL)
    assert np.all(frame.depth[0][~inside & (t < 0)] == 0.0)
    assert cam[..., 2].min() == 1.0


def test_boxes_occlude_ground_nearest_wins(device):
    w, h = 48, 32
    k = intrinsics(w, h, 30.0)
    pose = ground_camera(pitch_deg=0.0)  # optical axis along +x: a box face x = x0 has depth x0 - x_cam
    cx, cy, cz = pose[:3, 3]
    static_box = (np.array([cx + 8.0, cy - 2.0, cz - 3.0]), np.array([cx + 10.0, cy + 2.0, cz + 1.5]))
    dynamic_box = (np.array([cx + 5.0, cy - 0.5, cz - 3.0]), np.array([cx + 5.5, cy + 0.5, cz + 0.5]))
    sim = SensorSimulator(make_ground(), box_meshes([static_box], [BUILDING]), device)
    frame = sim.render_cameras(
        box_meshes([dynamic_box], [CAR]), pose[None], k[None], w, h, NO_NOISE_DAY, np.eye(4), seed=0
    )

    dirs, _ = pixel_rays(pose, k, w, h)

    def front_face(lo, hi, margin=0.02):
        t = lo[0] - cx
        yz = pose[:3, 3][1:] + t * dirs[..., 1:]
        above_ground = yz[..., 1] > plane_z(np.stack([np.full_like(yz[..., 0], lo[0]), yz[..., 0]], -1)) + margin
        return np.all((yz > lo[1:] + margin) & (yz < hi[1:] - margin), axis=-1) & above_ground, t

    on_dynamic, t_dyn = front_face(*dynamic_box)
    on_static, t_static = front_face(*static_box)
    only_static = on_static & ~front_face(*dynamic_box, margin=-0.05)[0]
    assert on_dynamic.sum() > 10 and only_static.sum() > 50
    assert np.all(frame.label[0][on_dynamic] == CAR)
    np.testing.assert_allclose(frame.depth[0][on_dynamic], t_dyn, rtol=1e-5)
    assert np.all(frame.label[0][only_static] == BUILDING)
    np.testing.assert_allclose(frame.depth[0][only_static], t_static, rtol=1e-5)

    # The same dynamic topology moved aside (refit path): the static box shows through.
    moved = [(lo + np.array([0.0, 6.0, 0.0]), hi + np.array([0.0, 6.0, 0.0])) for lo, hi in [dynamic_box]]
    frame2 = sim.render_cameras(box_meshes(moved, [CAR]), pose[None], k[None], w, h, NO_NOISE_DAY, np.eye(4), seed=0)
    behind = on_dynamic & on_static
    assert behind.sum() > 10
    assert np.all(frame2.label[0][behind] == BUILDING)
    np.testing.assert_allclose(frame2.depth[0][behind], t_static, rtol=1e-5)


def test_camera_looking_up_sees_only_sky(device):
    w, h = 16, 12
    k = intrinsics(w, h, 8.0)  # ~90 degree field of view, all above the horizon
    pose = look(np.array([*CAM_XY, 10.0]), np.array([0.0, 0.0, 1.0]), up=(1.0, 0.0, 0.0))
    sim = SensorSimulator(make_ground(), box_meshes([(np.array([0, 0, 0.0]), np.array([1, 1, 1.0]))], [BUILDING]), device)
    frame = sim.render_cameras(None, pose[None], k[None], w, h, NO_NOISE_DAY, np.eye(4), seed=0)
    assert SKY_LABEL == fine_id("sky")
    assert np.all(frame.label == SKY_LABEL) and np.all(frame.depth == 0.0)
    horizon = NO_NOISE_DAY.sky_colour * 255
    # Sky blends from the horizon colour to a bluer zenith: blue stays, red and green drop.
    assert np.all(np.abs(frame.rgb[0, ..., 2].astype(float) - horizon[2]) <= 1.0)
    assert np.all(frame.rgb[0, ..., 0] < horizon[0]) and frame.rgb[0, h // 2, w // 2, 0] < frame.rgb[0, 0, 0, 0]


def test_shadows_and_headlights(device):
    w, h = 32, 24
    k = intrinsics(w, h, 16.0)
    pose = ground_camera(pitch_deg=30.0)
    cx, cy, cz = pose[:3, 3]
    wall = (np.array([cx + 6.0, cy - 10.0, cz - 3.0]), np.array([cx + 6.5, cy + 10.0, cz + 3.0]))
    sim = SensorSimulator(make_ground(), box_meshes([wall], [BUILDING]), device)
    # Sun low beyond the wall: the ground between camera and wall lies in its shadow.
    sun = np.array([1.0, 0.0, 0.5]) / np.sqrt(1.25)
    lit = Lighting(sun, 1.0, 0.2, np.array([0.7, 0.8, 0.9]), 0.0, 1.5, 0.0, False)
    shaded = Lighting(sun, 1.0, 0.2, np.array([0.7, 0.8, 0.9]), 0.0, 1.5, 0.0, True)
    a = sim.render_cameras(None, pose[None], k[None], w, h, lit, np.eye(4), seed=0)
    b = sim.render_cameras(None, pose[None], k[None], w, h, shaded, np.eye(4), seed=0)
    ground = np.isin(a.label[0], (ROAD, SIDEWALK))
    assert ground.sum() > 100
    assert np.all(b.rgb[0][ground].astype(int).sum(-1) < a.rgb[0][ground].astype(int).sum(-1))
    np.testing.assert_array_equal(a.label, b.label)

    # Night: headlights of an ego just behind the camera light the road ahead.
    ego = np.eye(4)
    ego[:3, 3] = [cx - 3.7, cy, plane_z(np.array([cx, cy]))]
    dark = Lighting(np.array([0.0, 0.0, -1.0]), 0.0, 0.02, np.array([0.02, 0.02, 0.05]), 0.0, 4.0, 0.0, True)
    lamps = Lighting(np.array([0.0, 0.0, -1.0]), 0.0, 0.02, np.array([0.02, 0.02, 0.05]), 1.0, 4.0, 0.0, True)
    sim_open = SensorSimulator(make_ground(), no_objects(), device)
    off = sim_open.render_cameras(None, pose[None], k[None], w, h, dark, ego, seed=0)
    on = sim_open.render_cameras(None, pose[None], k[None], w, h, lamps, ego, seed=0)
    centre = on.rgb[0, h // 2 - 2 : h // 2 + 2, w // 2 - 2 : w // 2 + 2].astype(int)
    assert np.all(centre > off.rgb[0, h // 2 - 2 : h // 2 + 2, w // 2 - 2 : w // 2 + 2].astype(int) + 20)


def test_radiometry_follows_the_documented_model(device):
    """Sun + ambient Lambert by day, and the low beams' uniform road irradiance at night."""
    w, h = 48, 32
    k = intrinsics(w, h, 24.0)
    m = int(SIZE) + 1
    flat = make_ground(np.full((m, m), 3.0, np.float32))
    flat = GroundSurface(flat.origin, flat.resolution, np.full_like(flat.label, ROAD),
                         np.full_like(flat.albedo, 100), flat.height_resolution, flat.height)  # fmt: skip
    sim = SensorSimulator(flat, no_objects(), device)
    pos = np.array([ORIGIN[0] + 2.0, ORIGIN[1] + 20.0, 3.0 + 1.6])  # 38 m of road ahead
    pose = look(pos, np.array([np.cos(0.3), 0.0, -np.sin(0.3)]))
    albedo, exposure = 100 / 255, 1.5

    def display(radiance):
        return np.round(255 * (1 - np.exp(-exposure * radiance)) ** (1 / 2.2))

    day = sim.render_cameras(None, pose[None], k[None], w, h, NO_NOISE_DAY, np.eye(4), seed=0)
    sun = NO_NOISE_DAY.sun_direction / np.linalg.norm(NO_NOISE_DAY.sun_direction)
    ground = day.depth[0] > 0
    expected = display(albedo * (NO_NOISE_DAY.ambient + NO_NOISE_DAY.sun_intensity * sun[2]))
    assert ground.sum() > 300
    assert np.all(np.abs(day.rgb[0][ground].astype(float) - expected) <= 1.0)  # float32 vs float64 rounding

    # Night: ego 3.7 m behind the camera so its lamps sit at the camera's x. Road inside the
    # beam (flat, 5-20 m ahead, within 9 degrees of the axis) receives `headlights`.
    ego = np.eye(4)
    ego[:3, 3] = [pos[0] - 3.7, pos[1], 3.0]
    night = Lighting(np.array([0.0, 0.0, -1.0]), 0.0, 0.02, np.array([0.02, 0.02, 0.05]), 0.3, exposure, 0.0, True)
    frame = sim.render_cameras(None, pose[None], k[None], w, h, night, ego, seed=0)
    dirs, _ = pixel_rays(pose, k, w, h)
    hit = pos + frame.depth[0][..., None] * dirs
    ahead = hit[..., 0] - pos[0]
    beam = (frame.depth[0] > 0) & (ahead > 5.0) & (ahead < 20.0) & (np.abs(hit[..., 1] - pos[1]) < 0.15 * ahead)
    assert beam.sum() > 30
    v = frame.rgb[0][beam].astype(float) / 255
    irradiance = -np.log(1 - v ** 2.2) / exposure / albedo
    # 5 %: the near-field guard (d^2 + 0.25) and uint8 quantisation of a ~0.4 display value.
    np.testing.assert_allclose(irradiance, night.ambient + night.headlights, rtol=0.05)
    # Everywhere on the road the pixels follow the documented lamp model (numpy twin below),
    # including the darkening past the cut-off; 4 %: uint8 quantisation at display >= 20 levels.
    lit = (frame.depth[0] > 0) & (frame.rgb[0][..., 0] >= 20) & (frame.rgb[0][..., 0] <= 235)
    v = frame.rgb[0][lit].astype(float) / 255
    measured = -np.log(1 - v ** 2.2) / exposure / albedo
    expected = night.ambient + lamp_irradiance(hit[lit], ego, night.headlights)
    np.testing.assert_allclose(measured, expected[:, None].repeat(3, 1), rtol=0.04, atol=0.004)
    assert expected.min() < 0.5 * expected.max()  # the view spans the bright pool and its darker edge


def lamp_irradiance(p: np.ndarray, ego_to_world: np.ndarray, headlights: float) -> np.ndarray:
    """engine.sim.shading's low-beam model in float64 for flat ground (normal +z)."""
    from engine.sim import shading as sh

    lamps = sh.HEADLIGHT_POSITIONS_EGO @ ego_to_world[:3, :3].T + ego_to_world[:3, 3]
    fwd, up = ego_to_world[:3, 0], ego_to_world[:3, 2]
    tan_c, tan_f = np.tan(np.deg2rad(sh.HEADLIGHT_CUTOFF_DEG)), np.tan(np.deg2rad(sh.HEADLIGHT_FADE_END_DEG))
    cos_i, cos_o = np.cos(np.deg2rad(sh.HEADLIGHT_INNER_DEG)), np.cos(np.deg2rad(sh.HEADLIGHT_OUTER_DEG))
    i0 = headlights / 2 * sh.HEADLIGHT_POSITIONS_EGO[0, 2] ** 2 / tan_c**3
    total = np.zeros(len(p))
    for lamp in lamps:
        l = p - lamp
        d2 = (l**2).sum(-1)
        l /= np.sqrt(d2)[:, None]
        sin_dep = -(l @ up)
        horiz = l + sin_dep[:, None] * up
        hl = np.linalg.norm(horiz, axis=-1)
        x = np.clip(((horiz @ fwd) / hl - cos_o) / (cos_i - cos_o), 0, 1)
        lateral = x * x * (3 - 2 * x)
        tan_dep = sin_dep / hl
        vertical = np.where(tan_dep >= tan_c, (tan_c / np.maximum(tan_dep, 1e-9)) ** 3,
                            np.clip((tan_dep - tan_f) / (tan_c - tan_f), 0, 1))  # fmt: skip
        total += i0 * lateral * vertical * np.maximum(-l[:, 2], 0) / (d2 + 0.25)
    return total


def test_same_seed_same_images_and_scans(device):
    w, h = 24, 16
    k = intrinsics(w, h, 12.0)
    pose = ground_camera(pitch_deg=10.0)
    sim = SensorSimulator(make_ground(), no_objects(), device)
    noisy = Lighting(NO_NOISE_DAY.sun_direction, 1.0, 0.3, NO_NOISE_DAY.sky_colour, 0.0, 1.5, 0.03, True)
    f1, f2, f3 = (sim.render_cameras(None, pose[None], k[None], w, h, noisy, np.eye(4), seed=s) for s in (7, 7, 8))
    np.testing.assert_array_equal(f1.rgb, f2.rgb)
    assert np.any(f1.rgb != f3.rgb)
    np.testing.assert_array_equal(f1.label, f3.label)
    clean = sim.render_cameras(None, pose[None], k[None], w, h, NO_NOISE_DAY, np.eye(4), seed=7)
    # noise_std 0.03 of full scale ~ 7.7 levels; the mean residual of 1152 samples is near 0.
    resid = f1.rgb.astype(float) - clean.rgb.astype(float)
    unclipped = (clean.rgb > 30) & (clean.rgb < 225)
    assert 5.0 < resid[unclipped].std() < 10.5 and abs(resid[unclipped].mean()) < 1.5

    lidar = np.eye(4)
    lidar[:3, 3] = [*CAM_XY, plane_z(CAM_XY) + 1.8]
    args = (lidar, np.linspace(-25.0, -5.0, 4), 48, 60.0, 0.05)
    s1, s2, s3 = (sim.render_lidar(None, *args, seed=s) for s in (3, 3, 4))
    np.testing.assert_array_equal(s1, s2)
    assert s1.shape == s3.shape and np.any(s1 != s3)


def test_lidar_ground_returns_lie_on_the_ground_surface(device, rng):
    height_res = 2.0
    m = int(SIZE / height_res) + 1
    bumps = (3.0 + 0.4 * rng.standard_normal((m, m))).astype(np.float32)  # non-planar: the diagonal split matters
    ground = make_ground(bumps, height_res)
    lo = np.array([*(CAM_XY + [6.0, -1.0]), 0.0])
    hi = np.array([*(CAM_XY + [8.0, 1.0]), 6.0])
    sim = SensorSimulator(ground, box_meshes([(lo, hi)], [BUILDING]), device)
    pose = np.eye(4)
    yaw = 0.3
    pose[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
    pose[:3, 3] = [*CAM_XY, ground_height_at(ground, CAM_XY) + 1.8]
    elevations = np.linspace(-30.0, 2.0, 8)
    pts = sim.render_lidar(None, pose, elevations, 90, 15.0, 0.0, seed=0)
    assert pts.shape[1] == 5 and pts.dtype == np.float32
    world = pts[:, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
    on_ground = pts[:, 4] == 1.0
    assert on_ground.sum() > 300 and (~on_ground).sum() > 10
    # 1e-4 m: float32 intersection and output at ~15 m (measured max ~4e-6 m); the other
    # diagonal split would be off by up to ~0.9 m here.
    np.testing.assert_allclose(world[on_ground, 2], ground_height_at(ground, world[on_ground, :2]), atol=1e-4)
    # Object returns lie on the box surface; every return within max_range.
    box_pts = world[~on_ground]
    inside = np.all((box_pts >= lo - 1e-3) & (box_pts <= hi + 1e-3), axis=1)
    assert np.all(inside)
    dist_to_face = np.min(np.abs(np.concatenate([box_pts - lo, box_pts - hi], 1)[:, [0, 1, 3, 4]]), axis=1)
    assert np.all(dist_to_face < 1e-3)
    assert np.all(np.linalg.norm(pts[:, :3], axis=1) <= 15.0 + 1e-4)
    assert np.all((pts[:, 3] >= 0) & (pts[:, 3] <= 1))
    # Brighter albedo returns more: sidewalk texels (150) against road (60).
    lab = ground.label[
        np.floor((world[on_ground, 1] - ORIGIN[1]) / 0.25).astype(int),
        np.floor((world[on_ground, 0] - ORIGIN[0]) / 0.25).astype(int),
    ]
    inten = pts[on_ground, 3]
    assert inten[lab == SIDEWALK].mean() > 1.5 * inten[lab == ROAD].mean()

    # Range noise moves points along their beams only, with the requested spread.
    noisy = sim.render_lidar(None, pose, elevations, 90, 15.0, 0.05, seed=1)
    assert noisy.shape == pts.shape
    r0, r1 = np.linalg.norm(pts[:, :3], axis=1), np.linalg.norm(noisy[:, :3], axis=1)
    np.testing.assert_allclose(noisy[:, :3] / r1[:, None], pts[:, :3] / r0[:, None], atol=1e-5)
    assert 0.04 < np.std(r1 - r0) < 0.06  # ~400 samples: std within ~10 % of 0.05


def test_invalid_inputs_name_the_argument():
    sim = SensorSimulator(make_ground(), no_objects(), "cpu")
    k = intrinsics(8, 6, 4.0)
    pose = ground_camera(0.0)
    with pytest.raises(ValueError, match="world_from_cams"):
        sim.render_cameras(None, pose, k[None], 8, 6, NO_NOISE_DAY, np.eye(4), 0)
    with pytest.raises(ValueError, match="intrinsics"):
        sim.render_cameras(None, pose[None], k, 8, 6, NO_NOISE_DAY, np.eye(4), 0)
    with pytest.raises(ValueError, match="width and height"):
        sim.render_cameras(None, pose[None], k[None], 0, 6, NO_NOISE_DAY, np.eye(4), 0)
    scaled = pose.copy()
    scaled[:3, :3] *= 2.0
    with pytest.raises(ValueError, match="orthonormal"):
        sim.render_cameras(None, scaled[None], k[None], 8, 6, NO_NOISE_DAY, np.eye(4), 0)
    bad = box_meshes([(np.zeros(3), np.ones(3))], [CAR])
    bad = TriangleMeshes(bad.vertices, bad.faces + 8, bad.face_object, bad.object_label, bad.object_albedo)
    with pytest.raises(ValueError, match="dynamic.faces"):
        sim.render_cameras(bad, pose[None], k[None], 8, 6, NO_NOISE_DAY, np.eye(4), 0)
    with pytest.raises(ValueError, match="elevations_deg"):
        sim.render_lidar(None, np.eye(4), np.array([95.0]), 8, 10.0, 0.0, 0)
    with pytest.raises(ValueError, match="world_from_lidar"):
        sim.render_lidar(None, np.eye(3), np.array([0.0]), 8, 10.0, 0.0, 0)
    with pytest.raises(TypeError, match="ground"):
        SensorSimulator("not a ground", no_objects(), "cpu")


def test_bench_script_runs_small(tmp_path):
    import importlib.util
    import json
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "bench_sim.py"
    spec = importlib.util.spec_from_file_location("bench_sim", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    out = tmp_path / "bench.json"
    results = bench.main(["--device", "cpu", "--small", "--warmup", "0", "--repeats", "1", "--out", str(out)])
    assert json.loads(out.read_text())["rows"] == results["rows"]
    assert [r["case"] for r in results["rows"]][-1] == "lidar"
    assert all(r["rays_per_s"] > 0 for r in results["rows"])
