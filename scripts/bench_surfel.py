"""Benchmark of the warp surfel splatting engine against its pure-torch twin.

Cases (sizes of the reference implementation; `--small` shrinks every one for a quick CPU run):
- persp_c3 / persp_c6: one 800 x 225 pinhole view (fx = fy = 633, the upper half of an
  800 x 450 nuScenes-like image cropped away, camera 1.5 m above the road looking ahead)
  of ~1.8 M surfels: a 0.05 m road meshgrid patch in front of the camera (~20 k visible)
  plus surfels behind the camera, beyond the far plane and beside the view (culled).
- bev_c6: the 1360 x 760 orthographic BEV at 0.05 m/px (60 x 30 m plus 80 px per side)
  of a 14 m wide, 320 m long road band at 0.05 m (1.8 M surfels, ~380 k inside the view).

For each case: warp forward, warp forward + backward (random cotangents of features, depth
and alpha fed to torch.autograd.backward; "f+b+loss" also builds the linear loss
sum(output * cotangent) and back-propagates it, ~20 more small torch ops), the same for the twin (`_render_surfels` with pixel blocks that only see
overlapping surfels: a dense pixels x surfels evaluation in torch, not a tuned renderer),
the warp stage breakdown (binning incl. its one host read of the key count, raster
forward, raster backward, projection backward; each timed alone, so each includes its
launch overhead) and the achieved bandwidth of a minimum-traffic model
(surfel parameters read once, features of visible surfels, outputs written; backward:
output gradients read, parameter gradients written) against a measured device-to-device
copy. The BEV twin's forward + backward runs on a band of rows (`--bev-ref-rows`) and is
scaled by the pixel ratio (its autograd graph of the full view does not fit in memory).
On CUDA the script first checks the kernels against the twin (random scenes, float32 and
float64, both cameras, values and gradients) and exits with status 1 after the table if
that check failed.

Usage: PYTHONPATH=. python scripts/bench_surfel.py --device cuda --out bench_surfel_cuda.json
       PYTHONPATH=. python scripts/bench_surfel.py --device cpu --small --out bench_surfel_cpu.json
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from benchmarks.harness import device_name, median_time, sync
from benchmarks.surfel_scenes import (
    FULL, SMALL, _cotangents, bev_scene, crop_rows, fwd_bwd, fwd_loss_bwd, perspective_scene,
)  # fmt: skip
from engine.kernels.surfel_api import check_surfels, make_views
from engine.kernels.surfel_binning import bin_splats
from engine.kernels.surfel_raster import (
    OrthoCameras,
    PerspectiveCameras,
    project_splats_bwd,
    rasterize_splats_bwd,
    rasterize_splats_fwd,
    render_splats_fwd,
    render_surfels,
)
from engine.kernels.surfel_twin import _render_surfels
from mapping.conventions import BevGrid

def copy_bandwidth(device: str, mbytes: int) -> float:
    """GB/s of a device-to-device copy (read + write counted)."""
    x = torch.empty(mbytes * 2**20 // 4, dtype=torch.float32, device=device).uniform_()
    y = torch.empty_like(x)
    t = median_time(lambda: y.copy_(x), device, 3, 10)
    return 2 * x.numel() * 4 / t / 1e9


def stage_times(params, cams, device, warmup, reps):
    means, quats, scales, opac, feats = params
    check_surfels(*params)
    views = make_views(cams, means.dtype, means.device)
    binning, fwd = render_splats_fwd(means, quats, scales, opac, feats, views, need_grad=True)
    feat, depth, alpha, T, last, _ = fwd
    g = [torch.randn_like(t) for t in (feat, depth, alpha)]
    grad_slot = rasterize_splats_bwd(feats, views, binning, depth, alpha, T, last, *g)
    stats = {
        "visible": int((binning.counts > 0).sum()),
        "tile_keys": binning.num_keys,
        "key_capacity": binning.capacity,
        "tiles_per_view": views.tiles_per_view,
        "mean_list_length": float(binning.num_keys / max(1, views.num_views * views.tiles_per_view)),
    }

    def bin_once():  # binning including its one host read of the key count
        bin_splats(means, quats, scales, opac, feats, views).resolve()

    times = {
        "bin_ms": median_time(bin_once, device, warmup, reps) * 1e3,
        "raster_fwd_ms": median_time(lambda: rasterize_splats_fwd(feats, views, binning), device, warmup, reps) * 1e3,
        "raster_bwd_ms": median_time(lambda: rasterize_splats_bwd(feats, views, binning, depth, alpha, T, last, *g),
                                     device, warmup, reps) * 1e3,
        "project_bwd_ms": median_time(lambda: project_splats_bwd(grad_slot, means, quats, scales, opac, feats, views,
                                                                 binning),
                                      device, warmup, reps) * 1e3,
    }
    return stats, times


def traffic_bytes(params, cams, visible: int):
    """Minimum-traffic model (bytes) of forward and backward."""
    n, c = params[0].shape[0], params[4].shape[1]
    px = cams.num_views * cams.width * cams.height
    fwd = n * (3 + 4 + 2 + 1) * 4 + visible * c * 4 + px * (c + 3) * 4  # outputs: features, depth, alpha
    bwd = px * (c + 2) * 4 + n * (3 + 4 + 2 + 1 + c) * 4
    return fwd, bwd


def graph_fwd_bwd(params, cams, cot, dev, warmup: int, reps: int) -> dict:
    """Forward + backward captured as one CUDA graph (as the reconstruction step replays it): the median ms of a
    replay, and its outputs and gradients against an eager call's (max relative difference)."""
    from engine.kernels.launch import cuda_graph_capture
    from engine.kernels.surfel_binning import deferred_key_checks

    stream = torch.cuda.Stream(dev)
    ps = [p.detach().clone().requires_grad_(True) for p in params]  # the graph's static inputs
    names = list(cot)

    def step():
        out = render_surfels(*ps, cams)
        torch.autograd.backward([getattr(out, n) for n in names], [cot[n] for n in names])
        return out

    stream.wait_stream(torch.cuda.current_stream(dev))
    with torch.cuda.stream(stream):  # eager first, on the capture stream: loads, buffers, the key capacity
        for _ in range(3):
            for p in ps:
                p.grad = None
            out = step()
    sync(dev)
    ref = [getattr(out, n).detach().clone() for n in names] + [p.grad.clone() for p in ps]
    for p in ps:
        p.grad = None
    graph = torch.cuda.CUDAGraph()
    with cuda_graph_capture(graph, stream):
        with deferred_key_checks() as checks:
            out = render_surfels(*ps, cams)
        torch.autograd.backward([getattr(out, n) for n in names], [cot[n] for n in names])

    def replay():
        with torch.cuda.stream(stream):
            graph.replay()

    replay()
    sync(dev)
    got = [getattr(out, n) for n in names] + [p.grad for p in ps]
    rel = max(float((a - b).double().norm() / b.double().norm().clamp_min(1e-30)) for a, b in zip(got, ref))
    overflow = any(int(c.num_keys().item()) > c.capacity for c in checks)
    return {"warp_fwd_bwd_graph_ms": 1e3 * median_time(replay, dev, warmup, reps), "graph_max_rel_diff": rel,
            "graph_ok": rel < 1e-4 and not overflow}  # float32 sums added by atomics in another order


