"""Online map model: presets, shapes, gradients, LSS geometry, weight loading, determinism."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf.errors import ConfigKeyError

from engine.kernels.bev_splat import _splat_bev, splat_bev
from mapping.configs import register_configs, to_dataclass
from mapping.conventions import model_bev_grid, normalize_points
from mapping.model import DepthBins, MapModel, ModelConfig
from mapping.model.backbone import ResNet, load_torchvision_state_dict
from mapping.model.config import BackboneConfig
from mapping.model.decoder import MapDecoder, PointSamplingAttention, points_to_grid
from mapping.model.neck import FPN
from mapping.model.view_transform import bev_cells, frustum_points

CONF = Path(__file__).resolve().parents[1] / "conf"


def preset(name: str, *overrides: str) -> ModelConfig:
    register_configs()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        # The model group alone: the root's other groups register their schemas elsewhere.
        cfg = compose(None, overrides=[f"+model={name}", *overrides])
    return to_dataclass(cfg.model, ModelConfig)


def rig(b: int, n: int, hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Intrinsics and cam_to_ego of n level cameras 1.6 m high, evenly spread in yaw."""
    h, w = hw
    k = torch.tensor([[0.8 * w, 0.0, w / 2], [0.0, 0.8 * w, h / 2], [0.0, 0.0, 1.0]])
    mats = []
    for i in range(n):
        yaw = 2 * math.pi * i / n
        c, s = math.cos(yaw), math.sin(yaw)
        t = torch.eye(4)
        # OpenCV camera: x right, y down, z forward -> ego columns.
        t[:3, :3] = torch.tensor([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])
        t[:3, 3] = torch.tensor([c, s, 1.6])
        mats.append(t)
    return k.expand(b, n, 3, 3).clone(), torch.stack(mats).expand(b, n, 4, 4).clone()


def tiny_inputs(b=2, n=3, hw=(64, 96), seed=0):
    g = torch.Generator().manual_seed(seed)
    k, c2e = rig(b, n, hw)
    return torch.rand(b, n, 3, *hw, generator=g), k, c2e


# ---------------------------------------------------------------- configs


@pytest.mark.parametrize("name", ["tiny", "r18", "r50"])
def test_presets_compose_and_build(name):
    cfg = preset(name)
    assert isinstance(cfg.neck.in_stages, tuple) and isinstance(cfg.view.depth_bins, tuple)
    model = MapModel(cfg)
    assert model.bev_grid == model_bev_grid(cfg.view.bev_resolution)
    if name == "r50":
        # MapTRv2 R50: 200 x 100 BEV at 0.3 m, 68 depth bins, C5 at stride 32, 50 x 20 queries.
        assert model.bev_grid.shape == (200, 100)
        assert model.depth_bins.num_bins == 68 and model.feature_stride == 32
        assert (cfg.decoder.num_queries, cfg.decoder.num_points, cfg.decoder.layers) == (50, 20, 6)
        assert model.backbone.out_channels == [2048]


def test_misspelt_or_inconsistent_config_fails():
    with pytest.raises(ConfigCompositionException, match="layerz"):
        preset("tiny", "model.backbone.layerz=[1,1,1,1]")
    with pytest.raises(ConfigKeyError, match="layerz"):
        to_dataclass({"backbone": {"layerz": [1, 1, 1, 1]}}, ModelConfig)
    with pytest.raises(ValueError, match="embed_dims"):
        preset("tiny", "model.decoder.embed_dims=32")
    with pytest.raises(ValueError, match="weights"):
        preset("tiny", "model.backbone.frozen_bn=true")


# ---------------------------------------------------------------- model


