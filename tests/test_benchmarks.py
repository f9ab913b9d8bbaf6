"""The benchmark scripts of the surfel engine and the label pipeline, end to end at toy sizes (CPU)."""

from __future__ import annotations

import importlib.util
import json
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up while the script runs
    spec.loader.exec_module(mod)
    return mod


def test_bench_surfel_small(monkeypatch, capsys, tmp_path):
    import benchmarks.surfel_scenes as scenes
    from mapping.conventions import BevGrid

    bench = _script("bench_surfel")
    tiny = dict(width=64, height=32, f=50.0, spacing=0.4, total=3000, patch=(3.5, 11.5, 3.5),
                bev_grid=BevGrid((-10.0, 10.0), (-5.0, 5.0), 0.4), band=(20.0, 4.0))
    monkeypatch.setattr(bench, "SMALL", tiny)
    monkeypatch.setattr(scenes, "SMALL", tiny)
    out = tmp_path / "surfel.json"
    monkeypatch.setattr("sys.argv", ["bench_surfel.py", "--device", "cpu", "--small", "--reps", "1", "--warmup", "0",
                                     "--ref-reps", "1", "--out", str(out)])
    assert bench.main() == 0
    res = json.loads(out.read_text())
    assert [c["case"] for c in res["cases"]] == ["persp_c3", "persp_c6", "bev_c6"]
    assert all(max(c["max_abs_err_vs_twin"].values()) < 1e-4 for c in res["cases"])  # the scene itself agrees
    assert "persp_c3 | 64x32" in capsys.readouterr().out


def _fake_wheel(path: Path) -> Path:
    """A zip with gsplat's layout: what pack_gsplat keeps and drops, glm headers reached and not."""
    cuda, glm = "gsplat/cuda", "gsplat/cuda/csrc/third_party/glm"
    files = {f"{cuda}/ext.cpp": '#include "Ops.h"\n', f"{cuda}/include/Ops.h": "#include <glm/glm.hpp>\n",
             f"{cuda}/csrc/Projection.cpp": "", f"{cuda}/csrc/Common.h": "#include <glm/gtc/type_ptr.hpp>\n",
             f"{glm}/glm/glm.hpp": '#include "detail/setup.hpp"\n', f"{glm}/glm/detail/setup.hpp": "",
             f"{glm}/glm/gtc/type_ptr.hpp": '#include "../detail/setup.hpp"\n#include "type_ptr.inl"\n',
             f"{glm}/glm/gtc/type_ptr.inl": "", f"{glm}/glm/gtx/unused.hpp": "", f"{glm}/copying.txt": "MIT",
             f"{cuda}/csrc/ProjectionEWA3DGSFused.cu": "", "gsplat-1.5.3.dist-info/METADATA": "Version: 1.5.3\n"}
    for k in ("Projection2DGSFused.cu", "IntersectTile.cu", "RasterizeToPixels2DGSFwd.cu",
              "RasterizeToPixels2DGSBwd.cu"):
        files[f"{cuda}/csrc/{k}"] = ""
    with zipfile.ZipFile(path, "w") as z:
        for k, v in files.items():
            z.writestr(k, v)
    return path


def test_pack_gsplat_keeps_the_2dgs_path_and_its_headers(tmp_path, monkeypatch):
    import tarfile

    wheel = _fake_wheel(tmp_path / "gsplat-1.5.3-py3-none-any.whl")
    monkeypatch.setattr("sys.argv", ["pack_gsplat.py", str(wheel), "--out", str(tmp_path / "pack")])
    _script("pack_gsplat").main()
    manifest = json.loads((tmp_path / "pack" / "manifest.json").read_text())
    assert manifest["gsplat_version"] == "1.5.3"
    with tarfile.open(tmp_path / "pack" / "gsplat_2dgs.tar.xz") as tar:
        names = set(tar.getnames())
    assert names == set(manifest["files"])
    glm = "gsplat/cuda/csrc/third_party/glm/glm"
    assert {f"{glm}/glm.hpp", f"{glm}/detail/setup.hpp", f"{glm}/gtc/type_ptr.hpp", f"{glm}/gtc/type_ptr.inl"} <= names
    assert f"{glm}/gtx/unused.hpp" not in names  # not included by anything kept
    assert "gsplat/cuda/csrc/ProjectionEWA3DGSFused.cu" not in names  # the 3DGS kernels stay behind
    assert "gsplat/cuda/csrc/RasterizeToPixels2DGSBwd.cu" in names