def bench_case(name, params, cams, args, ref_cams=None):
    dev = args.device
    warm, reps, rreps = args.warmup, args.reps, args.ref_reps
    cot = _cotangents(render_surfels(*params, cams))
    stats, stages = stage_times(params, cams, dev, warm, reps)
    with torch.no_grad():
        t_fwd = median_time(lambda: render_surfels(*params, cams), dev, warm, reps)
    t_fb = median_time(lambda: fwd_bwd(render_surfels, params, cams, cot), dev, warm, reps)
    t_fb_loss = median_time(lambda: fwd_loss_bwd(render_surfels, params, cams, cot), dev, warm, reps)
    graph = {}
    if dev.startswith("cuda"):
        try:
            graph = graph_fwd_bwd(params, cams, cot, dev, warm, reps)
        except Exception as e:  # noqa: BLE001 (a failed capture is a FAIL in the table, not a crash)
            graph = {"warp_fwd_bwd_graph_ms": float("nan"), "graph_ok": False,
                     "graph_error": f"{type(e).__name__}: {e}"}
    blk = dict(pixel_block=args.ref_block)
    with torch.no_grad():
        out = render_surfels(*params, cams)
        ref = _render_surfels(*params, cams, **blk)
        t_ref_fwd = median_time(lambda: _render_surfels(*params, cams, **blk), dev, 1, rreps)
    # the benchmark scene itself, warp vs twin (float32)
    err = {n: float((getattr(out, n) - getattr(ref, n)).abs().max()) for n in ("features", "depth", "alpha")}
    rc = ref_cams or cams
    scale = (cams.width * cams.height) / (rc.width * rc.height)
    rcot = _cotangents(render_surfels(*params, rc))
    t_ref_fb = median_time(lambda: fwd_bwd(_render_surfels, params, rc, rcot, **blk), dev, 1, rreps) * scale
    fwd_b, bwd_b = traffic_bytes(params, cams, stats["visible"])
    return dict(
        case=name, width=cams.width, height=cams.height, channels=params[4].shape[1], surfels=params[0].shape[0],
        **stats, warp_fwd_ms=t_fwd * 1e3, warp_fwd_bwd_ms=t_fb * 1e3, warp_fwd_loss_bwd_ms=t_fb_loss * 1e3,
        ref_fwd_ms=t_ref_fwd * 1e3,
        ref_fwd_bwd_ms=t_ref_fb * 1e3, ref_fwd_bwd_scaled_from_rows=rc.height if ref_cams is not None else None,
        speedup_fwd=t_ref_fwd / t_fwd, speedup_fwd_bwd=t_ref_fb / t_fb, **stages,
        fwd_gbps=fwd_b / t_fwd / 1e9, fwd_bwd_gbps=(fwd_b + bwd_b) / t_fb / 1e9, max_abs_err_vs_twin=err, **graph,
    )


