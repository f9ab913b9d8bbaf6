"""gsplat's 2DGS CUDA rasteriser as a peer of the warp surfel renderer: build, compare the images, time fwd + bwd.

Needs a CUDA device, nvcc and ninja (the GPU machine has them) and the source archive that
scripts/pack_gsplat.py makes from gsplat's PyPI wheel (`--src`, default .gsplat/). The
archive's host wrappers, pybind module and the four CUDA files of the 2DGS path are built
with torch.utils.cpp_extension.load (gsplat's own flags: -O3, -use_fast_math); the module is
loaded with lazy symbol binding, since the launchers of the CUDA files left out (3DGS,
spherical harmonics, ...) are never called. The build time is printed.

Conventions mapped onto gsplat (rasterization_2dgs without its Python layer, which needs
jaxtyping / rich): the same world_to_cam (OpenCV) and K, quaternions w, x, y, z, the surfel
scales as gsplat's (s_u, s_v, 1) (the 2DGS projection reads only the first two), opacities
as they are, features as colours with the centre depth appended as the last channel (what
gsplat's 2DGS rasteriser reads as depth), no background, the same near / far planes. Both
evaluate alpha = opacity exp(-min(rho3, 2 |d|^2) / 2) at pixel centres j + 0.5 and skip
alpha < 1/255; they differ where gsplat's 3.33-sigma box is smaller than the low-pass
disc of sub-pixel surfels, where alpha > 0.99 (clamped to 0.99 here, 0.999 there: the scenes'
opacities stay below), in fast-math exp, and in what "depth" means (here the ray-plane
intersection's camera z; gsplat's channel is the centre depth), so images are compared on
features and alpha, and a case whose images differ more than --image-tol is reported as
FAIL with no ratio.

Timing: forward + backward of the same random cotangents of the compared outputs, medians of
synchronised calls after warm-up, on the cases of scripts/bench_surfel.py (benchmarks.surfel_scenes).

Usage: PYTHONPATH=. python scripts/bench_gsplat.py --src .gsplat --out bench_gsplat.json
"""

from __future__ import annotations

import argparse
import glob
import os
import sys
import tarfile
from pathlib import Path

import torch

from benchmarks.harness import Stopwatch, device_name, median_time, write_json
from benchmarks.surfel_scenes import FULL, SMALL, perspective_scene
from engine.kernels.surfel_raster import render_surfels

TILE = 16


def build(src: Path, build_dir: Path, jobs: int, verbose: bool):
    """(the compiled module, seconds): the archive's 2DGS subset built with torch's JIT extension loader."""
    from torch.utils.cpp_extension import load

    archive = src / "gsplat_2dgs.tar.xz"
    if not archive.is_file():
        raise FileNotFoundError(f"{archive}: missing (make it with scripts/pack_gsplat.py)")
    tree = build_dir / "src"
    if not (tree / "gsplat").is_dir():
        tree.mkdir(parents=True, exist_ok=True)
        with tarfile.open(archive) as tar:
            tar.extractall(tree, filter="data")
    cuda = tree / "gsplat" / "cuda"
    sources = [str(cuda / "ext.cpp"), *sorted(glob.glob(str(cuda / "csrc" / "*.cpp"))),
               *sorted(glob.glob(str(cuda / "csrc" / "*.cu")))]
    os.environ.setdefault("MAX_JOBS", str(jobs))
    flags = sys.getdlopenflags()
    sys.setdlopenflags(os.RTLD_LAZY | os.RTLD_LOCAL)  # launchers of the CUDA files left out stay unresolved
    try:
        with Stopwatch() as build_clock:
            mod = load(name="gsplat_2dgs_peer", sources=sources,
                       extra_include_paths=[str(cuda / "include"), str(cuda / "csrc" / "third_party" / "glm")],
                       extra_cflags=["-O3", "-Wno-attributes"], extra_cuda_cflags=["-O3", "-use_fast_math"],
                       build_directory=str(build_dir), verbose=verbose)
    finally:
        sys.setdlopenflags(flags)
    return mod, build_clock.seconds


