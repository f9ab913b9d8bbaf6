"""ReconConfig: every parameter of road surface reconstruction (Hydra group ``recon``).

A plain frozen dataclass: engine/recon never parses configs; entry scripts compose the
group and hand the dataclass in (mapping.configs registers it). Units: metres, pixels,
learning rates per Adam step. Defaults follow the reference implementation
(../shared/design/REFERENCE.md, RoGS); where they depart, the field comment says so.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields

_KEYED_WHEN_SET = {"image_width": 0, "crop_top": 0.0}  # field -> its no-op default (ReconConfig.optimisation_dict)


@dataclass(frozen=True)
class StepEngine:
    """How a step is computed, not what: the engines agree up to float rounding, so these switches stay out
    of the cache key (as the device does). Hydra: recon.engine.*."""

    fused: bool = True  # the step's glue as fused warp kernels (engine.recon.fused); False: the former torch ops
    cuda_graph: bool = True  # CUDA: replay the fused step as a CUDA graph per reconstruction (engine.recon.graph)
    graph_warmup: int = 3  # eager steps before the capture (optimiser state, key capacity, kernel loads)
    cull_table_mib: int = 2048  # culled index lists of every view precomputed when they fit in this many MiB

    def __post_init__(self) -> None:
        for name in ("graph_warmup", "cull_table_mib"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (1 if name == "graph_warmup" else 0):
                raise ValueError(f"recon.engine.{name}: must be an int >= {1 if name == 'graph_warmup' else 0}, "
                                 f"got {v!r}")


@dataclass(frozen=True)
class ReconConfig:
    # surfel field
    spacing: float = 0.05  # grid spacing of the surfel meshgrid
    radius: float = 7.0  # kept cells within this L-inf distance of an ego position
    opacity_init: float = 0.99  # the reference starts at sigmoid^-1(1) = inf (opacity frozen at 1)
    scale_init: float = 0.6  # initial std of a surfel, fraction of the spacing
    # views: surfels rasterised for a view lie in a box on the ground in front of the camera
    cull_ahead: float = 50.0  # along the camera's ground-projected optical axis
    cull_behind: float = 1.0  # behind the camera centre (wide lenses see the ground beside them)
    cull_width: float = 40.0  # across, centred on the axis
    # input images (engine.recon.views.resize_view): resized to image_width pixels wide (aspect kept; 0 = as
    # stored), then the top crop_top of the rows cut (sky), intrinsics following. The reference: nuScenes
    # 1600 x 900 -> 800 x 450, top half cut (800 x 225); source=nuscenes sets that (conf/source/nuscenes.yaml).
    image_width: int = 0
    crop_top: float = 0.0
    # render near / far planes (metres of camera z; surfels with centre depth outside are not rasterised):
    # the reference's (1, 20) m, the loss mask's range, so the far ground (many tiny surfels per pixel at
    # the horizon, no loss there) costs nothing
    near: float = 1.0
    far: float = 20.0
    # loss mask: rendered depth in (depth_min, depth_max), segmentation not MASK, opened by open_px
    depth_min: float = 1.0
    depth_max: float = 20.0
    open_px: int = 5  # square kernel side; 0 or 1 = no opening
    # Composited colour and class probabilities divided by the pixel's alpha, and pixels of alpha below
    # loss_min_alpha left out: over a black background a partly covered pixel (the field's edge) is darker
    # and less probable, which pulls surfels towards the cameras (up) to cover more. The reference does neither.
    coverage_normalised: bool = True
    loss_min_alpha: float = 0.5
    # losses
    rgb_weight: float = 1.0  # masked L1 of exp(a) I + b per channel against the image
    semantic_weight: float = 0.06  # NLL of the log composited class probabilities
    smooth_weight: float = 1.0  # sum over culled surfels of the mean squared z step to the grid neighbours
    lidar_weight: float = 0.5  # sum over culled surfels of (z - nearest road LiDAR z)^2; 0 = off
    lidar_max_distance: float = 1.0  # surfels farther (xy) from every road LiDAR point get no target
    # optimiser: Adam, one image per step, epochs over all images (keyframes and sweeps)
    epochs: int = 2
    lr_class: float = 0.1
    lr_rgb: float = 0.008
    lr_opacity: float = 1e-4
    lr_scale: float = 1e-4
    lr_rotation: float = 1e-4
    lr_z_init: float = 1.6e-5  # times the camera extent, decaying log-linearly over all steps ...
    lr_z_final: float = 1.6e-6  # ... to this times the extent
    lr_exposure: float = 1e-3
    adam_eps: float = 1e-15
    seed: int = 0
    checkpoint_every: int = 500  # steps between checkpoints (and at the end)
    log_every: int = 10  # steps between progress-bar updates (each costs a host sync)
    # BEV render
    bev_alpha_threshold: float = 0.5  # observed where the accumulated opacity exceeds this
    bev_camera_height: float = 50.0  # metres above the ego origin
    bev_resolution: float = 0.05  # metres per BEV pixel (20 px/m, the reference); the margin stays 4 m
    # segmentation input (applied by the glue in mapping.labels)
    movable_dilation_px: float = 10.0  # movable-object mask growth at reference_width, scaled with the image width
    reference_width: int = 800
    rear_mask_fraction: float = 0.17  # bottom rows of the rear camera(s) masked (ego body)
    rear_cameras: tuple[str, ...] = ("CAM_BACK",)
    # trips: one reconstruction per trip, or per group of trips whose trajectories come within group_distance
    multi_trip: bool = False
    group_distance: float = 20.0
    max_trips: int = 50
    splits: tuple[str, ...] = ("train", "val")  # which splits a run reconstructs
    engine: StepEngine = field(default_factory=StepEngine)  # how steps run (not in the cache key)

    def __post_init__(self) -> None:
        for f in fields(self):  # OmegaConf hands lists for tuple fields
            if isinstance(getattr(self, f.name), list):
                object.__setattr__(self, f.name, tuple(getattr(self, f.name)))
        positive = ("spacing", "radius", "scale_init", "cull_ahead", "cull_width", "near", "far", "depth_max",
                    "reference_width", "bev_camera_height", "bev_resolution", "lidar_max_distance",
                    "group_distance")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"recon.{name}: must be > 0, got {getattr(self, name)}")
        nonneg = ("cull_behind", "depth_min", "open_px", "rgb_weight", "semantic_weight", "smooth_weight",
                  "lidar_weight", "lr_class", "lr_rgb", "lr_opacity", "lr_scale", "lr_rotation", "lr_z_init",
                  "lr_z_final", "lr_exposure", "movable_dilation_px", "rear_mask_fraction", "bev_alpha_threshold",
                  "loss_min_alpha")
        for name in nonneg:
            if not getattr(self, name) >= 0:
                raise ValueError(f"recon.{name}: must be >= 0, got {getattr(self, name)}")
        if not 0.0 < self.opacity_init < 1.0:
            raise ValueError(f"recon.opacity_init: must be in (0, 1), got {self.opacity_init}")
        if not self.far > self.near:
            raise ValueError(f"recon.far: must be > recon.near ({self.near}), got {self.far}")
        if not self.depth_max > self.depth_min:
            raise ValueError(f"recon.depth_max: must be > recon.depth_min ({self.depth_min}), got {self.depth_max}")
        if self.lr_z_init > 0 and not self.lr_z_final > 0:
            raise ValueError(f"recon.lr_z_final: must be > 0 when lr_z_init > 0 (log-linear decay), "
                             f"got {self.lr_z_final}")
        if not self.rear_mask_fraction < 1.0:
            raise ValueError(f"recon.rear_mask_fraction: must be < 1, got {self.rear_mask_fraction}")
        if not self.loss_min_alpha < 1.0:
            raise ValueError(f"recon.loss_min_alpha: must be < 1, got {self.loss_min_alpha}")
        if isinstance(self.image_width, bool) or not isinstance(self.image_width, int) or self.image_width < 0:
            raise ValueError(f"recon.image_width: must be an int >= 0 (0 = the stored width), got {self.image_width!r}")
        if not 0.0 <= self.crop_top < 1.0:
            raise ValueError(f"recon.crop_top: must be in [0, 1), got {self.crop_top}")
        if not self.bev_alpha_threshold < 1.0:
            raise ValueError(f"recon.bev_alpha_threshold: must be < 1, got {self.bev_alpha_threshold}")
        for name in ("epochs", "checkpoint_every", "log_every", "max_trips"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"recon.{name}: must be an int >= 1, got {v!r}")

    def optimisation_dict(self) -> dict:
        """The fields that change what one group's optimisation computes (keys checkpoints and caches).

        The bev_* fields only change the renders made from the optimised field, so a BEV at
        another resolution or threshold reuses the optimisation (mapping.labels.reconstruct).
        """
        skip = {"checkpoint_every", "log_every", "multi_trip", "group_distance", "max_trips", "splits", "engine"}
        out = {k: v for k, v in dataclasses.asdict(self).items() if k not in skip and not k.startswith("bev_")}
        # fields added after caches existed enter the key only when they change something, so those caches stay valid
        for k, unset in _KEYED_WHEN_SET.items():
            if out[k] == unset:
                del out[k]
        return out

    def render_dict(self) -> dict:
        """The bev_* fields: what a BEV render of the optimised field depends on besides the pose."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k.startswith("bev_")}
