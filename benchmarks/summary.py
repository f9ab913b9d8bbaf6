"""The short table of a GPU session's reconstruction benchmarks (scripts/gpu_session.sh recon21).

    python -m benchmarks.summary OUT_DIR

reads OUT_DIR/{bench_surfel,bench_recon,bench_gsplat}.json (whichever exist) and prints one
line per check and target; a missing or failed benchmark says so instead of a number.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def _load(out: Path, name: str) -> dict | None:
    p = out / f"{name}.json"
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def _ok(flag) -> str:
    return "PASS" if flag else "FAIL"


def rows(out: Path) -> list[tuple[str, str]]:
    r: list[tuple[str, str]] = []
    s = _load(out, "bench_surfel")
    if s is None:
        r.append(("bench_surfel", "missing (see its log)"))
    else:
        check = s["correctness"]
        r.append(("surfel kernels vs twin on " + s["device"],
                  f"skipped ({check['skipped']})" if "skipped" in check else _ok(check.get("passed", False))))
        by = {c["case"]: c for c in s["cases"]}
        persp = " / ".join(f"{by[c]['warp_fwd_bwd_ms']:.3f}" for c in ("persp_c3", "persp_c6") if c in by)
        r.append(("persp 800x225 fwd+bwd ms (c3 / c6; target < 1)", persp))
        if "graph_ok" in by.get("persp_c3", {}):
            g = " / ".join(f"{by[c]['warp_fwd_bwd_graph_ms']:.3f}" + ("" if by[c]["graph_ok"] else " FAIL")
                           for c in ("persp_c3", "persp_c6") if c in by)
            r.append(("persp 800x225 fwd+bwd as a CUDA graph ms (c3 / c6)", g))
        if "bev_c6" in by:
            r.append(("bev 1360x760 fwd / fwd+bwd ms", f"{by['bev_c6']['warp_fwd_ms']:.3f} / "
                                                       f"{by['bev_c6']['warp_fwd_bwd_ms']:.3f}"))
    b = _load(out, "bench_recon")
    if b is None:
        r.append(("bench_recon", "missing (see its log)"))
    else:
        r.append(("fused step kernels vs twins", _ok(b["kernels"]["passed"])))
        rel = ", ".join(f"{k} {v:.1e}" for k, v in b["check"]["max_rel_diff"].items())
        r.append((f"step engines agree ({b['check']['steps']} steps)", f"{_ok(b['check']['passed'])} ({rel})"))
        for name, e in b["engines"].items():
            graph = e.get("graph") or {}
            note = f" graph FAILED: {graph['error']}" if graph.get("error") else ""
            ratio = b.get("speedup_vs_former", {}).get(name)
            r.append((f"recon {b['scene']} [{name}] it/s (target >= 150 on an H100)",
                      f"{e['it_per_s']:.1f}" + (f" ({ratio:.2f}x former)" if ratio else "") + note))
        if "groups" in b:
            g = b["groups"]
            r.append((f"{g['groups']} groups of {g['image']}: views/s one at a time / together",
                      f"{g['views_per_s_one_at_a_time']:.0f} / {g['views_per_s_together']:.0f} ({g['speedup']:.2f}x)"))
    g = _load(out, "bench_gsplat")
    if g is None:
        r.append(("bench_gsplat", "missing (see its log)"))
    elif "error" in g:
        r.append(("gsplat 2DGS peer", g["error"]))
    else:
        r.append(("gsplat 2DGS subset build s", f"{g['build_s']:.1f}"))
        for c in g["cases"]:
            ratio = f"{c['gsplat_over_warp']:.2f}" if c["same_image"] else "images differ: FAIL"
            r.append((f"gsplat / warp fwd+bwd {c['case']} (warp {c['warp_fwd_bwd_ms']:.3f} ms)", ratio))
    return r


def main() -> int:
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "gpu_out")
    try:
        table = rows(out)
    except (KeyError, TypeError, StopIteration) as e:  # a benchmark of another version wrote its JSON
        print(f"benchmarks.summary: a JSON under {out} lacks a field ({e!r}); see the benchmarks' logs")
        return 1
    width = max(len(k) for k, _ in table)
    print(f"\n{'check / measurement'.ljust(width)} | result")
    for k, v in table:
        print(f"{k.ljust(width)} | {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
