"""The glue of one optimisation step as fused warp kernels (engine.recon.optimize, StepEngine.fused).

Two differentiable operations replace a few dozen small torch ops and their backward:

- `step_inputs`: the culled surfels' render inputs and z regularisers in one pass. For entry
  j < count of the index list (padding after it): means = (xy, z), quats, scales =
  exp(log_scales), opacity = sigmoid, features = (sigmoid(rgb), softmax(class)), and the sums
  over entries of the 4-neighbour z smoothness and the LiDAR z term. Padding entries get
  opacity 0 (the renderer culls them) and no gradient. The backward writes each parameter
  gradient of a culled surfel once (its index appears once among the valid entries) and adds
  the z terms' neighbour gradients with atomics (CUDA: in any order, as index_add_).
- `pixel_losses`: per pixel of the loss mask, the L1 of exposure-corrected colour
  exp(a) c + b against the image and the NLL of the segmentation class, with the composite
  divided by alpha where `normalised` (ReconConfig.coverage_normalised); returns the two sums
  over pixels (the caller divides by the mask's pixel count). The mask carries no gradient.

Conventions of engine.recon.model (surfel parameters, classes 0 = MASK) and engine.recon.losses
(LOG_EPS floors). `_step_inputs` and `_pixel_losses` are the pure-torch twins: the former
step's torch ops, which the tests compare against (values and gradients).
"""

# no `from __future__ import annotations`: warp evaluates kernel annotations against closures

import functools
from dataclasses import dataclass

import torch
import warp as wp
from torch.autograd.function import once_differentiable

from engine.kernels.launch import Launcher, desc, desc2d, exec_of, wp_float
from engine.recon import losses as L


@dataclass(frozen=True)
class _Kernels:
    zero: Launcher
    inputs_fwd: Launcher
    inputs_bwd: Launcher
    pixels_fwd: Launcher
    pixels_bwd: Launcher