def test_bench_gsplat_without_cuda_says_so(tmp_path, monkeypatch, capsys):
    bench = _script("bench_gsplat")
    monkeypatch.setattr(bench.torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr("sys.argv", ["bench_gsplat.py", "--out", str(tmp_path / "g.json")])
    assert bench.main() == 0
    assert "SKIPPED" in capsys.readouterr().out and "error" in json.loads((tmp_path / "g.json").read_text())


def test_bench_gsplat_builds_the_packed_subset(tmp_path, monkeypatch):
    """The build step: the archive unpacked once, gsplat's host files and the four kernels, its include paths."""
    import torch.utils.cpp_extension as ext

    wheel = _fake_wheel(tmp_path / "gsplat-1.5.3-py3-none-any.whl")
    monkeypatch.setattr("sys.argv", ["pack_gsplat.py", str(wheel), "--out", str(tmp_path / "pack")])
    _script("pack_gsplat").main()
    seen = {}
    monkeypatch.setattr(ext, "load", lambda **kw: seen.update(kw) or "module")
    bench = _script("bench_gsplat")
    mod, seconds = bench.build(tmp_path / "pack", tmp_path / "build", 2, False)
    assert mod == "module" and seconds >= 0
    assert [Path(s).name for s in seen["sources"]] == [
        "ext.cpp", "Projection.cpp", "IntersectTile.cu", "Projection2DGSFused.cu", "RasterizeToPixels2DGSBwd.cu",
        "RasterizeToPixels2DGSFwd.cu"]
    assert all(Path(p).is_dir() for p in seen["extra_include_paths"]) and "-use_fast_math" in seen["extra_cuda_cflags"]
    with pytest.raises(FileNotFoundError, match="pack_gsplat"):
        bench.build(tmp_path / "nothing", tmp_path / "build2", 2, False)


def test_summary_table(tmp_path, capsys):
    from benchmarks import summary

    (tmp_path / "bench_recon.json").write_text(json.dumps({
        "scene": "synthetic-reference", "kernels": {"passed": True},
        "check": {"steps": 30, "passed": False, "max_rel_diff": {"graph": 0.3, "former": 0.0}},
        "engines": {"graph": {"it_per_s": 160.0, "graph": {"error": None}},
                    "former": {"it_per_s": 100.0, "graph": None}},
        "speedup_vs_former": {"graph": 1.6, "former": 1.0}}))
    (tmp_path / "bench_gsplat.json").write_text(json.dumps({"error": "build failed: x"}))
    rows = dict(summary.rows(tmp_path))
    assert rows["bench_surfel"].startswith("missing") and rows["gsplat 2DGS peer"] == "build failed: x"
    assert rows["step engines agree (30 steps)"].startswith("FAIL")
    assert rows["recon synthetic-reference [graph] it/s (target >= 150 on an H100)"] == "160.0 (1.60x former)"


@pytest.mark.slow
def test_bench_labels_tiny_world(tmp_path, monkeypatch, capsys):
    bench = _script("bench_labels")
    monkeypatch.setenv("PMT_DATA_ROOT", str(tmp_path))
    out = tmp_path / "labels.json"
    monkeypatch.setattr("sys.argv", ["bench_labels.py", "--baseline-groups", "1", "--eval", "--out", str(out), "--",
                                     "world=tiny", "recon=tiny", "device=cpu"])
    assert bench.main() == 0
    res = json.loads(out.read_text())
    assert set(res["runs"]) == {"single", "multi"} and res["baseline"]["groups"] == 1
    assert res["labels_wall_s"] == pytest.approx(sum(r["wall_s"] for r in res["runs"].values()))
    assert "single + multi-trip labels" in capsys.readouterr().out and "ap" in res["runs"]["single"]
    assert not (tmp_path / "bench_labels").exists()  # the label runs' caches are removed


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory):
    """world=tiny simulated once for the benchmarks that read a world."""
    from hydra import compose, initialize_config_dir

    from mapping.configs import register_configs, to_dataclass
    from mapping.data.simulate import simulate_world
    from mapping.data.synthetic import WorldConfig

    register_configs()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        world = to_dataclass(compose("config", overrides=["world=tiny"]).world, WorldConfig)
    return simulate_world(world, tmp_path_factory.mktemp("world"), device="cpu", progress=False)


