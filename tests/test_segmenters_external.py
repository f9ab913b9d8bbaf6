"""Mask2Former through transformers (a tiny randomly initialised model saved locally, no
downloads) and the label-PNG directory segmenter."""

from __future__ import annotations

import os

os.environ["HF_HUB_OFFLINE"] = "1"  # before transformers / huggingface_hub read it: never touch the network

import json  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from mapping.conventions import RoadClass  # noqa: E402
from mapping.data.io import DataError, read_image, write_image  # noqa: E402
from mapping.semantics.label_dir import LabelDirSegmenter, label_relpath  # noqa: E402
from mapping.semantics.factory import make_segmenter  # noqa: E402
from mapping.semantics.segmenters import SegmenterConfig, SegmentRequest, segment_all  # noqa: E402
from mapping.semantics.taxonomy import NUM_FINE_CLASSES, VISTAS_V2_NAMES, fine_id, remap_to_road  # noqa: E402

ROAD = "construction--flat--road"


def _tiny_model(path, seed: int, road_bias: bool, names=VISTAS_V2_NAMES, bias_to: str = ROAD):
    """A 2-layer Mask2Former with a small Swin backbone and shuffled id2label `names`, saved to path;
    road_bias: every query says `bias_to` (a name in `names`)."""
    torch = pytest.importorskip("torch")
    transformers = pytest.importorskip("transformers")
    from mapping.semantics.mask2former import _processor_class

    perm = np.random.default_rng(seed).permutation(len(names))  # model id i is class perm[i] of `names`
    swin = transformers.SwinConfig(image_size=64, patch_size=4, embed_dim=32, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1],
                                   window_size=2, out_features=["stage1", "stage2", "stage3", "stage4"])  # fmt: skip
    cfg = transformers.Mask2FormerConfig(
        backbone_config=swin, num_labels=len(names), hidden_dim=32, num_queries=8, encoder_layers=1, decoder_layers=2,
        feature_size=32, mask_feature_size=32, encoder_feedforward_dim=32, dim_feedforward=32, num_attention_heads=2,
        use_pretrained_backbone=False, id2label={i: names[p] for i, p in enumerate(perm)},
        label2id={names[p]: i for i, p in enumerate(perm)},
    )  # fmt: skip
    torch.manual_seed(seed)
    model = transformers.Mask2FormerForUniversalSegmentation(cfg).eval()
    with torch.no_grad():
        if road_bias:  # every query says `bias_to`: the semantic map must be that class everywhere
            model.class_predictor.weight.zero_()
            model.class_predictor.bias.fill_(-10.0)
            model.class_predictor.bias[int(np.flatnonzero(perm == names.index(bias_to))[0])] = 10.0
        else:  # sharper class scores than the default init, so the map shows several classes
            model.class_predictor.weight.mul_(30.0)
    model.save_pretrained(path)
    _processor_class()(size={"height": 64, "width": 96}).save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    from mapping.semantics.vistas_v12 import NUM_V12_TRAINED, VISTAS_V12_READABLE

    root = tmp_path_factory.mktemp("m2f")
    v12 = VISTAS_V12_READABLE[:NUM_V12_TRAINED]  # as the hub's v1.2 checkpoints name their 65 classes
    return {"random": str(_tiny_model(root / "random", 0, False)), "road": str(_tiny_model(root / "road", 1, True)),
            "v12_random": str(_tiny_model(root / "v12_random", 2, False, v12)),
            "v12_marking": str(_tiny_model(root / "v12_marking", 3, True, v12, "Lane Marking - General"))}


