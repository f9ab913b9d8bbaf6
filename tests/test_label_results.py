"""Label results on the tiny world: the recon cache key, re-rendering from the stored field, label_eval.json."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

import mapping.labels.pipeline as pipeline
import mapping.labels.reconstruct as stage
import mapping.viz.labels as viz
from engine.recon.config import ReconConfig
from mapping.configs import register_configs, to_dataclass
from mapping.data.simulate import simulate_world
from mapping.data.synthetic import WorldConfig
from mapping.labels.api import LABEL_EVAL_FILE, make_labels
from mapping.labels.post import PostConfig
from mapping.run_config import RunConfig
from mapping.semantics.segmenters import SegmenterConfig

ROOT = Path(__file__).resolve().parents[1]
CONF = str(ROOT / "conf")
register_configs()
OVERRIDES = ["world=tiny", "recon=tiny", "world.rig.image_width=64", "world.rig.image_height=32"]


def _compose(data_root, extra=()):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("config", overrides=[*OVERRIDES, f"data_root={data_root}", *extra])


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # warp's CPU kernels are serial; a second torch thread only contends
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    cfg = _compose(root)
    store = simulate_world(to_dataclass(cfg.world, WorldConfig), root, device="cpu", progress=False)
    return store, root, to_dataclass(cfg.recon, ReconConfig), to_dataclass(cfg.segmenter, SegmenterConfig)


@pytest.fixture(scope="module")
def single(world):
    store, root, rc, seg = world
    group = stage.plan_groups(store, rc)[0]
    return group, stage.reconstruct_group(store, group, rc, seg, root, progress=False)


def _no_optimise(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("optimised again")

    monkeypatch.setattr(stage, "_prepare", boom)


def test_render_settings_stay_out_of_the_optimisation_key(world):
    store, root, rc, seg = world
    base = stage.recon_root(store, rc, seg, root)
    for change in ({"bev_resolution": 0.1}, {"bev_alpha_threshold": 0.3}, {"bev_camera_height": 40.0}):
        assert stage.recon_root(store, dataclasses.replace(rc, **change), seg, root) == base, change
        assert "bev_resolution" not in rc.optimisation_dict()
    assert stage.recon_root(store, dataclasses.replace(rc, spacing=0.2), seg, root) != base
    assert stage.bev_grid(rc)[1] == 80 and stage.bev_grid(dataclasses.replace(rc, bev_resolution=0.2))[1] == 20
    with pytest.raises(ValueError, match="recon.bev_resolution"):
        ReconConfig(bev_resolution=0.0)


def test_field_is_kept_and_renders_again_identically(world, single, monkeypatch):
    store, root, rc, seg = world
    group, res = single
    assert (res.root / stage.FIELD_FILE).is_file() and not (res.root / "checkpoint.pt").exists()
    token = sorted(res.keyframes)[0]
    before = res.bev(token)
    render_dir = res.root / res.render.name
    for p in render_dir.iterdir():  # drop the renders: they must come back from field.pt alone
        p.unlink()
    render_dir.rmdir()
    _no_optimise(monkeypatch)
    again = stage.reconstruct_group(store, group, rc, seg, root, progress=False)
    assert again.render.name == res.render.name and again.keyframes == res.keyframes
    after = again.bev(token)
    for key in ("classes", "observed", "rgb"):
        np.testing.assert_array_equal(getattr(after, key), getattr(before, key), err_msg=key)
    np.testing.assert_allclose(after.height, before.height, equal_nan=True)  # same surfels, same render
    assert again.field == res.field  # the optimisation's record kept


def test_new_resolution_re_renders_without_optimising(world, single, monkeypatch):
    store, root, rc, seg = world
    group, res = single
    _no_optimise(monkeypatch)
    coarse_cfg = dataclasses.replace(rc, bev_resolution=0.1)
    coarse = stage.reconstruct_group(store, group, coarse_cfg, seg, root, progress=False)
    assert coarse.root == res.root and coarse.render.name != res.render.name
    assert coarse.render.settings.grid.resolution == 0.1 and coarse.render.settings.grid.pad_px == 40
    assert set(coarse.keyframes) == set(res.keyframes)
    for token, entry in coarse.keyframes.items():
        fine, c = res.bev(token), coarse.bev(token)
        assert c.classes.shape == (680, 380) and fine.classes.shape == (1360, 760)
        # the same field seen at half the resolution: a 2x2 block's classes agree with the coarse pixel
        # except along class edges and thin paint (measured: 0.989-0.990 of the observed pixels)
        both = c.observed & fine.observed[::2, ::2]
        agree = (c.classes == fine.classes[::2, ::2])[both].mean()
        assert agree > 0.95, (token, agree)
        assert entry.coverage == pytest.approx(res.keyframes[token].coverage, abs=0.02)
    # the first render is still there and still reused (its stats may come from the re-render above)
    monkeypatch.setattr(stage, "render_bev", lambda *a, **k: (_ for _ in ()).throw(AssertionError("rendered")))
    first = stage.reconstruct_group(store, group, rc, seg, root, progress=False)
    assert first.render.name == res.render.name and first.keyframes == res.keyframes


def test_label_store_key_covers_render_groups_and_post(world):
    store, root, rc, seg = world
    post = PostConfig()
    base = pipeline.label_store_root(store, rc, seg, post, root)
    assert pipeline.label_store_root(store, rc, seg, post, root) == base
    others = [
        pipeline.label_store_root(store, dataclasses.replace(rc, bev_resolution=0.1), seg, post, root),
        pipeline.label_store_root(store, dataclasses.replace(rc, splits=("val",)), seg, post, root),
        pipeline.label_store_root(store, dataclasses.replace(rc, multi_trip=True), seg, post, root),
        pipeline.label_store_root(store, rc, seg, dataclasses.replace(post, lane_dilate_px=25), root),
    ]
    assert len({base, *others}) == 5


def test_generate_writes_label_eval(world, tmp_path, monkeypatch):
    store, root, rc, seg = world
    out = tmp_path / "run"
    report = make_labels(RunConfig.from_hydra(_compose(root)), out, ["recon=tiny"])
    written = json.loads((out / LABEL_EVAL_FILE).read_text())
    assert written == json.loads(json.dumps(report.to_json()))
    assert type(report).from_json(written) == report
    labels = pipeline.LabelStore.open(written["store"])
    assert written["mode"] == "single_trip" and written["overrides"] == ["recon=tiny"]
    assert set(written["keyframes"]) == set(labels.tokens) == {s.token for s in store.samples()}
    ev = pipeline.evaluate_label_store(labels, store)
    for mode in ("full", "observed"):
        assert written["ap"]["all"][mode] == json.loads(json.dumps(ev[mode].to_dict()))
        assert set(written["ap"]["all"][mode]["AP"]) == {"divider", "ped_crossing", "boundary"}
    assert set(written["ap"]) == {"train", "all"}  # the tiny world has no val location
    cov = written["ap"]["all"]["coverage"]
    assert cov["n"] == len(labels.tokens) and cov["mean"] == pytest.approx(np.mean(list(labels.coverage.values())))
    t = written["timings"]
    assert set(t["groups"]) == {g.name for g in stage.plan_groups(store, rc)}
    for g in t["groups"].values():
        assert g["optimise_s"] > 0 and g["bev_s"] > 0 and g["post_s"] > 0 and g["num_keyframes"] == 2
        parts = sum(g[k] for k in ("segment_s", "load_s", "optimise_s", "bev_s", "post_s"))
        assert g["total_s"] == pytest.approx(parts)
    assert t["post_per_keyframe_s"]["n"] == t["post_cpu_per_keyframe_s"]["n"] == len(labels.tokens)
    assert t["total_s"] == pytest.approx(sum(g["total_s"] for g in t["groups"].values()))

    # a post-processing change re-runs the post-processing only: no optimisation, no render
    _no_optimise(monkeypatch)
    monkeypatch.setattr(stage, "render_bev", lambda *a, **k: (_ for _ in ()).throw(AssertionError("rendered")))
    wide = make_labels(RunConfig.from_hydra(_compose(root, ["post.lane_dilate_px=25"])), tmp_path / "run2")
    assert wide.store != written["store"] and set(wide.keyframes) == set(written["keyframes"])
    assert (tmp_path / "run2" / LABEL_EVAL_FILE).is_file()

    # the results' figures and tables read these files
    token = sorted(written["keyframes"])[0]
    viz.figure_6(written, wide.to_json(), [token], tmp_path / "fig6.png")
    viz.plot_coverage({"a": [k["coverage"] for k in written["keyframes"].values()]}, tmp_path / "fig5.png")
    assert (tmp_path / "fig6.png").stat().st_size > 10_000 and (tmp_path / "fig5.png").stat().st_size > 5_000
    table = viz.table_1({"single-trip": written})
    assert table.count("| single-trip | train (4) |") == 2
    assert f"**{100 * written['ap']['train']['observed']['mAP']:.1f}**" in table
    s1 = viz.table_s1({"default": written, "k25": wide.to_json()}, split="train")
    assert s1.splitlines()[0] == "| AP | default | k25 |" and len(s1.splitlines()) == 6


def test_coverage_exceedance_by_hand():
    cov = [0.1, 0.35, 0.5, 0.8]
    np.testing.assert_allclose(viz.coverage_exceedance(cov, np.array([0.0, 0.3, 0.5, 0.9])), [100, 75, 25, 0])
    with pytest.raises(ValueError, match="coverage"):
        viz.coverage_exceedance([], np.array([0.5]))


def test_sweep_config_composes():
    """conf/sweep/s1.yaml: the Tab. S1 variants, each changing one parameter of the default."""
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        base = compose("config", overrides=["recon=cpu"])
        variants = {}
        for path in sorted((ROOT / "conf" / "sweep" / "tab_s1").glob("*.yaml")):
            cfg = compose("config", overrides=["recon=cpu", f"+sweep/tab_s1={path.stem}"])
            variants[path.stem] = (to_dataclass(cfg.recon, ReconConfig), to_dataclass(cfg.post, PostConfig))
        sweep = compose("config", overrides=["+sweep=s1"], return_hydra_config=True)
    rb, pb = to_dataclass(base.recon, ReconConfig), to_dataclass(base.post, PostConfig)
    listed = str(sweep.hydra.sweeper.params["+sweep/tab_s1"]).split(",")
    assert sorted(listed) == sorted(variants) and "default" in variants
    res = {k: r.bev_resolution for k, (r, _) in variants.items()}
    assert sorted(set(res.values())) == [0.025, 0.05, 0.1, 0.2]
    for name, (r, p) in variants.items():
        changed = [f.name for f in dataclasses.fields(p) if getattr(p, f.name) != getattr(pb, f.name)]
        changed += [f.name for f in dataclasses.fields(r) if getattr(r, f.name) != getattr(rb, f.name)]
        assert len(changed) <= 2 and (name == "default") == (not changed), (name, changed)