class _Project2DGS(torch.autograd.Function):
    @staticmethod
    def forward(ctx, C, means, quats, scales3, viewmats, Ks, width, height, near, far):
        radii, means2d, depths, ray_t, normals = C.projection_2dgs_fused_fwd(
            means, quats, scales3, viewmats, Ks, width, height, 0.3, near, far, 0.0)
        ctx.save_for_backward(means, quats, scales3, viewmats, Ks, radii, ray_t)
        ctx.C, ctx.size = C, (width, height)
        ctx.mark_non_differentiable(radii)
        return radii, means2d, depths, ray_t, normals

    @staticmethod
    def backward(ctx, _g_radii, g_means2d, g_depths, g_ray_t, g_normals):
        means, quats, scales3, viewmats, Ks, radii, ray_t = ctx.saved_tensors
        v_means, v_quats, v_scales, _ = ctx.C.projection_2dgs_fused_bwd(
            means, quats, scales3, viewmats, Ks, *ctx.size, radii, ray_t, g_means2d.contiguous(),
            g_depths.contiguous(), g_normals.contiguous(), g_ray_t.contiguous(), False)
        return None, v_means, v_quats, v_scales, None, None, None, None, None, None


class _Raster2DGS(torch.autograd.Function):
    @staticmethod
    def forward(ctx, C, means2d, ray_t, colors, opacities, normals, width, height, offsets, flatten_ids):
        densify = torch.zeros_like(means2d)
        colors_out, alphas, r_normals, distort, median, last_ids, median_ids = C.rasterize_to_pixels_2dgs_fwd(
            means2d, ray_t, colors, opacities, normals, None, None, width, height, TILE, offsets, flatten_ids)
        ctx.save_for_backward(means2d, ray_t, colors, opacities, normals, densify, offsets, flatten_ids, colors_out,
                              alphas, last_ids, median_ids)
        ctx.C, ctx.size = C, (width, height)
        return colors_out, alphas.float(), r_normals, distort, median

    @staticmethod
    def backward(ctx, g_colors, g_alphas, g_normals, g_distort, g_median):
        (means2d, ray_t, colors, opacities, normals, densify, offsets, flatten_ids, colors_out, alphas, last_ids,
         median_ids) = ctx.saved_tensors
        _, v_means2d, v_ray_t, v_colors, v_opac, v_normals, _ = ctx.C.rasterize_to_pixels_2dgs_bwd(
            means2d, ray_t, colors, opacities, normals, densify, None, None, *ctx.size, TILE, offsets, flatten_ids,
            colors_out, alphas, last_ids, median_ids, g_colors.contiguous(), g_alphas.contiguous(),
            g_normals.contiguous(), g_distort.contiguous(), g_median.contiguous(), False)
        return None, v_means2d, v_ray_t, v_colors, v_opac, v_normals, None, None, None, None