@functools.cache
def _kernels(F) -> _Kernels:
    vec2 = wp.types.vector(2, F)
    vec3 = wp.types.vector(3, F)
    vec4 = wp.types.vector(4, F)
    module = f"recon_fused_{F.__name__}"
    eps = F(L.LOG_EPS)

    @wp.func
    def sigmoid(x: F) -> F:
        return F(1.0) / (F(1.0) + wp.exp(-x))

    @wp.kernel(enable_backward=False, module=module)
    def zero_grads_kernel(g_z: wp.array(dtype=F), g_quats: wp.array(dtype=vec4), g_log_scales: wp.array(dtype=vec2),
                          g_opacity: wp.array(dtype=F), g_rgb: wp.array2d(dtype=F), g_class: wp.array2d(dtype=F)):
        n = wp.tid()
        g_z[n] = F(0.0)
        g_quats[n] = vec4()
        g_log_scales[n] = vec2()
        g_opacity[n] = F(0.0)
        for c in range(g_rgb.shape[1]):
            g_rgb[n, c] = F(0.0)
        for k in range(g_class.shape[1]):
            g_class[n, k] = F(0.0)

    @wp.func
    def z_terms(z: wp.array(dtype=F), neighbours: wp.array2d(dtype=wp.int64), lidar_z: wp.array(dtype=F),
                lidar_has: wp.array(dtype=F), n: int) -> vec2:
        """(mean squared z step to the existing 4-neighbours, has_lidar (z - lidar z)^2) of surfel n."""
        acc = F(0.0)
        cnt = int(0)
        for k in range(4):
            nb = int(neighbours[n, k])
            if nb >= 0:
                d = z[nb] - z[n]
                acc += d * d
                cnt += 1
        lid = F(0.0)
        if lidar_z.shape[0] > 0:
            d = z[n] - lidar_z[n]
            lid = d * d * lidar_has[n]
        return vec2(acc / F(wp.max(cnt, 1)), lid)

    @wp.kernel(enable_backward=False, module=module)
    def step_inputs_fwd_kernel(
        xy: wp.array(dtype=vec2), z: wp.array(dtype=F), quats: wp.array(dtype=vec4),
        log_scales: wp.array(dtype=vec2), opacity_logits: wp.array(dtype=F), rgb_logits: wp.array2d(dtype=F),
        class_logits: wp.array2d(dtype=F), idx: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32),
        neighbours: wp.array2d(dtype=wp.int64), lidar_z: wp.array(dtype=F), lidar_has: wp.array(dtype=F),
        out_means: wp.array(dtype=vec3), out_quats: wp.array(dtype=vec4), out_scales: wp.array(dtype=vec2),
        out_opacity: wp.array(dtype=F), out_features: wp.array2d(dtype=F), out_z_terms: wp.array(dtype=vec2),
    ):
        j = wp.tid()
        nrgb = rgb_logits.shape[1]
        ncls = class_logits.shape[1]
        if j >= count[0]:  # padding: culled by the renderer (opacity 0), no z terms
            out_means[j] = vec3()
            out_quats[j] = vec4()
            out_scales[j] = vec2()
            out_opacity[j] = F(0.0)
            for c in range(nrgb + ncls):
                out_features[j, c] = F(0.0)
            out_z_terms[j] = vec2()
            return
        n = int(idx[j])
        p = xy[n]
        out_means[j] = vec3(p[0], p[1], z[n])
        out_quats[j] = quats[n]
        ls = log_scales[n]
        out_scales[j] = vec2(wp.exp(ls[0]), wp.exp(ls[1]))
        out_opacity[j] = sigmoid(opacity_logits[n])
        for c in range(nrgb):
            out_features[j, c] = sigmoid(rgb_logits[n, c])
        top = class_logits[n, 0]
        for k in range(1, ncls):
            top = wp.max(top, class_logits[n, k])
        total = F(0.0)
        for k in range(ncls):
            e = wp.exp(class_logits[n, k] - top)
            out_features[j, nrgb + k] = e
            total += e
        for k in range(ncls):
            out_features[j, nrgb + k] = out_features[j, nrgb + k] / total
        out_z_terms[j] = z_terms(z, neighbours, lidar_z, lidar_has, n)

    @wp.kernel(enable_backward=False, module=module)
    def step_inputs_bwd_kernel(
        z: wp.array(dtype=F), idx: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32),
        neighbours: wp.array2d(dtype=wp.int64), lidar_z: wp.array(dtype=F), lidar_has: wp.array(dtype=F),
        out_scales: wp.array(dtype=vec2), out_opacity: wp.array(dtype=F), out_features: wp.array2d(dtype=F),
        g_means: wp.array(dtype=vec3), g_quats_in: wp.array(dtype=vec4), g_scales: wp.array(dtype=vec2),
        g_opacity_in: wp.array(dtype=F), g_features: wp.array2d(dtype=F), g_z_sums: wp.array(dtype=F),
        g_z: wp.array(dtype=F), g_quats: wp.array(dtype=vec4), g_log_scales: wp.array(dtype=vec2),
        g_opacity: wp.array(dtype=F), g_rgb: wp.array2d(dtype=F), g_class: wp.array2d(dtype=F),
    ):
        j = wp.tid()
        if j >= count[0]:
            return
        n = int(idx[j])
        nrgb = g_rgb.shape[1]
        ncls = g_class.shape[1]
        # valid entries hold distinct surfels: these rows are written by this thread only
        g_quats[n] = g_quats_in[j]
        s = out_scales[j]
        gs = g_scales[j]
        g_log_scales[n] = vec2(gs[0] * s[0], gs[1] * s[1])
        o = out_opacity[j]
        g_opacity[n] = g_opacity_in[j] * o * (F(1.0) - o)
        for c in range(nrgb):
            v = out_features[j, c]
            g_rgb[n, c] = g_features[j, c] * v * (F(1.0) - v)
        dot = F(0.0)
        for k in range(ncls):
            dot += g_features[j, nrgb + k] * out_features[j, nrgb + k]
        for k in range(ncls):
            g_class[n, k] = (g_features[j, nrgb + k] - dot) * out_features[j, nrgb + k]
        # z: the render's gradient and the regularisers'; neighbours may be any surfel, so atomics
        g_self = g_means[j][2]
        g_smooth = g_z_sums[0]
        cnt = int(0)
        for k in range(4):
            if int(neighbours[n, k]) >= 0:
                cnt += 1
        if cnt > 0 and g_smooth != F(0.0):
            w0 = F(2.0) * g_smooth / F(cnt)
            for k in range(4):
                nb = int(neighbours[n, k])
                if nb >= 0:
                    w = w0 * (z[nb] - z[n])
                    wp.atomic_add(g_z, nb, w)
                    g_self -= w
        if lidar_z.shape[0] > 0:
            g_self += F(2.0) * (z[n] - lidar_z[n]) * lidar_has[n] * g_z_sums[1]
        wp.atomic_add(g_z, n, g_self)

    @wp.func
    def pixel_alpha(alpha: F, normalised: int) -> F:
        if normalised != 0:
            return wp.max(alpha, eps)
        return F(1.0)

    @wp.kernel(enable_backward=False, module=module)
    def pixel_losses_fwd_kernel(
        feat: wp.array2d(dtype=F), alpha: wp.array(dtype=F), mask: wp.array(dtype=F), image: wp.array2d(dtype=wp.uint8),
        seg: wp.array(dtype=wp.uint8), exposure_a: wp.array(dtype=F), exposure_b: wp.array(dtype=F), normalised: int,
        out: wp.array(dtype=vec2),
    ):
        p = wp.tid()
        m = mask[p]
        if m == F(0.0):
            out[p] = vec2()
            return
        ac = pixel_alpha(alpha[p], normalised)
        l1 = F(0.0)
        for c in range(3):
            r = feat[p, c] / ac * wp.exp(exposure_a[c]) + exposure_b[c]
            l1 += wp.abs(r - F(image[p, c]) / F(255.0))
        q = feat[p, 3 + int(seg[p])] / ac
        out[p] = vec2(l1 * m, -wp.log(wp.max(q, eps)) * m)

    @wp.kernel(enable_backward=False, module=module)
    def pixel_losses_bwd_kernel(
        feat: wp.array2d(dtype=F), alpha: wp.array(dtype=F), mask: wp.array(dtype=F), image: wp.array2d(dtype=wp.uint8),
        seg: wp.array(dtype=wp.uint8), exposure_a: wp.array(dtype=F), exposure_b: wp.array(dtype=F), normalised: int,
        g_sums: wp.array(dtype=F), g_feat: wp.array2d(dtype=F), g_alpha: wp.array(dtype=F),
        g_exposure: wp.array2d(dtype=F),
    ):
        p = wp.tid()
        C = feat.shape[1]
        for k in range(C):
            g_feat[p, k] = F(0.0)
        g_alpha[p] = F(0.0)
        for k in range(6):
            g_exposure[p, k] = F(0.0)
        m = mask[p]
        if m == F(0.0):
            return
        a_raw = alpha[p]
        ac = pixel_alpha(a_raw, normalised)
        g1 = g_sums[0] * m
        dsum = F(0.0)  # sum_k dL/df_k feat_k: the alpha gradient through f = feat / alpha
        for c in range(3):
            ea = wp.exp(exposure_a[c])
            f = feat[p, c] / ac
            d = f * ea + exposure_b[c] - F(image[p, c]) / F(255.0)
            sgn = F(0.0)
            if d > F(0.0):
                sgn = F(1.0)
            elif d < F(0.0):
                sgn = F(-1.0)
            gr = g1 * sgn
            gf = gr * ea
            g_feat[p, c] = gf / ac
            dsum += gf * feat[p, c]
            g_exposure[p, c] = gr * f * ea
            g_exposure[p, 3 + c] = gr
        k = 3 + int(seg[p])
        q = feat[p, k] / ac
        if q >= eps:
            gq = -g_sums[1] * m / q
            g_feat[p, k] = gq / ac
            dsum += gq * feat[p, k]
        if normalised != 0 and a_raw >= eps:
            g_alpha[p] = -dsum / (ac * ac)

    return _Kernels(Launcher(zero_grads_kernel), Launcher(step_inputs_fwd_kernel), Launcher(step_inputs_bwd_kernel),
                    Launcher(pixel_losses_fwd_kernel), Launcher(pixel_losses_bwd_kernel))