def _req(rng, h, w, path=None, key="k"):
    rgb = rng.integers(0, 64, (h, w, 3), dtype=np.uint8)
    rgb[: h // 2, : w // 2] += 160  # structure, so that a random model's queries disagree across the image
    rgb[h // 2 :, w // 2 :, 1] += 190
    return SegmentRequest(rgb=rgb, key=key, image_path=path)


def test_vistas_lut():
    pytest.importorskip("transformers")
    from mapping.semantics.mask2former import match_vistas, vistas_lut
    from mapping.semantics.vistas_v12 import NUM_V12_TRAINED, V12_TO_V2, VISTAS_V12_NAMES

    generic = {i: f"LABEL_{i}" for i in range(NUM_FINE_CLASSES)}
    np.testing.assert_array_equal(vistas_lut(generic), np.arange(NUM_FINE_CLASSES))
    lut = vistas_lut({0: "Road", 1: "construction--barrier--curb", "2": "Sky"})  # last parts, case, str keys
    np.testing.assert_array_equal(lut, [fine_id("road"), fine_id("curb"), fine_id("sky")])
    assert match_vistas({0: "Road", 1: "Sky"})[0] == "vistas-v2"  # names both sets know: v2 first
    # a v1.2 readable name makes the whole list v1.2
    label_set, lut = match_vistas({0: "Road", 1: "Lane Marking - General", 2: "Person", 3: "marking--crosswalk-zebra"})
    assert label_set == "vistas-v1.2"
    np.testing.assert_array_equal(lut, [fine_id("construction--flat--road"), fine_id("marking--discrete--ambiguous"),
                                        fine_id("human--person--individual"),
                                        fine_id("marking--discrete--crosswalk-zebra")])  # fmt: skip
    for n in (NUM_V12_TRAINED, NUM_V12_TRAINED + 1):  # unnamed v1.2 classes, with and without unlabeled
        assert match_vistas({i: f"LABEL_{i}" for i in range(n)})[0] == "vistas-v1.2"
        np.testing.assert_array_equal(vistas_lut({i: f"LABEL_{i}" for i in range(n)}), V12_TO_V2[:n])
    assert len(VISTAS_V12_NAMES) == NUM_V12_TRAINED + 1 and VISTAS_V12_NAMES[-1] == "void--unlabeled"
    with pytest.raises(ValueError, match=r"neither Mapillary Vistas v2 .* nor Vistas v1.2 .*'Lane Marking - General'"
                                         r".*not v1.2 labels, e.g. \['Wheel'\]"):
        vistas_lut({0: "Road", 1: "Lane Marking - General", 2: "Wheel"})  # one class of neither set
    with pytest.raises(ValueError, match="unnamed classes must be the 123 Vistas v2 ones or the 65"):
        vistas_lut({i: f"LABEL_{i}" for i in range(64)})


# Road classes of the v1.2 classes the 6-class remap needs (REFERENCE.md's v2 remap through V12_TO_V2)
V12_ROAD_CLASSES = {
    "Lane Marking - General": RoadClass.LANE_MARKING, "Lane Marking - Crosswalk": RoadClass.CROSSWALK,
    "Crosswalk - Plain": RoadClass.CROSSWALK, "Road": RoadClass.ROAD, "Service Lane": RoadClass.ROAD,
    "Bike Lane": RoadClass.ROAD, "Manhole": RoadClass.ROAD, "Catch Basin": RoadClass.ROAD,
    "Curb": RoadClass.OUTSIDE, "Curb Cut": RoadClass.OUTSIDE, "Sidewalk": RoadClass.OUTSIDE,
    "Terrain": RoadClass.OUTSIDE, "Car": RoadClass.MASK, "Truck": RoadClass.MASK, "Bus": RoadClass.MASK,
    "Person": RoadClass.MASK, "Bicyclist": RoadClass.MASK, "Ego Vehicle": RoadClass.MASK, "Sky": RoadClass.MASK,
    "Building": RoadClass.MASK, "Vegetation": RoadClass.MASK, "Pole": RoadClass.BACKGROUND,
    "Traffic Sign (Front)": RoadClass.BACKGROUND, "Parking": RoadClass.BACKGROUND,
}  # fmt: skip


def test_v12_remap_to_road_classes():
    from mapping.semantics.taxonomy import FINE_TO_ROAD_LUT, MOVABLE_IDS
    from mapping.semantics.vistas_v12 import V12_TO_V2, VISTAS_V12_NAMES, VISTAS_V12_READABLE, v12_id

    for readable, road in V12_ROAD_CLASSES.items():
        assert FINE_TO_ROAD_LUT[V12_TO_V2[v12_id(readable)]] == road, readable
    # every v1.2 class has a v2 counterpart, distinct, and the movable ones stay movable (dilated before masking)
    assert len(set(V12_TO_V2.tolist())) == len(VISTAS_V12_NAMES)
    movable = {n for n in VISTAS_V12_NAMES if n.split("--")[0] in ("animal", "human") or "vehicle" in n
               or n == "void--car-mount"}  # "vehicle": object--vehicle--* and void--ego-vehicle
    assert {VISTAS_V12_NAMES[i] for i in range(len(VISTAS_V12_NAMES)) if V12_TO_V2[i] in MOVABLE_IDS} == movable
    assert v12_id("marking--general") == v12_id("lane marking -  general") == v12_id("general") == 24
    assert VISTAS_V12_READABLE.index("Ego Vehicle") == 64


def test_v12_models_map_through_their_label_names(models, rng):
    road = make_segmenter(SegmenterConfig(kind="mask2former", model=models["v12_marking"], progress=False))
    assert road.label_set == "vistas-v1.2" and len(road.lut) == 65
    out = road.segment(_req(rng, 48, 80))
    assert (out == fine_id("marking--discrete--ambiguous")).all()  # its shuffled "Lane Marking - General" id
    assert (remap_to_road(out) == RoadClass.LANE_MARKING).all()
    rand = make_segmenter(SegmenterConfig(kind="mask2former", model=models["v12_random"], progress=False))
    reqs = [_two_tone(c, 48, 80) for c in ((0, 0, 0), (255, 0, 0), (0, 255, 0), (0, 0, 255))]
    labels = np.concatenate([x.ravel() for x in rand.segment_batch(reqs)])
    from mapping.semantics.vistas_v12 import V12_TO_V2

    assert len(np.unique(labels)) > 1 and set(np.unique(labels)) <= set(V12_TO_V2.tolist())
    v2 = make_segmenter(SegmenterConfig(kind="mask2former", model=models["road"], progress=False))
    assert v2.label_set == "vistas-v2"


def test_model_of_neither_label_set_is_refused(tmp_path):
    names = ("Road", "Lane Marking - General", "Wheel")
    path = _tiny_model(tmp_path / "odd", 4, False, names)
    with pytest.raises(ValueError, match=r"neither Mapillary Vistas v2 .* nor Vistas v1.2.*'Wheel'"):
        make_segmenter(SegmenterConfig(kind="mask2former", model=str(path), progress=False))


def test_road_model_maps_through_id2label(models, rng):
    seg = make_segmenter(SegmenterConfig(kind="mask2former", model=models["road"], batch_size=2, progress=False))
    reqs = [_req(rng, 48, 80), _req(rng, 48, 80), _req(rng, 40, 72)]  # two sizes: two groups
    for out, r in zip(segment_all(seg, reqs), reqs):
        assert out.shape == r.rgb.shape[:2] and out.dtype == np.uint8
        assert (out == fine_id(ROAD)).all()  # the model's road id, shuffled, came back as Vistas' road id
        assert (remap_to_road(out) == RoadClass.ROAD).all()


def _two_tone(colour, h, w):
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[:] = colour
    rgb[: h // 2] = 255 - rgb[: h // 2]
    return SegmentRequest(rgb=rgb, key=str(colour))


def test_batches_equal_single_images(models):
    # plain two-tone images: the random model gives them different maps, so a mix-up between
    # the images of a batch or across size groups would show
    reqs = [_two_tone((0, 0, 0), 48, 80), _two_tone((255, 0, 0), 40, 72), _two_tone((0, 255, 0), 48, 80)]
    batched = make_segmenter(SegmenterConfig(kind="mask2former", model=models["random"], batch_size=2, progress=False))
    single = make_segmenter(SegmenterConfig(kind="mask2former", model=models["random"], batch_size=1, progress=False))
    a, b = batched.segment_batch(reqs), [single.segment(r) for r in reqs]
    for x, y in zip(a, b):
        # batched convolutions sum in another order (~1e-7 relative): at most a tie-breaking pixel may flip
        assert (x == y).mean() > 0.999
    assert len({x.tobytes() for x in b if x.shape == (48, 80)}) == 2  # the batch of two held different maps
    assert set(np.unique(np.concatenate([x.ravel() for x in a]))) <= set(range(NUM_FINE_CLASSES))


def test_cache_keyed_by_model_and_image_path(models, rng, tmp_path):
    from mapping.semantics.mask2former import model_fingerprint

    cfg = SegmenterConfig(kind="mask2former", model=models["random"], cache_dir=str(tmp_path), progress=False)
    seg = make_segmenter(cfg)
    calls = []
    forward = seg.model.forward
    seg.model.forward = lambda *a, **k: calls.append(1) or forward(*a, **k)
    reqs = [_req(rng, 48, 80, path="samples/CAM_FRONT/a.jpg"), _req(rng, 48, 80, key="f0/CAM_BACK")]
    first = seg.segment_batch(reqs)
    assert len(calls) == 1
    folder = tmp_path / model_fingerprint(models["random"])
    np.testing.assert_array_equal(read_image(folder / "samples/CAM_FRONT/a.png", rgb=False), first[0])
    assert (folder / "_keys" / "f0_CAM_BACK.png").is_file()
    again = seg.segment_batch(reqs)  # served from the cache: no forward pass
    assert len(calls) == 1 and all((x == y).all() for x, y in zip(first, again))
    resized = seg.segment(_req(rng, 40, 72, path="samples/CAM_FRONT/a.jpg"))  # same path, other size: recomputed
    assert len(calls) == 2 and resized.shape == (40, 72)
    assert model_fingerprint(models["road"]) != model_fingerprint(models["random"])
    assert model_fingerprint("org/model", "v1") != model_fingerprint("org/model", "v2")


def test_mask2former_errors(models):
    pytest.importorskip("transformers")
    with pytest.raises(ValueError, match="segmenter.model"):
        SegmenterConfig(kind="mask2former")
    with pytest.raises(DataError, match="cannot load Mask2Former 'nobody/no-such-model'"):  # offline: fails fast
        make_segmenter(SegmenterConfig(kind="mask2former", model="nobody/no-such-model", progress=False))
    seg = make_segmenter(SegmenterConfig(kind="mask2former", model=models["random"], progress=False))
    with pytest.raises(ValueError, match="rgb of 'k' must be"):
        seg.segment(SegmentRequest(rgb=np.zeros((8, 8), np.uint8), key="k"))


def test_label_dir(tmp_path, rng):
    label = rng.integers(0, NUM_FINE_CLASSES, (16, 32), dtype=np.uint8)
    write_image(tmp_path / "labels" / "samples/CAM_FRONT/x.png", label)
    seg = make_segmenter(SegmenterConfig(kind="label_dir", label_dir=str(tmp_path / "labels")))
    assert isinstance(seg, LabelDirSegmenter) and label_relpath("samples/CAM_FRONT/x.jpg") == "samples/CAM_FRONT/x.png"
    rgb = np.zeros((16, 32, 3), np.uint8)
    np.testing.assert_array_equal(seg.segment(SegmentRequest(rgb=rgb, key="k", image_path="samples/CAM_FRONT/x.jpg")), label)
    missing = tmp_path / "labels" / "samples/CAM_BACK/y.png"
    with pytest.raises(DataError, match=f"{missing}: no precomputed label for image samples/CAM_BACK/y.jpg"):
        seg.segment(SegmentRequest(rgb=rgb, key="k", image_path="samples/CAM_BACK/y.jpg"))
    with pytest.raises(DataError, match=r"no label PNG for 1 of 2 images, e.g. .*CAM_BACK/y.png"):
        seg.check(["samples/CAM_FRONT/x.jpg", "samples/CAM_BACK/y.jpg"])
    with pytest.raises(DataError, match="label size"):
        seg.segment(SegmentRequest(rgb=np.zeros((8, 8, 3), np.uint8), key="k", image_path="samples/CAM_FRONT/x.jpg"))
    with pytest.raises(ValueError, match="needs SegmentRequest.image_path"):
        seg.segment(SegmentRequest(rgb=rgb, key="k"))
    with pytest.raises(ValueError, match="relative"):
        label_relpath("../etc/x.png")
    with pytest.raises(DataError, match="label folder not found"):
        LabelDirSegmenter(SegmenterConfig(kind="label_dir", label_dir=str(tmp_path / "none")))
    with pytest.raises(ValueError, match="segmenter.label_dir"):
        SegmenterConfig(kind="label_dir")
    with pytest.raises(ValueError, match="unknown segmenter 'sam'"):
        SegmenterConfig(kind="sam")


def test_label_dir_reads_exported_true_labels(tmp_path):
    """The nuScenes exporter's labels/ folder is a label_dir: it gives back the renderer's labels."""
    from _nuscenes_fixtures import export_tiny

    ex = export_tiny(tmp_path)
    seg = LabelDirSegmenter(SegmenterConfig(kind="label_dir", label_dir=str(ex.root / "labels")))
    frames = {f.token: f for t in ex.store.trips() for f in t.frames}
    rows = json.loads((ex.root / ex.manifest["version"] / "sample_data.json").read_text())
    checked = 0
    for sd in rows:
        frame_token, ch = ex.manifest["sample_data"][sd["token"]]
        if ch == "LIDAR_TOP":
            continue
        f = frames[frame_token]
        rgb = read_image(ex.root / sd["filename"], rgb=True)
        out = seg.segment(SegmentRequest(rgb=rgb, key=sd["token"], image_path=sd["filename"]))
        np.testing.assert_array_equal(out, read_image(ex.store.path(f.labels[ch]), rgb=False))
        checked += 1
    assert checked == sum(len(f.images) for f in frames.values())


def test_configs_compose():
    from hydra import compose, initialize_config_dir

    from _nuscenes_fixtures import CONF
    from mapping.configs import register_configs, to_dataclass
    from mapping.data.nuscenes.adapter import NuScenesConfig

    register_configs()
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=["segmenter=mask2former", "segmenter.model=org/m2f-vistas-v2", "+nuscenes=default",
                                           "nuscenes.train_scenes=/lists/train.txt", "+maptr=default",
                                           "maptr.label_store=/labels", "maptr.out_dir=/maptr"])  # fmt: skip
        from mapping.labels.export_maptr import MaptrExportConfig

        mx = to_dataclass(cfg.maptr, MaptrExportConfig)
        assert mx.data_prefix == to_dataclass(cfg.nuscenes, NuScenesConfig).dataroot and mx.min_coverage == 0.3
        seg = to_dataclass(cfg.segmenter, SegmenterConfig)
        assert (seg.kind, seg.model, seg.half) == ("mask2former", "org/m2f-vistas-v2", True)
        assert to_dataclass(cfg.nuscenes, NuScenesConfig).split_files == {"train": "/lists/train.txt"}
        cfg = compose("config", overrides=["segmenter=label_dir", "segmenter.label_dir=/labels"])
        assert to_dataclass(cfg.segmenter, SegmenterConfig).label_dir == "/labels"