def gsplat_render(C, means, quats, scales, opacities, features, cams):
    """(features (V, H, W, F), alpha (V, H, W)) from gsplat's 2DGS path; features padded to a compiled width."""
    V, W, H = cams.num_views, cams.width, cams.height
    viewmats = cams.world_to_cam.to(means).contiguous()
    Ks = cams.intrinsics.to(means).contiguous()
    scales3 = torch.cat([scales, torch.ones_like(scales[:, :1])], dim=1)
    radii, means2d, depths, ray_t, normals = _Project2DGS.apply(C, means, quats, scales3, viewmats, Ks, W, H,
                                                                float(cams.near), float(cams.far))
    F = features.shape[1]
    width = next(c for c in (1, 2, 3, 4, 5, 8, 9, 16, 17, 32, 33) if c >= F + 1)  # the instantiated channel counts
    pad = features.new_zeros((features.shape[0], width - 1 - F))
    colors = torch.cat([torch.cat([features, pad], 1)[None].expand(V, -1, -1), depths[..., None]], dim=-1)
    tw, th = -(-W // TILE), -(-H // TILE)
    _, isect_ids, flatten_ids = C.intersect_tile(means2d, radii, depths, None, None, V, TILE, tw, th, True, False)
    offsets = C.intersect_offset(isect_ids, V, tw, th).reshape(V, th, tw)
    opac = opacities[None].expand(V, -1).contiguous()
    out, alphas, *_ = _Raster2DGS.apply(C, means2d, ray_t, colors.contiguous(), opac, normals, W, H, offsets,
                                        flatten_ids)
    return out[..., :F], alphas[..., 0]


def compare(a: torch.Tensor, b: torch.Tensor) -> dict:
    d = (a.double() - b.double()).abs()
    return {"max_abs": float(d.max()), "rel_l2": float(d.norm() / b.double().norm().clamp_min(1e-30)),
            "frac_over_1e-2": float((d > 1e-2).double().mean())}


def case(C, name, params, cams, warmup, reps, image_tol) -> dict:
    dev = params[0].device
    with torch.no_grad():
        mine = render_surfels(*params, cams)
        g_feat, g_alpha = gsplat_render(C, *params, cams)
    img = {"features": compare(g_feat, mine.features), "alpha": compare(g_alpha, mine.alpha)}
    same = all(v["rel_l2"] < image_tol for v in img.values())
    gen = torch.Generator(device="cpu").manual_seed(0)
    cot_f = torch.randn(mine.features.shape, generator=gen).to(dev)
    cot_a = torch.randn(mine.alpha.shape, generator=gen).to(dev)

    def ours():
        ps = [p.detach().requires_grad_(True) for p in params]
        out = render_surfels(*ps, cams)
        torch.autograd.backward([out.features, out.alpha], [cot_f, cot_a])

    def theirs():
        ps = [p.detach().requires_grad_(True) for p in params]
        f, a = gsplat_render(C, *ps, cams)
        torch.autograd.backward([f, a], [cot_f, cot_a])

    t_ours = median_time(ours, dev, warmup, reps)
    t_theirs = median_time(theirs, dev, warmup, reps)
    return {"case": name, "width": cams.width, "height": cams.height, "channels": params[4].shape[1],
            "surfels": params[0].shape[0], "image": img, "same_image": same, "warp_fwd_bwd_ms": 1e3 * t_ours,
            "gsplat_fwd_bwd_ms": 1e3 * t_theirs, "gsplat_over_warp": t_theirs / t_ours if same else None}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--src", default=".gsplat", help="folder with gsplat_2dgs.tar.xz (scripts/pack_gsplat.py)")
    ap.add_argument("--build-dir", default="/tmp/gsplat_2dgs_build")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 8, help="parallel compile jobs (MAX_JOBS)")
    ap.add_argument("--small", action="store_true", help="the small scenes of bench_surfel")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--image-tol", type=float, default=1e-2, help="relative L2 of features and alpha")
    ap.add_argument("--verbose", action="store_true", help="show the compiler's output")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    res = {"device": device_name("cuda") if torch.cuda.is_available() else "cpu", "torch": torch.__version__}
    if not torch.cuda.is_available():
        res["error"] = "no CUDA device: gsplat's rasteriser is CUDA only"
        write_json(args.out, res)
        print(f"gsplat peer: SKIPPED ({res['error']})")
        return 0
    try:
        C, res["build_s"] = build(Path(args.src), Path(args.build_dir), args.jobs, args.verbose)
    except Exception as e:  # noqa: BLE001 (a failed build is reported, not a traceback mid-table)
        res["error"] = f"build failed: {type(e).__name__}: {str(e)[-2000:]}"
        write_json(args.out, res)
        print(f"gsplat peer: FAIL ({res['error']})")
        return 1
    print(f"gsplat 2DGS subset built in {res['build_s']:.1f} s")
    cfg = SMALL if args.small else FULL
    res["cases"] = [case(C, f"persp_c{c}", *perspective_scene(cfg, c, "cuda:0"), args.warmup, args.reps,
                         args.image_tol) for c in (3, 6)]
    write_json(args.out, res)
    print("case | WxH | C | surfels | warp f+b ms | gsplat f+b ms | gsplat / warp | image rel L2 (features, alpha)")
    for r in res["cases"]:
        ratio = f"{r['gsplat_over_warp']:.2f}" if r["same_image"] else "FAIL: images differ"
        print(f"{r['case']} | {r['width']}x{r['height']} | {r['channels']} | {r['surfels']} | "
              f"{r['warp_fwd_bwd_ms']:.3f} | {r['gsplat_fwd_bwd_ms']:.3f} | {ratio} | "
              f"{r['image']['features']['rel_l2']:.2e}, {r['image']['alpha']['rel_l2']:.2e}")
    return 0 if all(r["same_image"] for r in res["cases"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