def _lidar_arrays(lidar_z, lidar_has, like):
    if lidar_z is None:
        empty = like.new_empty(0)
        return empty, empty
    return lidar_z, lidar_has


class _StepInputs(torch.autograd.Function):
    @staticmethod
    def forward(ctx, z, quats, log_scales, opacity_logits, rgb_logits, class_logits, xy, idx, count, neighbours,
                lidar_z, lidar_has):
        M, nrgb, ncls = idx.shape[0], rgb_logits.shape[1], class_logits.shape[1]
        opts = dict(dtype=z.dtype, device=z.device)
        means, q, scales = torch.empty((M, 3), **opts), torch.empty((M, 4), **opts), torch.empty((M, 2), **opts)
        opac, feats = torch.empty(M, **opts), torch.empty((M, nrgb + ncls), **opts)
        terms = torch.empty((M, 2), **opts)
        lz, lh = _lidar_arrays(lidar_z, lidar_has, z)
        if M:
            _kernels(wp_float(z.dtype)).inputs_fwd(M, [
                desc(xy, 2), desc(z), desc(quats, 4), desc(log_scales, 2), desc(opacity_logits), desc2d(rgb_logits),
                desc2d(class_logits), desc(idx), desc(count), desc2d(neighbours), desc(lz), desc(lh), desc(means, 3),
                desc(q, 4), desc(scales, 2), desc(opac), desc2d(feats), desc(terms, 2)], *exec_of(z))
        ctx.save_for_backward(z, idx, count, neighbours, lz, lh, scales, opac, feats)
        ctx.shapes = (quats.shape, log_scales.shape, rgb_logits.shape, class_logits.shape)
        return means, q, scales, opac, feats, terms.sum(0)

    @staticmethod
    @once_differentiable
    def backward(ctx, g_means, g_quats, g_scales, g_opac, g_feats, g_terms):
        z, idx, count, neighbours, lz, lh, scales, opac, feats = ctx.saved_tensors
        M = idx.shape[0]
        g_z, g_o = z.new_empty(z.shape), z.new_empty(z.shape)
        g_q, g_ls, g_rgb, g_cls = (z.new_empty(shape) for shape in ctx.shapes)
        fill = lambda g, shape: g.contiguous() if g is not None else z.new_zeros(shape)  # noqa: E731
        ins = [fill(g_means, (M, 3)), fill(g_quats, (M, 4)), fill(g_scales, (M, 2)), fill(g_opac, (M,)),
               fill(g_feats, feats.shape), fill(g_terms, (2,))]
        k = _kernels(wp_float(z.dtype))
        ex = exec_of(z)
        if z.shape[0]:
            k.zero(z.shape[0], [desc(g_z), desc(g_q, 4), desc(g_ls, 2), desc(g_o), desc2d(g_rgb), desc2d(g_cls)], *ex)
        if M:
            k.inputs_bwd(M, [
                desc(z), desc(idx), desc(count), desc2d(neighbours), desc(lz), desc(lh), desc(scales, 2), desc(opac),
                desc2d(feats), desc(ins[0], 3), desc(ins[1], 4), desc(ins[2], 2), desc(ins[3]), desc2d(ins[4]),
                desc(ins[5]), desc(g_z), desc(g_q, 4), desc(g_ls, 2), desc(g_o), desc2d(g_rgb), desc2d(g_cls)], *ex)
        return g_z, g_q, g_ls, g_o, g_rgb, g_cls, None, None, None, None, None, None