def test_bench_segmenter_tiny_world(tiny_world, tmp_path, monkeypatch, capsys):
    store = tiny_world
    bench = _script("bench_segmenter")
    out = tmp_path / "seg.json"
    monkeypatch.setattr("sys.argv", ["bench_segmenter.py", "--world", str(store.root), "--presets", "synthetic_clean",
                                     "synthetic_realistic", "--images", "2", "--repeat", "2", "--out", str(out)])
    bench.main()
    res = json.loads(out.read_text())
    assert list(res["presets"]) == ["synthetic", "synthetic_clean", "synthetic_realistic"] and res["images"] == 2
    assert res["presets"]["synthetic"]["ratio_to_synthetic"] == 1.0
    assert all(len(r["ms_rounds"]) == 2 and r["ms_per_image_median"] > 0 for r in res["presets"].values())
    assert "synthetic_realistic" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no preset"):
        bench.load_preset("no_such_preset")


def test_harness_phases_and_interleaving():
    from benchmarks import harness

    calls = []
    times = harness.interleaved_times({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}, "cpu", 1, 2)
    assert calls == ["a", "b"] * 3 and [len(v) for v in times.values()] == [2, 2]
    phases = harness.Phases("cpu", ("forward", "total"))
    for record in (False, True, True):
        phases.recording = record
        with phases("total"), phases("forward"):
            sum(range(1000))
    assert [len(v) for v in phases.seconds.values()] == [2, 2]
    assert phases.medians()["forward"] <= phases.medians()["total"]
    with pytest.raises(ZeroDivisionError), phases("failed"):
        1 / 0
    assert "failed" not in phases.seconds  # a phase that raised is not a timing


def test_bench_soft_raster_small(tmp_path, capsys):
    out = tmp_path / "soft.json"
    rows = _script("bench_soft_raster").main(["--device", "cpu", "--iters", "1", "--warmup", "0", "--out", str(out)])
    assert [r["pass"] for r in rows] == ["forward", "fwd+bwd"] and json.loads(out.read_text())["rows"] == rows
    assert all(r["warp_ms"] > 0 and r["torch_over_warp"] > 0 for r in rows)
    assert "torch/warp" in capsys.readouterr().out


def test_bench_geometry_small(tmp_path, capsys):
    out = tmp_path / "geo.json"
    _script("bench_geometry").main(["--repeats", "1", "--warmup", "0", "--eval-samples", "1", "--out", str(out)])
    ms = json.loads(out.read_text())["ms_per_sample"]
    assert set(ms) == {"split_reference", "split_by_mask_float32", "split_by_mask_float64", "resample_polylines_torch",
                       "permutations_torch", "evaluate_chamfer_ap_full", "evaluate_chamfer_ap_observed"}
    assert all(v > 0 for v in ms.values()) and "vs reference" in capsys.readouterr().out


def test_bench_post_small(tmp_path, capsys):
    out = tmp_path / "post.json"
    _script("bench_post").main(["--warmup", "0", "--repeats", "1", "--out", str(out)])
    res = json.loads(out.read_text())
    assert set(res["runs"]) == {"default", "reference"} and "cores" in res["machine"]
    for run in res["runs"].values():
        assert run["total_ms"] > 0 and run["elements"] > 0 and set(run["steps_ms"]) == set(run["steps_cpu_ms"])
    assert "total" in capsys.readouterr().out


TRAIN_TINY = ["--preset", "tiny", "--device", "cpu", "--batch", "1", "--cameras", "1", "--height", "32", "--width", "64",
              "--labels", "2", "--warmup", "0", "--iters", "1", "--threads", "1"]


