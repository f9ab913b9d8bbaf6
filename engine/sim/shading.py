"""Light transport of the synthetic cameras: sun, sky, headlights, exposure, tone map, noise.

Radiometry (deliberately simple, one bounce, no 1/pi): a surface of reflectance
albedo in [0, 1] and unit normal n leaves radiance

    L = albedo * (ambient + sun_intensity * max(n . s, 0) * visible + E_headlights)

where s is the unit direction towards the sun and `visible` is 0 when a shadow ray
towards the sun is blocked (Lighting.shadows) else 1. The camera maps radiance to a
display value with exposure and a filmic curve, 1 - exp(-exposure * L), then sRGB-like
gamma 1/2.2. The sky is not exposed: Lighting.sky_colour is its display colour at the
horizon, blending to a deeper zenith colour with elevation, so a trip sets its sky
directly. Sensor noise is Gaussian per pixel and channel with std Lighting.noise_std
(fraction of full scale) after tone mapping, drawn from warp's counter-based RNG with
state rand_init(seed, linear pixel index): the same seed gives the same image.

Headlights (ego frame, x forward, y left, z up, origin on the ground below the rear
axle): two low-beam lamps at HEADLIGHT_POSITIONS_EGO. A lamp's intensity depends on the
depression angle theta of the direction to the lit point below the ego's horizontal
plane and on its horizontal angle phi from the ego's forward axis:

    I = I0 * lateral(phi) * vertical(theta)
    vertical = (tan theta_c / tan theta)^3   for theta >= theta_c (the cut-off line)
             fading linearly in tan theta to 0 at HEADLIGHT_FADE_END_DEG above it
    lateral  = smoothstep from 1 inside HEADLIGHT_INNER_DEG to 0 at HEADLIGHT_OUTER_DEG

and irradiance E = I * max(n . l, 0) / (d^2 + HEADLIGHT_NEAR_SQ). The cubic profile is
what real low beams approximate: flat road at distance d (tan theta = h / d, incidence
cos = h / d) receives E = I0 tan^3 theta_c / h^2 whatever d, so with
I0 = headlights / 2 * h^2 / tan^3 theta_c per lamp the road inside the beam receives
`headlights` from the pair (the same unit as sun_intensity) out to h / tan theta_c
(about 27 m), then darkens quickly. Surfaces facing the lamps (vehicles, poles) get far
more, as at night on a real road.
"""

from __future__ import annotations

import numpy as np
import warp as wp

# Rendering is not differentiated: skip adjoint code generation (faster compiles).
wp.set_module_options({"enable_backward": False})

HEADLIGHT_POSITIONS_EGO = np.array([[3.7, 0.75, 0.7], [3.7, -0.75, 0.7]])  # metres
HEADLIGHT_CUTOFF_DEG = 1.5  # theta_c, below the horizontal
HEADLIGHT_FADE_END_DEG = -2.5  # fully dark this far *above* the horizontal
HEADLIGHT_INNER_DEG = 20.0
HEADLIGHT_OUTER_DEG = 40.0
HEADLIGHT_NEAR_SQ = wp.constant(0.25)  # m^2, keeps surfaces touching a lamp finite
SKY_ZENITH_TINT = np.array([0.55, 0.7, 1.0])  # zenith = horizon * tint: deeper blue overhead
DISPLAY_GAMMA = wp.constant(1.0 / 2.2)


@wp.struct
class ShadeParams:
    sun_dir: wp.vec3  # unit, towards the sun
    sun_intensity: float
    ambient: float
    sky_horizon: wp.vec3
    sky_zenith: wp.vec3
    headlights: float  # road irradiance of the pair inside the beam; 0 switches them off
    lamp_a: wp.vec3  # local frame
    lamp_b: wp.vec3
    ego_forward: wp.vec3  # unit, local frame
    ego_up: wp.vec3
    cos_inner: float
    cos_outer: float
    tan_cutoff: float
    tan_fade_end: float
    lamp_i0: float  # I0 per lamp, folded on the host
    exposure: float
    noise_std: float
    shadows: int
    sky_label: int