def step_inputs(z, quats, log_scales, opacity_logits, rgb_logits, class_logits, xy, idx, count, neighbours,
                lidar_z=None, lidar_has=None):
    """Render inputs of the culled surfels and their z regularisers (the module docstring).

    Surfel parameters of N surfels (one float dtype and device): z (N,), quats (N, 4),
    log_scales (N, 2), opacity_logits (N,), rgb_logits (N, 3), class_logits (N, K), xy (N, 2)
    (no gradient). idx (M,) int32 surfel indices, count (1,) int32: entries >= count are
    padding. neighbours (N, 4) int64 (-1: none); lidar_z, lidar_has (N,) or None.
    Returns (means (M, 3), quats (M, 4), scales (M, 2), opacities (M,), features (M, 3 + K),
    z_sums (2,) = [smoothness sum, LiDAR sum]), differentiable in the six parameters.
    """
    params = (z, quats, log_scales, opacity_logits, rgb_logits, class_logits, xy)
    for name, t in zip(("z", "quats", "log_scales", "opacity_logits", "rgb_logits", "class_logits", "xy"), params):
        if t.dtype != z.dtype or t.device != z.device:
            raise TypeError(f"{name} must be {z.dtype} on {z.device}, got {t.dtype} on {t.device}")
    if idx.dtype != torch.int32 or count.dtype != torch.int32 or count.shape != (1,):
        raise TypeError(f"idx must be int32 (M,) and count int32 (1,), got {idx.dtype} / {count.dtype} {count.shape}")
    if neighbours.dtype != torch.int64 or neighbours.shape != (z.shape[0], 4):
        raise TypeError(f"neighbours must be int64 ({z.shape[0]}, 4), got {neighbours.dtype} {tuple(neighbours.shape)}")
    if (lidar_z is None) != (lidar_has is None):
        raise ValueError("lidar_z and lidar_has come together")
    return _StepInputs.apply(*(t.contiguous() for t in params[:6]), xy.contiguous(), idx.contiguous(), count,
                             neighbours.contiguous(), lidar_z, lidar_has)


