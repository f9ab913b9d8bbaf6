"""Assignment of predictions to (pseudo-)labels for every decoder layer and sample.

Rooms, in the order a training step uses them:
- config: the `assign` group's schema (AssignConfig, with the matching costs' CostConfig);
- costs: matching costs of predictions and their observed subsegments against the labels,
  batched on the predictions' device;
- problem: AssignmentProblem, the host-side record of one (sample, layer) program;
- program: the integer program (candidate subsets, Hungarian, relaxation bound, exact
  search, CP-SAT); hybrid: `assign` / `assign_batch` solving AssignmentProblems with it;
- matching: the assigners the trainer calls (plain Hungarian, mask-aware hybrid).
"""

from mapping.train.assign.config import AssignConfig, CostConfig
from mapping.train.assign.hybrid import AssignmentResult, SolveStatus, assign, assign_batch, candidate_subsets
from mapping.train.assign.problem import AssignmentProblem

__all__ = [
    "AssignConfig",
    "AssignmentProblem",
    "AssignmentResult",
    "CostConfig",
    "SolveStatus",
    "assign",
    "assign_batch",
    "candidate_subsets",
]