def test_tiny_forward_shapes():
    torch.manual_seed(0)
    cfg = preset("tiny")
    model = MapModel(cfg).eval()
    images, k, c2e = tiny_inputs(b=2, n=3, hw=(60, 90))  # not a multiple of 32: padded inside
    with torch.no_grad():
        out = model(images, k, c2e)
    nl, q, npts, d = cfg.decoder.layers, cfg.decoder.num_queries, cfg.decoder.num_points, model.depth_bins.num_bins
    h, w = model.feature_shape((60, 90))
    assert (h, w) == (8, 12)  # padded to 64 x 96, stride 8
    assert out.cls_logits.shape == (nl, 2, q, 3)
    assert out.points.shape == (nl, 2, q, npts, 2)
    assert out.bev_seg.shape == (2, 3, *model.bev_grid.shape) == (2, 3, 100, 50)
    assert out.pv_seg.shape == (2, 3, 3, h, w)
    assert out.depth_logits.shape == (2, 3, d, h, w) and out.depth_bins == DepthBins(1.0, 35.0, 2.0)
    assert out.feature_stride == 8 and out.num_layers == nl
    assert out.points.min() >= 0 and out.points.max() <= 1
    for t in (out.cls_logits, out.points, out.bev_seg, out.pv_seg, out.depth_logits):
        assert torch.isfinite(t).all()
    # Refinement: every layer moves the points of the previous one.
    assert (out.points[1] - out.points[0]).abs().max() > 0


def test_input_validation_names_the_argument():
    model = MapModel(preset("tiny")).eval()
    images, k, c2e = tiny_inputs()
    with pytest.raises(ValueError, match="intrinsics"):
        model(images, k[:, :, :2], c2e)
    with pytest.raises(ValueError, match="img_aug"):
        model(images, k, c2e, torch.eye(3).expand(1, 3, 3, 3))
    with pytest.raises(TypeError, match="images"):
        model((images * 255).to(torch.uint8), k, c2e)


def test_gradients_reach_every_parameter_group():
    torch.manual_seed(0)
    model = MapModel(preset("tiny")).train()
    # The point branches start with a zero last layer (first prediction = reference), which
    # blocks the gradient to their hidden layers at step 0; give them weights so every
    # parameter can be checked.
    for branch in model.decoder.reg_branches:
        torch.nn.init.normal_(branch[-1].weight, std=1e-2)
    images, k, c2e = tiny_inputs()
    out = model(images, k, c2e)
    g = torch.Generator().manual_seed(1)
    fields = (out.cls_logits, out.points, out.bev_seg, out.pv_seg, out.depth_logits)
    loss = sum((t * torch.randn(t.shape, generator=g)).sum() for t in fields)
    loss.backward()
    groups = {"backbone", "neck", "view_transform", "bev_seg_head", "pv_seg_head", "decoder"}
    seen = set()
    for name, p in model.named_parameters():
        assert p.requires_grad, name
        assert p.grad is not None, f"no gradient reaches {name}"
        assert torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, f"zero gradient at {name}"
        seen.add(name.split(".")[0])
    assert seen == groups


def test_determinism_under_seed():
    images, k, c2e = tiny_inputs()
    outs = []
    for _ in range(2):
        torch.manual_seed(123)
        model = MapModel(preset("tiny")).eval()
        with torch.no_grad():
            outs.append(model(images, k, c2e))
    for f in ("cls_logits", "points", "bev_seg", "pv_seg", "depth_logits"):
        assert torch.equal(getattr(outs[0], f), getattr(outs[1], f)), f
    torch.manual_seed(124)
    other = MapModel(preset("tiny")).eval()
    with torch.no_grad():
        assert not torch.equal(other(images, k, c2e).points, outs[0].points)


def test_autocast_forward_is_finite():
    # CPU autocast (bfloat16) exercises the same mixed-precision path as fp16 on CUDA.
    model = MapModel(preset("tiny")).eval()
    images, k, c2e = tiny_inputs()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(images, k, c2e)
    assert out.points.dtype == torch.float32 and out.cls_logits.dtype == torch.float32
    assert torch.isfinite(out.points).all() and torch.isfinite(out.bev_seg.float()).all()


@pytest.mark.slow
def test_r50_forward_at_reference_size():
    model = MapModel(preset("r50")).eval()
    k, c2e = rig(1, 6, (450, 800))
    with torch.no_grad():
        out = model(torch.rand(1, 6, 3, 450, 800), k, c2e)
    assert out.points.shape == (6, 1, 50, 20, 2) and out.bev_seg.shape == (1, 3, 200, 100)
    assert out.depth_logits.shape == (1, 6, 68, 15, 25)  # 450 padded to 480, stride 32