def _step_inputs(z, quats, log_scales, opacity_logits, rgb_logits, class_logits, xy, idx, count, neighbours,
                 lidar_z=None, lidar_has=None):
    """Twin of `step_inputs`: the former step's torch ops (SurfelModel.render_inputs, losses.z_*)."""
    idx = idx.long()
    valid = torch.arange(idx.shape[0], device=idx.device) < count.to(idx.device)
    means = torch.cat([xy[idx], z[idx][:, None]], dim=1) * valid[:, None]
    feats = torch.cat([torch.sigmoid(rgb_logits[idx]), torch.softmax(class_logits[idx], dim=1)], dim=1)
    out = (means, quats[idx] * valid[:, None], torch.exp(log_scales[idx]) * valid[:, None],
           torch.sigmoid(opacity_logits[idx]) * valid, feats * valid[:, None])
    smooth = L.z_smoothness(z, neighbours, idx, valid)
    lidar = L.z_lidar(z, lidar_z, lidar_has, idx, valid) if lidar_z is not None else smooth.new_zeros(())
    return (*out, torch.stack([smooth, lidar]))


class _PixelLosses(torch.autograd.Function):
    @staticmethod
    def forward(ctx, feat, alpha, exposure_a, exposure_b, mask, image, seg, normalised):
        P, C = alpha.numel(), feat.shape[-1]
        f2, a1, m1 = feat.reshape(P, C), alpha.reshape(P), mask.reshape(P)
        img, s1 = image.reshape(P, 3), seg.reshape(P)
        parts = feat.new_empty((P, 2))
        if P:
            _kernels(wp_float(feat.dtype)).pixels_fwd(P, [
                desc2d(f2), desc(a1), desc(m1), desc2d(img), desc(s1), desc(exposure_a), desc(exposure_b),
                int(normalised), desc(parts, 2)], *exec_of(feat))
        ctx.save_for_backward(f2, a1, m1, img, s1, exposure_a, exposure_b)
        ctx.normalised, ctx.shapes = normalised, (feat.shape, alpha.shape)
        return parts.sum(0)

    @staticmethod
    @once_differentiable
    def backward(ctx, g_sums):
        g_sums = g_sums.contiguous()
        f2, a1, m1, img, s1, exposure_a, exposure_b = ctx.saved_tensors
        P = a1.shape[0]
        g_feat, g_alpha, g_exp = torch.empty_like(f2), torch.empty_like(a1), f2.new_empty((P, 6))
        if P:
            _kernels(wp_float(f2.dtype)).pixels_bwd(P, [
                desc2d(f2), desc(a1), desc(m1), desc2d(img), desc(s1), desc(exposure_a), desc(exposure_b),
                int(ctx.normalised), desc(g_sums), desc2d(g_feat), desc(g_alpha), desc2d(g_exp)], *exec_of(f2))
        g_ab = g_exp.sum(0)
        return (g_feat.view(ctx.shapes[0]), g_alpha.view(ctx.shapes[1]), g_ab[:3], g_ab[3:], None, None, None, None)