def correctness_check(device: str) -> dict:
    """Random small scenes: warp vs twin, values and gradients (the tests' tolerances)."""
    rng = np.random.default_rng(0)
    report, ok = {}, True
    for dtype in (torch.float32, torch.float64):
        for kind in ("persp", "ortho"):
            n = 80
            if kind == "persp":
                means = rng.uniform([-1.3, -0.9, 2.5], [1.3, 0.9, 6.0], (n, 3))
                k = np.array([[[30.0, 0, 20.0], [0, 30.0, 14.0], [0, 0, 1.0]]] * 2)
                c2w = np.stack([np.eye(4)] * 2)
                c2w[1, :3, 3] = [0.4, -0.1, 0.2]
                cams = PerspectiveCameras.from_cam_to_world(k, c2w, 40, 28, near=0.5, far=50.0, device=device,
                                                            dtype=dtype)
            else:
                means = np.column_stack([rng.uniform(-1.2, 1.2, n), rng.uniform(-0.8, 0.8, n), rng.uniform(0, 0.3, n)])
                cams = OrthoCameras.bev(np.eye(4), BevGrid((-1.2, 1.2), (-0.8, 0.8), 0.05), camera_height=10.0,
                                        device=device, dtype=dtype)
            arrays = [means, rng.standard_normal((n, 4)), rng.uniform(0.01, 0.3, (n, 2)), rng.uniform(0.1, 1.0, n),
                      rng.uniform(0, 1, (n, 5))]
            params = [torch.tensor(a, dtype=dtype, device=device) for a in arrays]
            cot = _cotangents(_render_surfels(*params, cams))
            out, ref = render_surfels(*params, cams), _render_surfels(*params, cams)
            gw, gr = fwd_bwd(render_surfels, params, cams, cot), fwd_bwd(_render_surfels, params, cams, cot)
            eps, geps = (1e-5, 2e-4) if dtype == torch.float32 else (1e-11, 1e-9)
            errs = {}
            pairs = [(n_, getattr(out, n_), getattr(ref, n_), eps) for n_ in ("features", "depth", "alpha")]
            pairs += [(f"grad_{i}", a.grad, b.grad, geps) for i, (a, b) in enumerate(zip(gw, gr))]
            for n_, a, b, tol in pairs:
                rel = float((a - b).double().norm() / b.double().norm().clamp_min(1e-30))
                errs[n_] = rel
                ok &= bool(torch.isfinite(a).all()) and rel < tol
            report[f"{kind}_{str(dtype).split('.')[-1]}"] = errs
    report["passed"] = ok
    return report


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--small", action="store_true", help="shrunk sizes for a quick CPU run")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    ap.add_argument("--warmup", type=int, default=None)
    ap.add_argument("--reps", type=int, default=None)
    ap.add_argument("--ref-reps", type=int, default=3)
    ap.add_argument("--ref-block", type=int, default=None, help="pixel block of the twin (default 32 cuda, 16 cpu)")
    ap.add_argument("--bev-ref-rows", type=int, default=None, help="rows the BEV twin fwd+bwd runs on (scaled)")
    ap.add_argument("--torch-threads", type=int, default=None,
                    help="torch CPU threads (default 1 with --device cpu: warp's CPU backend is serial too)")
    args = ap.parse_args()
    cuda = args.device == "cuda"
    if cuda and not torch.cuda.is_available():
        raise SystemExit("--device cuda: torch sees no CUDA device")
    args.device = "cuda:0" if cuda else "cpu"
    args.warmup = args.warmup if args.warmup is not None else (5 if cuda else 1)
    args.reps = args.reps if args.reps is not None else (30 if cuda else 3)
    args.ref_block = args.ref_block or (32 if cuda else 16)
    cfg = SMALL if args.small else FULL
    if args.torch_threads or not cuda:
        torch.set_num_threads(args.torch_threads or 1)

    result = {"device": device_name(args.device),
              "torch": torch.__version__, "torch_threads": torch.get_num_threads(), "small": args.small}
    check = correctness_check(args.device) if cuda else {"skipped": "cpu (the tests cover it)"}
    result["correctness"] = check
    print("correctness vs twin:", json.dumps(check, indent=None))
    result["copy_gbps"] = copy_bandwidth(args.device, 256 if cuda else 64)

    rows = []
    for c in (3, 6):
        params, cams = perspective_scene(cfg, c, args.device)
        rows.append(bench_case(f"persp_c{c}", params, cams, args))
    params, cams = bev_scene(cfg, 6, args.device)
    ref_rows = args.bev_ref_rows or max(16, cams.height // 8)
    rows.append(bench_case("bev_c6", params, cams, args, ref_cams=crop_rows(cams, ref_rows)))
    result["cases"] = rows

    by = {r["case"]: r for r in rows}
    result["targets"] = {  # the GPU targets, evaluated on whatever device ran
        "persp_fwd_bwd_under_1ms": all(by[c]["warp_fwd_bwd_ms"] < 1.0 for c in ("persp_c3", "persp_c6")),
        "persp_fwd_bwd_graph_under_1ms": all(by[c].get("warp_fwd_bwd_graph_ms", 1e9) < 1.0
                                             for c in ("persp_c3", "persp_c6")),
        "bev_fwd_under_2ms": by["bev_c6"]["warp_fwd_ms"] < 2.0,
        "speedup_at_least_20x": all(min(r["speedup_fwd"], r["speedup_fwd_bwd"]) >= 20 for r in rows),
    }
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
    print("targets:", json.dumps(result["targets"]))
    print(f"\ndevice: {result['device']}   copy bandwidth: {result['copy_gbps']:.1f} GB/s   "
          f"(times: medians in ms; twin fwd+bwd of bev scaled from {ref_rows} rows)")
    head = ["case", "WxH", "C", "surfels", "visible", "keys", "warp fwd", "warp f+b", "graph f+b", "f+b+loss",
            "twin fwd", "twin f+b",
            "x fwd", "x f+b", "bin", "ras fwd", "ras bwd", "proj bwd", "GB/s f+b", "% copy"]
    print(" | ".join(head))
    for r in rows:
        vals = [r["case"], f"{r['width']}x{r['height']}", r["channels"], r["surfels"], r["visible"], r["tile_keys"],
                f"{r['warp_fwd_ms']:.3f}", f"{r['warp_fwd_bwd_ms']:.3f}",
                f"{r['warp_fwd_bwd_graph_ms']:.3f}" + ("" if r["graph_ok"] else " FAIL") if "graph_ok" in r else "-",
                f"{r['warp_fwd_loss_bwd_ms']:.3f}",
                f"{r['ref_fwd_ms']:.1f}",
                f"{r['ref_fwd_bwd_ms']:.1f}", f"{r['speedup_fwd']:.0f}", f"{r['speedup_fwd_bwd']:.0f}",
                f"{r['bin_ms']:.3f}", f"{r['raster_fwd_ms']:.3f}", f"{r['raster_bwd_ms']:.3f}",
                f"{r['project_bwd_ms']:.3f}", f"{r['fwd_bwd_gbps']:.1f}",
                f"{100 * r['fwd_bwd_gbps'] / result['copy_gbps']:.1f}"]
        print(" | ".join(str(v) for v in vals))
    graphs = all(r.get("graph_ok", True) for r in rows)
    return 0 if check.get("passed", True) and graphs else 1


if __name__ == "__main__":
    raise SystemExit(main())