# ---------------------------------------------------------------- backbone and neck


def _save_with_classifier(module: ResNet, path: Path) -> None:
    state = dict(module.state_dict())
    state["fc.weight"] = torch.zeros(10, module.stage_channels[-1])
    state["fc.bias"] = torch.zeros(10)
    torch.save(state, path)


def test_state_dict_loading_roundtrip_and_errors(tmp_path):
    cfg = BackboneConfig("basic", (1, 1, 1, 1), (8, 16, 16, 32), 8)
    torch.manual_seed(0)
    src = ResNet(cfg, out_stages=(3, 4))
    with torch.no_grad():
        for b in src.modules():
            if isinstance(b, torch.nn.BatchNorm2d):
                b.running_mean.uniform_(-1, 1)  # buffers must travel too
    path = tmp_path / "resnet.pth"
    _save_with_classifier(src, path)
    torch.manual_seed(1)
    dst = ResNet(BackboneConfig(**{**cfg.__dict__, "weights": str(path)}), out_stages=(3, 4))
    for (n1, t1), (n2, t2) in zip(src.state_dict().items(), dst.state_dict().items()):
        assert n1 == n2 and torch.equal(t1, t2), n1
    # A model that stops at stage 3 ignores the stage-4 keys of the file.
    ResNet(BackboneConfig(**{**cfg.__dict__, "weights": str(path)}), out_stages=(3,))

    state = torch.load(path, weights_only=True)
    state["layer1.0.conv_1.weight"] = state.pop("layer1.0.conv1.weight")
    torch.save(state, tmp_path / "renamed.pth")
    both = r"missing keys \['layer1\.0\.conv1\.weight'\].*unexpected keys \['layer1\.0\.conv_1\.weight'\]"
    with pytest.raises(ValueError, match=both):
        load_torchvision_state_dict(dst, tmp_path / "renamed.pth")
    state = torch.load(path, weights_only=True)
    state["layer2.0.conv1.weight"] = state["layer2.0.conv1.weight"][:, :4]
    torch.save(state, tmp_path / "shape.pth")
    with pytest.raises(ValueError, match="layer2.0.conv1.weight has shape"):
        load_torchvision_state_dict(dst, tmp_path / "shape.pth")
    with pytest.raises(ValueError, match="no such file"):
        load_torchvision_state_dict(dst, tmp_path / "absent.pth")


@pytest.mark.parametrize(
    "block,layers,keys,probe",
    [
        ("basic", (2, 2, 2, 2), 120, ["layer2.0.downsample.1.running_var", "layer4.1.bn2.weight"]),
        ("bottleneck", (3, 4, 6, 3), 318, ["layer1.0.downsample.0.weight", "layer4.2.bn3.num_batches_tracked"]),
    ],
)
def test_state_dict_names_match_torchvision(block, layers, keys, probe):
    # torchvision's resnet18 / resnet50 state dicts hold 122 / 320 entries, 2 of them fc.*.
    sd = ResNet(BackboneConfig(block, layers), out_stages=(1, 2, 3, 4)).state_dict()
    assert len(sd) == keys and all(p in sd for p in probe)
    assert tuple(sd["conv1.weight"].shape) == (64, 3, 7, 7)
    if block == "bottleneck":
        assert tuple(sd["layer2.0.conv2.weight"].shape) == (128, 128, 3, 3)  # stride on the 3x3 ("v1.5")


