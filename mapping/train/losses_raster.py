"""Rendered-mask Dice (MapVR) restricted to observed BEV cells, on top of the soft raster kernel.

Points are the model's normalised BEV coordinates (u, v) in [0, 1]^2 (u along ego x over
the x range, v along ego y, as mapping.conventions.normalize_points). A raster of shape
(H, W) covers the whole BEV range with the BevGrid orientation: row 0 is the front edge
(x max), column 0 the left edge (y max), so row = (1 - u) H and col = (1 - v) W in the
kernel's pixel coordinates (pixel centres at k + 0.5).

Dice follows V-Net / MapVR: 1 - 2 sum(w p t) / (sum(w (p^2 + t^2)) + eps), with w the
observed mask. The target of a prediction is the union (pixelwise max) of the rasters of
every label assigned to it, so a one-to-many match is scored against all its fragments
at once and the unobserved gaps between them cost nothing.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from engine.kernels.soft_raster import soft_raster


def normalized_to_pixels(uv: torch.Tensor, shape: tuple[int, int]) -> torch.Tensor:
    """(..., 2) normalised (u, v) -> (..., 2) continuous (row, col) pixels of an (H, W) BEV raster."""
    if uv.shape[-1] != 2:
        raise ValueError(f"uv must end in 2 coordinates, got shape {tuple(uv.shape)}")
    height, width = shape
    return torch.stack([(1.0 - uv[..., 0]) * height, (1.0 - uv[..., 1]) * width], dim=-1)


def render_elements(
    uv: torch.Tensor,
    is_polygon: torch.Tensor,
    shape: tuple[int, int],
    tau_line: float = 2.0,
    tau_polygon: float = 4.0,
    active: torch.Tensor | None = None,
) -> torch.Tensor:
    """Soft rasters (M, H, W) of M elements (M, L, 2) in normalised coordinates (differentiable);
    elements not `active` (M,) render as zeros."""
    return soft_raster(normalized_to_pixels(uv, shape), is_polygon, shape, tau_line, tau_polygon, active)


def union_rasters(rasters: torch.Tensor, groups: Sequence[Sequence[int]]) -> torch.Tensor:
    """(len(groups), H, W): pixelwise max of rasters[j] over j in each group; zeros for an empty group."""
    if rasters.ndim != 3:
        raise ValueError(f"rasters must be (G, H, W), got {tuple(rasters.shape)}")
    out = rasters.new_zeros((len(groups), *rasters.shape[1:]))
    pairs = [(p, j) for p, group in enumerate(groups) for j in group]
    if not pairs:
        return out
    if not all(0 <= j < rasters.shape[0] for _, j in pairs):  # on the host: no device sync
        raise ValueError(f"groups reference labels outside 0..{rasters.shape[0] - 1}")
    index = torch.tensor(pairs, dtype=torch.long, device=rasters.device)
    src = rasters[index[:, 1]].flatten(1)
    # rasters are >= 0, so including the zero init in the max is exact
    out.view(len(groups), -1).scatter_reduce_(0, index[:, :1].expand_as(src), src, "amax", include_self=True)
    return out


def masked_dice_loss(
    pred: torch.Tensor, target: torch.Tensor, observed: torch.Tensor, eps: float = 1e-4
) -> torch.Tensor:
    """(P,) Dice loss of pred vs target rasters (P, H, W) over observed cells.

    observed: (H, W) or (P, H, W), bool or float weights. A row with nothing observed
    (zero denominator) gets loss 0 and no gradient, so it can be summed safely.
    """
    if pred.shape != target.shape or pred.ndim != 3:
        raise ValueError(f"pred and target must be equal (P, H, W), got {tuple(pred.shape)} and {tuple(target.shape)}")
    if observed.shape not in (pred.shape, pred.shape[1:]):
        raise ValueError(f"observed must be (H, W) or (P, H, W) = {tuple(pred.shape)}, got {tuple(observed.shape)}")
    w = observed.to(pred.dtype).expand_as(pred)
    num = 2.0 * (w * pred * target).flatten(1).sum(-1)
    den = (w * (pred * pred + target * target)).flatten(1).sum(-1)
    return torch.where(den > 0, 1.0 - num / (den + eps), torch.zeros_like(den))


def rendered_dice_loss(
    pred_uv: torch.Tensor,
    label_uv: torch.Tensor,
    label_is_polygon: torch.Tensor,
    groups: Sequence[Sequence[int]],
    observed: torch.Tensor,
    shape: tuple[int, int],
    tau_line: float = 2.0,
    tau_polygon: float = 4.0,
) -> torch.Tensor:
    """(P,) masked Dice of P matched predictions (P, L, 2) against the union of their labels.

    groups[p] lists the labels (rows of label_uv) assigned to prediction p, one for a
    one-to-one match, several for a one-to-many match; all share a class, which also
    decides how the prediction is rendered (filled polygon or polyline).
    """
    if len(groups) != pred_uv.shape[0]:
        raise ValueError(f"groups must have one entry per prediction ({pred_uv.shape[0]}), got {len(groups)}")
    if any(len(g) == 0 for g in groups):
        raise ValueError("every prediction in rendered_dice_loss needs at least one assigned label")
    first = torch.tensor([g[0] for g in groups], dtype=torch.long, device=label_is_polygon.device)
    pred_is_polygon = label_is_polygon[first] if len(groups) else label_is_polygon[:0]
    pred_raster = render_elements(pred_uv, pred_is_polygon, shape, tau_line, tau_polygon)
    with torch.no_grad():
        label_raster = render_elements(label_uv.detach(), label_is_polygon, shape, tau_line, tau_polygon)
        target = union_rasters(label_raster, groups)
    return masked_dice_loss(pred_raster, target, observed)
