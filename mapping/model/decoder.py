"""MapTRv2-style map decoder over BEV features.

Queries are hierarchical: query q, point l = instance embedding q + point embedding l
(Q x L queries; the first half of each embedding is the positional part, the second
the content). Each layer runs
  inter-instance self-attention (points of the same index across the Q instances),
  intra-instance self-attention (the L points of one instance),
  point-sampling cross-attention to the BEV features around each query's reference point,
  FFN,
with post-norm after each (MapTRv2's DecoupledDetrTransformerDecoderLayer). With
decoupled_attention off, one self-attention over all Q x L queries replaces the first
two (MapTR v1).

Points are normalised BEV coordinates (u, v) = normalize_points(x, y): u along ego x,
v along ego y, in [0, 1]. On the BEV raster (row 0 at x_max, column 0 at y_max) the
point (u, v) sits at row (1 - u) H, column (1 - v) W, i.e. at grid_sample coordinates
(1 - 2v, 1 - 2u) with align_corners=False.

The cross-attention is deformable attention (one level) written with grid_sample:
per head it samples `sampling_points` bilinear values at reference + learned offsets
(offsets in BEV cells) and mixes them with softmax weights predicted from the query.
Reference points are refined per layer: the point branch of layer k adds its output to
inverse_sigmoid(reference_k); the sigmoid of the sum is layer k's prediction and,
detached, the next layer's reference.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from mapping.model.config import DecoderConfig
from mapping.model.heads import class_branch, inverse_sigmoid, point_branch


def points_to_grid(points: torch.Tensor) -> torch.Tensor:
    """Normalised BEV points (..., 2) as (u, v) -> grid_sample coordinates (..., 2) on the BEV raster."""
    u, v = points.unbind(-1)
    return torch.stack([1.0 - 2.0 * v, 1.0 - 2.0 * u], dim=-1)


class PointSamplingAttention(nn.Module):
    """Single-level deformable attention over a BEV map, in pure torch (grid_sample)."""

    def __init__(self, embed_dims: int, heads: int, points: int, dropout: float):
        super().__init__()
        self.heads, self.points = heads, points
        self.value_proj = nn.Linear(embed_dims, embed_dims)
        self.sampling_offsets = nn.Linear(embed_dims, heads * points * 2)
        self.attention_weights = nn.Linear(embed_dims, heads * points)
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self.dropout = nn.Dropout(dropout)
        self._cell_sizes: dict[tuple, torch.Tensor] = {}
        self._init_weights()

    def _init_weights(self) -> None:
        # Deformable DETR's init: head h starts sampling along direction 2 pi h / heads, point p at p + 1 cells.
        nn.init.zeros_(self.sampling_offsets.weight)
        theta = torch.arange(self.heads, dtype=torch.float32) * (2.0 * math.pi / self.heads)
        dirs = torch.stack([theta.cos(), theta.sin()], -1)
        dirs = dirs / dirs.abs().max(-1, keepdim=True).values
        bias = dirs[:, None, :] * torch.arange(1, self.points + 1, dtype=torch.float32)[None, :, None]
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(bias.flatten())
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        for lin in (self.value_proj, self.output_proj):
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)

    def _cell_size(self, like: torch.Tensor, hb: int, wb: int) -> torch.Tensor:
        """(1 / H, 1 / W) on like's device, made once per BEV shape: a new tensor per call would be a
        host-to-device copy, which waits for the device (and cannot be captured in a CUDA graph). Made
        outside inference mode: an inference tensor cached by an inference forward breaks later training."""
        key = (like.device, like.dtype, hb, wb)
        if key not in self._cell_sizes:
            with torch.inference_mode(False):
                self._cell_sizes[key] = torch.tensor([1.0 / hb, 1.0 / wb], dtype=like.dtype, device=like.device)
        return self._cell_sizes[key]

    def forward(self, query: torch.Tensor, query_pos: torch.Tensor, reference: torch.Tensor, bev: torch.Tensor):
        """query, query_pos (B, M, C); reference (B, M, 2) as (u, v); bev (B, C, H, W) -> (B, M, C), residual added."""
        b, m, c = query.shape
        hb, wb = bev.shape[-2:]
        nh, npts = self.heads, self.points
        value = self.value_proj(bev.flatten(2).transpose(1, 2))  # (B, H W, C)
        value = value.transpose(1, 2).reshape(b * nh, c // nh, hb, wb)
        q = query + query_pos
        offsets = self.sampling_offsets(q).view(b, m, nh, npts, 2)
        # Offsets are in BEV cells along (x, y); u spans H rows and v spans W columns.
        loc = reference[:, :, None, None, :] + offsets * self._cell_size(offsets, hb, wb)  # (B, M, heads, P, 2) (u, v)
        grid = points_to_grid(loc).permute(0, 2, 1, 3, 4).reshape(b * nh, m, npts, 2)
        sampled = F.grid_sample(value, grid.to(value.dtype), mode="bilinear", padding_mode="zeros", align_corners=False)
        weights = self.attention_weights(q).view(b, m, nh, npts).softmax(-1)
        weights = weights.permute(0, 2, 1, 3).reshape(b * nh, 1, m, npts)
        out = (sampled * weights.to(sampled.dtype)).sum(-1)  # (B heads, C / heads, M)
        out = out.view(b, c, m).transpose(1, 2)
        return query + self.dropout(self.output_proj(out))


def self_attention(mha: nn.MultiheadAttention, qk: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
    """mha(qk, qk, value)[0] (batch first, no mask) in fewer launches: query and key share their input, so
    their projections are one matmul, then scaled_dot_product_attention (dropout on the attention weights
    while training, as nn.MultiheadAttention). The module's parameters are used as they are, so
    checkpoints are unchanged. The decoder runs this 2 x layers times per forward: at the R50 preset's
    small tensors each launch saved is time saved."""
    n, s, c = qk.shape
    heads = mha.num_heads
    w, b = mha.in_proj_weight, mha.in_proj_bias
    q, k = F.linear(qk, w[: 2 * c], b[: 2 * c]).view(n, s, 2, heads, c // heads).permute(2, 0, 3, 1, 4)
    v = F.linear(value, w[2 * c :], b[2 * c :]).view(n, s, heads, c // heads).transpose(1, 2)
    out = F.scaled_dot_product_attention(q, k, v, dropout_p=mha.dropout if mha.training else 0.0)
    return mha.out_proj(out.transpose(1, 2).reshape(n, s, c))


class DecoderLayer(nn.Module):
    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        c = cfg.embed_dims
        self.decoupled = cfg.decoupled_attention
        n_self = 2 if self.decoupled else 1
        self.self_attn = nn.ModuleList(
            nn.MultiheadAttention(c, cfg.heads, dropout=cfg.dropout, batch_first=True) for _ in range(n_self)
        )
        self.cross_attn = PointSamplingAttention(c, cfg.heads, cfg.sampling_points, cfg.dropout)
        self.ffn = nn.Sequential(
            nn.Linear(c, cfg.ffn_dims), nn.ReLU(inplace=True), nn.Dropout(cfg.dropout), nn.Linear(cfg.ffn_dims, c)
        )
        self.norms = nn.ModuleList(nn.LayerNorm(c) for _ in range(n_self + 2))
        self.dropout = nn.Dropout(cfg.dropout)

    def _self(self, k: int, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        return self.norms[k](x + self.dropout(self_attention(self.self_attn[k], x + pos, x)))

    def forward(self, x: torch.Tensor, pos: torch.Tensor, reference: torch.Tensor, bev: torch.Tensor) -> torch.Tensor:
        """x, pos (B, Q, L, C); reference (B, Q, L, 2) -> (B, Q, L, C)."""
        b, nq, nl, c = x.shape
        if self.decoupled:
            # Inter-instance: sequences over Q, one per (batch, point index).
            t = lambda y: y.transpose(1, 2).reshape(b * nl, nq, c)  # noqa: E731
            x = self._self(0, t(x), t(pos)).view(b, nl, nq, c).transpose(1, 2)
            # Intra-instance: sequences over L, one per (batch, instance).
            x = self._self(1, x.reshape(b * nq, nl, c), pos.reshape(b * nq, nl, c)).view(b, nq, nl, c)
        else:
            x = self._self(0, x.reshape(b, nq * nl, c), pos.reshape(b, nq * nl, c)).view(b, nq, nl, c)
        k = len(self.self_attn)
        flat = lambda y: y.reshape(b, nq * nl, -1)  # noqa: E731
        x = self.norms[k](self.cross_attn(flat(x), flat(pos), flat(reference), bev)).view(b, nq, nl, c)
        return self.norms[k + 1](x + self.dropout(self.ffn(x)))


class MapDecoder(nn.Module):
    """BEV features (B, C, H, W) -> class logits (layers, B, Q, K), points (layers, B, Q, L, 2)."""

    def __init__(self, cfg: DecoderConfig, num_classes: int):
        super().__init__()
        c = cfg.embed_dims
        self.cfg = cfg
        self.instance_embedding = nn.Embedding(cfg.num_queries, 2 * c)
        self.point_embedding = nn.Embedding(cfg.num_points, 2 * c)
        self.reference_points = nn.Linear(c, 2)
        nn.init.xavier_uniform_(self.reference_points.weight)
        nn.init.zeros_(self.reference_points.bias)
        self.layers = nn.ModuleList(DecoderLayer(cfg) for _ in range(cfg.layers))
        self.cls_branches = nn.ModuleList(class_branch(c, num_classes) for _ in range(cfg.layers))
        self.reg_branches = nn.ModuleList(point_branch(c) for _ in range(cfg.layers))

    def forward(self, bev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, c = bev.shape[:2]
        if c != self.cfg.embed_dims:
            raise ValueError(f"MapDecoder: BEV features have {c} channels, decoder.embed_dims is {self.cfg.embed_dims}")
        emb = self.instance_embedding.weight[:, None, :] + self.point_embedding.weight[None, :, :]  # (Q, L, 2C)
        pos, x = emb.split(c, dim=-1)
        pos, x = pos.expand(b, -1, -1, -1), x.expand(b, -1, -1, -1)
        reference = self.reference_points(pos).sigmoid()
        logits, points = [], []
        for layer, cls_branch, reg_branch in zip(self.layers, self.cls_branches, self.reg_branches):
            x = layer(x, pos, reference, bev)
            # Refinement in float32: half precision would quantise points to ~3 cm over 60 m.
            new = (reg_branch(x).float() + inverse_sigmoid(reference.float())).sigmoid()
            logits.append(cls_branch(x.mean(dim=2)).float())  # instance score from the mean of its point queries
            points.append(new)
            reference = new.detach()
        return torch.stack(logits), torch.stack(points)