def test_frozen_stages_and_bn(tmp_path):
    cfg = BackboneConfig("basic", (1, 1, 1, 1), (8, 16, 16, 32), 8)
    path = tmp_path / "w.pth"
    _save_with_classifier(ResNet(cfg, out_stages=(4,)), path)
    frozen = BackboneConfig(**{**cfg.__dict__, "weights": str(path), "frozen_stages": 1, "frozen_bn": True})
    net = ResNet(frozen, out_stages=(4,))
    net.train()
    trainable = {n for n, p in net.named_parameters() if p.requires_grad}
    # Stem and stage 1 frozen; elsewhere only the convs train (BN affine fixed).
    convs = [n for n, m in net.named_modules() if isinstance(m, torch.nn.Conv2d)]
    expected = {n for n in convs if not n.startswith(("conv1", "layer1"))}
    assert trainable == {f"{n}.weight" for n in expected}
    before = net.layer3[0].bn1.running_mean.clone()
    net(torch.rand(2, 3, 64, 64))
    assert all(not m.training for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d))
    assert torch.equal(before, net.layer3[0].bn1.running_mean)


@pytest.mark.parametrize("num_outs", [1, 2])
def test_fpn_levels(num_outs):
    fpn = FPN([8, 16, 32], 12, num_outs)
    feats = [torch.rand(2, 8, 15, 25), torch.rand(2, 16, 8, 13), torch.rand(2, 32, 4, 7)]  # odd sizes
    outs = fpn(feats)
    assert [tuple(o.shape) for o in outs] == [(2, 12, 15, 25), (2, 12, 8, 13)][:num_outs]
    outs[0].sum().backward()
    assert fpn.lateral_convs[2].weight.grad.abs().sum() > 0  # the coarsest input reaches the finest output


# ---------------------------------------------------------------- LSS geometry


def test_depth_bins():
    bins = DepthBins(1.0, 35.0, 0.5)
    assert bins.num_bins == 68
    assert torch.allclose(bins.centres()[:2], torch.tensor([1.25, 1.75]))
    idx = bins.index(torch.tensor([0.99, 1.0, 1.49, 1.5, 34.99, 35.0, float("nan"), 0.0]))
    assert idx.tolist() == [-1, 0, 0, 1, 67, -1, -1, -1]


def test_frustum_points_reproject_to_their_pixels(rng):
    b, n, stride, hw = 1, 2, 8, (4, 6)
    k, c2e = rig(b, n, (32, 48))
    k = k.double()
    c2e = c2e.double()
    # Augmentation: scale 0.5, shift by (3, -2) px, mirror x on camera 1.
    aug = torch.eye(3, dtype=torch.float64).repeat(b, n, 1, 1)
    aug[..., :2, :2] *= 0.5
    aug[..., 0, 2], aug[..., 1, 2] = 3.0, -2.0
    aug[0, 1, 0, 0], aug[0, 1, 0, 2] = -0.5, 40.0
    bins = DepthBins(2.0, 10.0, 2.0)
    pts = frustum_points(hw, stride, bins, k, c2e, aug)  # (B, N, D, h, w, 3)
    ego_to_cam = torch.linalg.inv(c2e)
    cam = torch.einsum("bnij,bndhwj->bndhwi", ego_to_cam[..., :3, :3], pts) + ego_to_cam[..., None, None, None, :3, 3]
    pix = torch.einsum("bnij,bndhwj->bndhwi", aug @ k, cam)
    uv = pix[..., :2] / pix[..., 2:]
    v, u = torch.meshgrid((torch.arange(hw[0]) + 0.5) * stride, (torch.arange(hw[1]) + 0.5) * stride, indexing="ij")
    assert torch.allclose(uv[..., 0], u.double().expand_as(uv[..., 0]), atol=1e-9)
    assert torch.allclose(uv[..., 1], v.double().expand_as(uv[..., 1]), atol=1e-9)
    assert torch.allclose(cam[..., 2], bins.centres().double().view(1, 1, -1, 1, 1).expand_as(cam[..., 2]), atol=1e-9)


