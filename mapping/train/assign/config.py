"""Schemas of the Hydra group `assign`: the assignment program and its matching costs."""

from __future__ import annotations

from dataclasses import dataclass, field

from mapping.conventions import DICE_COST_SHAPE

SOLVERS = ("auto", "batched", "host")


def _tuple(obj: object, name: str) -> None:
    value = getattr(obj, name)
    if isinstance(value, list):
        object.__setattr__(obj, name, tuple(value))


@dataclass
class CostConfig:
    """Weights and raster settings of c_o2o (REFERENCE: focal 2, point L1 1, Dice 10 on 64 x 128)."""

    cls_weight: float = 2.0
    pts_weight: float = 1.0
    dice_weight: float = 10.0
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    dice_shape: tuple[int, int] = DICE_COST_SHAPE  # (rows along x, cols along y)
    tau_line: float = 2.0  # squared pixels of dice_shape
    tau_polygon: float = 4.0

    def __post_init__(self) -> None:
        _tuple(self, "dice_shape")
        if len(self.dice_shape) != 2 or min(self.dice_shape) < 1:
            raise ValueError(f"cost.dice_shape must be (H, W) >= 1, got {self.dice_shape}")
        for name in ("cls_weight", "pts_weight", "dice_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"cost.{name} must be >= 0, got {getattr(self, name)}")
        if not (self.tau_line > 0 and self.tau_polygon > 0):
            raise ValueError(f"cost.tau_line / tau_polygon must be > 0, got {self.tau_line}, {self.tau_polygon}")


@dataclass
class AssignConfig:
    """Schema of the Hydra group `assign`."""

    mask_aware: bool = True  # False: plain one-to-one Hungarian on c_o2o
    cost: CostConfig = field(default_factory=CostConfig)
    cost_scale: float = 1e4  # integer cost units per unit of cost
    max_subset_size: int = 4  # predictions with more subsegments take no one-to-many match
    candidates_per_subsegment: int = 3  # nearest labels per subsegment; 0: every label of the class
    max_label_distance_m: float = 5.0  # overlap_distance bound; .inf: no spatial bound
    cap_o2o_of_splittable: bool = True  # paper: x_i + y_i <= 1 for every prediction
    use_relaxation_bound: bool = True  # step 3 (exact); False: the whole program goes to CP-SAT
    enumeration_limit: int = 64  # step 4 by exact search up to this many Hungarian completions; 0: always CP-SAT
    deterministic_time_limit: float = 1.0  # CP-SAT deterministic seconds (reproducible)
    # wall-clock limit of one solve (assign: one problem; assign_batch / an assigner: a training step's programs,
    # after their costs), from its start to its return, CP-SAT and the host fallback included; a problem not
    # solved by then keeps the best solution known
    time_limit_s: float = 2.0
    num_threads: int = 4  # samples solved concurrently by assign_batch
    # batched: every (sample, layer) problem of a step at once, on the predictions' device (assign.batched);
    # host: one problem after another on the host (assign.hybrid), the reference path; auto: batched on
    # CUDA, and on a CPU for the plain assignment, host for the mask-aware one there (faster on a CPU)
    solver: str = "auto"
    batched_subsets: int = 8  # batched: combinations of up to this many subsets that can beat the bound (2^n - 1)
    # processes for the problems the batched solver leaves to the host path (exact search, CP-SAT); 0: this one
    workers: int = 2
    # a prediction with one observed piece may take a label touching the observed border through that piece
    # as a one-to-many match (the paper's |S| = |J| = 1; no point L1): mapping.train.assign.masked_o2o. False:
    # the former program, where such a prediction is matched whole and its point L1 shrinks it onto the piece
    single_piece_o2m: bool = True

    def __post_init__(self) -> None:
        if not self.cost_scale > 0:
            raise ValueError(f"assign.cost_scale must be > 0, got {self.cost_scale}")
        if self.max_subset_size < 2 and self.mask_aware:
            raise ValueError(f"assign.max_subset_size must be >= 2, got {self.max_subset_size}")
        if self.candidates_per_subsegment < 0:
            raise ValueError(f"assign.candidates_per_subsegment must be >= 0, got {self.candidates_per_subsegment}")
        if not self.max_label_distance_m > 0:
            raise ValueError(f"assign.max_label_distance_m must be > 0, got {self.max_label_distance_m}")
        if not (self.deterministic_time_limit > 0 and self.time_limit_s > 0):
            raise ValueError("assign.deterministic_time_limit and assign.time_limit_s must be > 0")
        if self.enumeration_limit < 0:
            raise ValueError(f"assign.enumeration_limit must be >= 0, got {self.enumeration_limit}")
        if self.num_threads < 1:
            raise ValueError(f"assign.num_threads must be >= 1, got {self.num_threads}")
        if self.solver not in SOLVERS:
            raise ValueError(f"assign.solver must be one of {SOLVERS}, got {self.solver!r}")
        if not 0 <= self.batched_subsets <= 10:
            raise ValueError(f"assign.batched_subsets must be in 0..10, got {self.batched_subsets}")
        if self.workers < 0:
            raise ValueError(f"assign.workers must be >= 0, got {self.workers}")