def _check_pixels(feat, alpha, exposure_a, exposure_b, mask, image, seg) -> None:
    H, W = alpha.shape
    if feat.shape[:2] != (H, W) or feat.shape[2] < 4:
        raise ValueError(f"feat must be ({H}, {W}, 3 + K), got {tuple(feat.shape)}")
    if mask.shape != (H, W) or seg.shape != (H, W) or image.shape != (H, W, 3):
        raise ValueError(f"mask, seg (H, W) and image (H, W, 3) must match alpha {(H, W)}, got "
                         f"{tuple(mask.shape)}, {tuple(seg.shape)}, {tuple(image.shape)}")
    if image.dtype != torch.uint8 or seg.dtype != torch.uint8:
        raise TypeError(f"image and seg must be uint8, got {image.dtype} / {seg.dtype}")
    for name, t in (("alpha", alpha), ("exposure_a", exposure_a), ("exposure_b", exposure_b), ("mask", mask)):
        if t.dtype != feat.dtype:
            raise TypeError(f"{name} must have feat's dtype {feat.dtype}, got {t.dtype}")
    if exposure_a.shape != (3,) or exposure_b.shape != (3,):
        raise ValueError(f"exposure_a, exposure_b must be (3,), got {tuple(exposure_a.shape)} / "
                         f"{tuple(exposure_b.shape)}")


def pixel_losses(feat, alpha, exposure_a, exposure_b, mask, image, seg, normalised: bool) -> torch.Tensor:
    """(2,) [sum over mask pixels and channels of |exp(a) c + b - image / 255|, sum of -log p[seg]].

    feat (H, W, 3 + K) composited colour then class probabilities, alpha (H, W), exposure_a / exposure_b (3,)
    the view's exposure (engine.recon.model.Exposure), mask (H, W) {0, 1} (no gradient), image (H, W, 3) and
    seg (H, W) uint8.
    Differentiable in feat, alpha, exposure_a and exposure_b. Class ids index the K probabilities; a
    segmentation class >= K is out of range (the caller's views use the model's classes).
    """
    _check_pixels(feat, alpha, exposure_a, exposure_b, mask, image, seg)
    return _PixelLosses.apply(feat.contiguous(), alpha.contiguous(), exposure_a.contiguous(), exposure_b.contiguous(),
                              mask.contiguous(), image.contiguous(), seg.contiguous(), bool(normalised))


def _pixel_losses(feat, alpha, exposure_a, exposure_b, mask, image, seg, normalised: bool) -> torch.Tensor:
    """Twin of `pixel_losses`: the former step's torch ops (losses.masked_l1 / semantic_nll before the means)."""
    if normalised:
        feat = feat / alpha.clamp_min(L.LOG_EPS)[..., None]
    rgb = feat[..., :3] * torch.exp(exposure_a) + exposure_b
    l1 = ((rgb - image.to(feat.dtype) / 255.0).abs().sum(-1) * mask).sum()
    p = feat[..., 3:].gather(-1, seg.long()[..., None]).squeeze(-1)
    nll = (-torch.log(p.clamp_min(L.LOG_EPS)) * mask).sum()
    return torch.stack([l1, nll])