def shade_params(lighting, ego_to_local: np.ndarray, sky_label: int) -> ShadeParams:
    """Fold a Lighting and the ego pose (already in the local frame) into kernel constants."""
    p = ShadeParams()
    sun = np.asarray(lighting.sun_direction, dtype=np.float64)
    norm = np.linalg.norm(sun)
    if sun.shape != (3,) or not np.isfinite(norm) or norm < 1e-9:
        raise ValueError(f"lighting.sun_direction must be a non-zero (3,) vector, got {lighting.sun_direction!r}")
    p.sun_dir = wp.vec3(*(sun / norm))
    p.sun_intensity = float(lighting.sun_intensity)
    p.ambient = float(lighting.ambient)
    horizon = np.asarray(lighting.sky_colour, dtype=np.float64)
    if horizon.shape != (3,):
        raise ValueError(f"lighting.sky_colour must be (3,), got {horizon.shape}")
    p.sky_horizon = wp.vec3(*horizon)
    p.sky_zenith = wp.vec3(*(horizon * SKY_ZENITH_TINT))
    p.headlights = float(lighting.headlights)
    lamps = HEADLIGHT_POSITIONS_EGO @ ego_to_local[:3, :3].T + ego_to_local[:3, 3]
    p.lamp_a, p.lamp_b = wp.vec3(*lamps[0]), wp.vec3(*lamps[1])
    p.ego_forward = wp.vec3(*ego_to_local[:3, 0])
    p.ego_up = wp.vec3(*ego_to_local[:3, 2])
    p.cos_inner = float(np.cos(np.deg2rad(HEADLIGHT_INNER_DEG)))
    p.cos_outer = float(np.cos(np.deg2rad(HEADLIGHT_OUTER_DEG)))
    tan_c = float(np.tan(np.deg2rad(HEADLIGHT_CUTOFF_DEG)))
    p.tan_cutoff = tan_c
    p.tan_fade_end = float(np.tan(np.deg2rad(HEADLIGHT_FADE_END_DEG)))
    lamp_height = HEADLIGHT_POSITIONS_EGO[0, 2]
    p.lamp_i0 = float(lighting.headlights) / 2.0 * lamp_height**2 / tan_c**3
    p.exposure = float(lighting.exposure)
    p.noise_std = float(lighting.noise_std)
    p.shadows = int(bool(lighting.shadows))
    p.sky_label = int(sky_label)
    return p


@wp.func
def sky_colour(sp: ShadeParams, d: wp.vec3) -> wp.vec3:
    """Display colour of the sky along unit world direction d (haze below the horizon)."""
    if d[2] <= 0.0:
        return sp.sky_horizon * 0.9
    w = wp.sqrt(wp.min(d[2], 1.0))
    return sp.sky_horizon * (1.0 - w) + sp.sky_zenith * w


@wp.func
def _smoothstep(x: float) -> float:
    x = wp.clamp(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


@wp.func
def _lamp(sp: ShadeParams, lamp: wp.vec3, p: wp.vec3, n: wp.vec3) -> float:
    to_p = p - lamp
    d2 = wp.dot(to_p, to_p)
    l_dir = to_p / wp.sqrt(d2)
    sin_dep = -wp.dot(l_dir, sp.ego_up)
    horizontal = l_dir + sp.ego_up * sin_dep
    h_len = wp.length(horizontal)
    if h_len < 1.0e-6:
        return 0.0
    lateral = _smoothstep((wp.dot(horizontal, sp.ego_forward) / h_len - sp.cos_outer) / (sp.cos_inner - sp.cos_outer))
    tan_dep = sin_dep / h_len
    vertical = float(0.0)
    if tan_dep >= sp.tan_cutoff:
        r = sp.tan_cutoff / tan_dep
        vertical = r * r * r
    else:
        vertical = wp.clamp((tan_dep - sp.tan_fade_end) / (sp.tan_cutoff - sp.tan_fade_end), 0.0, 1.0)
    return sp.lamp_i0 * lateral * vertical * wp.max(-wp.dot(n, l_dir), 0.0) / (d2 + HEADLIGHT_NEAR_SQ)


@wp.func
def irradiance(sp: ShadeParams, p: wp.vec3, n: wp.vec3, sun_visible: float) -> float:
    e = sp.ambient + sp.sun_intensity * wp.max(wp.dot(n, sp.sun_dir), 0.0) * sun_visible
    if sp.headlights > 0.0:
        e = e + _lamp(sp, sp.lamp_a, p, n) + _lamp(sp, sp.lamp_b, p, n)
    return e


@wp.func
def tone_map(sp: ShadeParams, radiance: wp.vec3) -> wp.vec3:
    r = wp.vec3(
        1.0 - wp.exp(-sp.exposure * radiance[0]),
        1.0 - wp.exp(-sp.exposure * radiance[1]),
        1.0 - wp.exp(-sp.exposure * radiance[2]),
    )
    return wp.vec3(wp.pow(r[0], DISPLAY_GAMMA), wp.pow(r[1], DISPLAY_GAMMA), wp.pow(r[2], DISPLAY_GAMMA))


@wp.func
def to_uint8(v: float) -> wp.uint8:
    return wp.uint8(int(wp.clamp(v, 0.0, 1.0) * 255.0 + 0.5))