def test_bench_train_tiny(tmp_path, capsys):
    bench = _script("bench_train")
    out = tmp_path / "train.json"
    bench.main([*TRAIN_TINY, "--modes", "plain", "mask_aware", "--out", str(out)])
    res = json.loads(out.read_text())  # what gpu_session.sh's train_bench table reads
    assert res["args"]["preset"] == "tiny" and "cores" in res["device"]
    for mode in ("plain", "mask_aware"):
        m = res["median_s"][mode]
        assert list(m) == list(bench.PHASES) and m["total"] >= m["forward"] + m["backward_step"] > 0
    assert "ratio 1.00x" in capsys.readouterr().out
    res = bench.main([*TRAIN_TINY, "--modes", "plain", "--assign-only"])
    assert set(res["median_s"]["plain"]) == {"assign_median", "assign_min"}


def test_bench_model_tiny(tmp_path, capsys):
    """gpu_session.sh's train and train_bench calls at toy size: inference (then a training pass: --train-memory),
    autocast, stages, both splats and the op alone."""
    out = tmp_path / "model.json"
    _script("bench_model").main(["--preset", "tiny", "--device", "cpu", "--threads", "1", "--height", "32", "--width", "64",
                                 "--cameras", "1", "--warmup", "0", "--iters", "1", "--amp", "--breakdown", "--splat",
                                 "both", "--train-memory", "--op", "--out", str(out)])
    res = json.loads(out.read_text())
    assert res["preset"] == "tiny" and res["input"] == [1, 1, 32, 64] and set(res["splat_op"]) == {"twin", "kernel"}
    for splat in ("splat_twin", "splat_kernel"):
        r = res[splat]
        assert r["fp32"]["fps"] > 0 and r["fp32"]["median_ms"] > 0 and r["bfloat16"]["median_ms"] > 0
        assert set(r["stages_ms"]) == {"backbone+neck", "view_transform", "decoder"} and r["train_peak_mib"] > 0
    assert "kernel vs twin" in capsys.readouterr().out


def test_bench_train_loop_tiny_world(tiny_world, tmp_path, capsys):
    """gpu_session.sh's train_bench loop call at toy size (its CPU checks, a loader and a device-path loop)."""
    out = tmp_path / "loop.json"
    configs = ["tiny:plain:1:loader:eager", "tiny:mask_aware:1:device:eager"]
    _script("bench_train_loop").main(["--device", "cpu", "--world-dir", str(tiny_world.root), "--data-root", str(tmp_path),
                                      "--check", "--check-problems", "3", "--warmup", "1", "--steps", "2", "--chunk", "1",
                                      "--out", str(out), "--configs", *configs])
    res = json.loads(out.read_text())  # what gpu_session.sh's train_bench table reads
    assert "cores" in res["device"] and set(res["checks"]) == {"assignment_vs_cpsat", "device_data_vs_loader"}
    assert all(c["ok"] for c in res["checks"].values())
    assert list(res["loops"]) == configs
    for loop in res["loops"].values():
        assert loop["samples_per_s"] > 0 and loop["samples"] == 2 and "partial" not in loop
    assert "| tiny:mask_aware:1:device:eager |" in capsys.readouterr().out


def test_bench_assign_small(tmp_path, capsys):
    out = tmp_path / "assign.json"
    _script("bench_assign").main(["--problems", "2", "--repeats", "1", "--reference", "cpsat", "--step", "1", "2",
                                  "--step-ms", "100", "--out", str(out)])
    res = json.loads(out.read_text())
    assert set(res["median_ms"]) == {"hungarian", "ours", "ours_cpsat", "cpsat_full", "exhaustive", "reference_cpsat"}
    assert all(v > 0 for v in res["median_ms"].values()) and res["problems"] == 2
    assert res["ours_equal_to_exhaustive"] == 2  # the exact search finds the optimum
    assert res["step"]["problems"] == 2 and res["step"]["costs_batched_ms"] > 0 and res["step"]["solve_pooled_ms"] > 0
    assert "share of a 100.0 ms step" in capsys.readouterr().out