def test_splat_puts_a_known_point_into_its_bev_cell():
    # One forward-looking camera at ego (0.3, 2.1, 0): OpenCV z -> ego x, x -> -y, y -> -z.
    grid = model_bev_grid(0.6)
    stride, hw = 16, (5, 7)
    i, j = 2, 3
    k = torch.tensor([[100.0, 0.0, (j + 0.5) * stride], [0.0, 100.0, (i + 0.5) * stride], [0.0, 0.0, 1.0]])
    k = k.view(1, 1, 3, 3)
    c2e = torch.eye(4)
    c2e[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    c2e[:3, 3] = torch.tensor([0.3, 2.1, 0.0])
    c2e = c2e.view(1, 1, 4, 4)
    bins = DepthBins(1.0, 35.0, 2.0)
    kbin = 5  # centre 12 m: the principal ray of cell (i, j) reaches ego (12.3, 2.1, 0)
    pts = frustum_points(hw, stride, bins, k, c2e, torch.eye(3).view(1, 1, 3, 3))
    assert torch.allclose(pts[0, 0, kbin, i, j], torch.tensor([12.3, 2.1, 0.0]), atol=1e-5)
    cells = bev_cells(pts, grid, (-2.0, 2.0))
    prob = torch.zeros(1, 1, bins.num_bins, *hw)
    prob[0, 0, kbin, i, j] = 0.75
    context = torch.zeros(1, 1, 2, *hw)
    context[0, 0, :, i, j] = torch.tensor([2.0, -1.0])
    bev = splat_bev(prob, context, cells, grid.shape)
    row, col = np.floor(grid.xy_to_pixel(np.array([12.3, 2.1]))).astype(int)
    assert (row, col) == (29, 21)
    expected = torch.zeros(1, 2, *grid.shape)
    expected[0, :, row, col] = torch.tensor([1.5, -0.75])
    assert torch.allclose(bev, expected)
    # Out of range (z) and behind-the-range points are dropped.
    assert bev_cells(torch.tensor([[12.3, 2.1, 2.5], [31.0, 0.0, 0.0]]), grid, (-2.0, 2.0)).tolist() == [-1, -1]


def test_model_with_splat_kernel_matches_the_materialising_splat():
    # The warp splat against the outer-product + index_add_ it replaced (its twin), through
    # the whole tiny model: outputs and every parameter's gradient (the kernel's own values
    # and gradients: tests/test_bev_splat.py).
    torch.manual_seed(0)
    model = MapModel(preset("tiny")).eval()  # eval: no dropout, BN of running statistics
    images, k, c2e = tiny_inputs(b=1, n=2)  # batches of several samples: tests/test_bev_splat.py
    runs = []
    for splat in (splat_bev, _splat_bev):
        model.view_transform.splat = splat
        model.zero_grad(set_to_none=True)
        out = model(images, k, c2e)
        # no depth_logits term: the depth branch then learns through the splat alone
        (out.points.sum() + out.cls_logits.sum() + out.bev_seg.square().mean()).backward()
        runs.append((out, {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}))
    (out, grads), (ref, ref_grads) = runs
    assert grads.keys() == ref_grads.keys()
    depth_head = f"view_transform.depth_net.depth_conv.{len(model.view_transform.depth_net.depth_conv) - 1}.weight"
    assert ref_grads[depth_head].abs().max() > 0 and out.bev_seg.abs().max() > 0
    # float32, the same BEV sums in another order: rounding of ~1e-7 relative, amplified a
    # little through the BEV encoder and the decoder.
    for name in ("bev_seg", "points", "cls_logits", "depth_logits"):
        torch.testing.assert_close(getattr(out, name), getattr(ref, name), rtol=1e-4, atol=1e-5, msg=name)
    for name, g in grads.items():
        scale = ref_grads[name].abs().max().item()
        torch.testing.assert_close(g, ref_grads[name], rtol=1e-3, atol=1e-4 * scale + 1e-12, msg=name)


def test_points_to_grid_samples_the_cell_of_a_point():
    grid = model_bev_grid(0.6)
    feat = torch.zeros(1, 1, *grid.shape)
    r, c = 17, 41
    feat[0, 0, r, c] = 1.0
    xy = grid.pixel_to_xy(np.array([r + 0.5, c + 0.5]))
    uv = torch.tensor(normalize_points(xy, grid), dtype=torch.float32)
    val = F.grid_sample(feat, points_to_grid(uv).view(1, 1, 1, 2), align_corners=False)
    assert torch.allclose(val, torch.ones(()))
    # Ahead of the ego (u > 0.5) is the top half of the raster, left (v > 0.5) the left half.
    g = points_to_grid(torch.tensor([0.9, 0.8]))
    assert g[1] < 0 and g[0] < 0


# ---------------------------------------------------------------- decoder


def test_sampling_attention_reads_the_bev_at_the_reference():
    # Identity projections and zero offsets: the output is the query plus the bilinear BEV
    # value at the reference point, per head's channel slice.
    attn = PointSamplingAttention(embed_dims=4, heads=2, points=3, dropout=0.0).eval()
    with torch.no_grad():
        for lin in (attn.value_proj, attn.output_proj):
            lin.weight.copy_(torch.eye(4))
        attn.sampling_offsets.bias.zero_()
    grid = model_bev_grid(0.6)
    bev = torch.randn(1, 4, *grid.shape, generator=torch.Generator().manual_seed(0))
    rc = np.array([[10.5, 20.5], [77.5, 3.5], [50.0, 25.0]])  # two cell centres, one cell corner
    uv = torch.tensor(normalize_points(grid.pixel_to_xy(rc), grid), dtype=torch.float32)[None]
    query = torch.randn(1, 3, 4)
    out = attn(query, torch.zeros_like(query), uv, bev)
    assert torch.allclose(out[0, 0] - query[0, 0], bev[0, :, 10, 20], atol=1e-5)
    assert torch.allclose(out[0, 1] - query[0, 1], bev[0, :, 77, 3], atol=1e-5)
    corner = bev[0, :, 49:51, 24:26].mean(dim=(1, 2))  # bilinear at the shared corner of 4 cells
    assert torch.allclose(out[0, 2] - query[0, 2], corner, atol=1e-5)


@pytest.mark.parametrize("decoupled", [True, False])
def test_decoder_refinement(decoupled):
    cfg = preset("tiny", f"model.decoder.decoupled_attention={str(decoupled).lower()}").decoder
    torch.manual_seed(0)
    dec = MapDecoder(cfg, num_classes=3).eval()
    bev = torch.randn(2, cfg.embed_dims, 20, 10)
    logits, points = dec(bev)
    assert logits.shape == (cfg.layers, 2, cfg.num_queries, 3)
    assert points.shape == (cfg.layers, 2, cfg.num_queries, cfg.num_points, 2)
    # Zero-initialised point branches: layer 0 predicts exactly the initial reference points.
    pos = (dec.instance_embedding.weight[:, None] + dec.point_embedding.weight[None])[..., : cfg.embed_dims]
    assert torch.allclose(points[0, 0], dec.reference_points(pos).sigmoid(), atol=1e-6)
    # Each layer refines a detached reference: layer 1's points get no gradient from layer 0's branch.
    for branch in dec.reg_branches:
        torch.nn.init.normal_(branch[-1].weight, std=0.1)
    _, points = dec(bev)
    grads = torch.autograd.grad(points[1].sum(), [dec.reg_branches[0][-1].weight, dec.reg_branches[1][-1].weight])
    assert torch.count_nonzero(grads[0]) == 0 and grads[1].abs().sum() > 0


def test_self_attention_equals_multihead_attention():
    # the decoder's fused self-attention reads nn.MultiheadAttention's parameters: same values, and the same
    # gradients for them (no dropout here: its random draws differ)
    from mapping.model.decoder import self_attention

    torch.manual_seed(0)
    mha = torch.nn.MultiheadAttention(32, 4, dropout=0.0, batch_first=True)
    x, pos = torch.randn(3, 6, 32), torch.randn(3, 6, 32)
    ref = mha(x + pos, x + pos, x, need_weights=False)[0]
    got = self_attention(mha, x + pos, x)
    torch.testing.assert_close(got, ref, atol=1e-6, rtol=1e-5)
    cot = torch.randn_like(ref)
    g_ref = torch.autograd.grad(ref, [mha.in_proj_weight, mha.out_proj.weight], cot)
    g_got = torch.autograd.grad(got, [mha.in_proj_weight, mha.out_proj.weight], cot)
    for a, b in zip(g_got, g_ref):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)
