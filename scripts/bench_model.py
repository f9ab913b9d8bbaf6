"""Inference speed of the online map model (frames per second at batch 1, like MapTRv2's FPS).

Inputs are synthetic: six cameras of a nuScenes-like rig, intrinsics for 1600 x 900
images and an img_aug that scales them to the input size (reference: 0.5 -> 800 x 450,
REFERENCE.md), random pixels. The baseline is the fp32 forward; `--amp` adds an
autocast run (fp16 on CUDA, bf16 on CPU) and its ratio to the baseline, measured in the
same process. `--breakdown` times backbone+neck, view transform and decoder separately.

    python scripts/bench_model.py --preset r50 --device cuda --amp          # the GPU number
    python scripts/bench_model.py --preset tiny --device cpu                # this machine
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import time
from pathlib import Path

import torch

from mapping.configs import register_configs, to_dataclass
from mapping.model import MapModel, ModelConfig

CONF = Path(__file__).resolve().parents[1] / "conf"
ORIGINAL_HW = (900, 1600)  # nuScenes image size the intrinsics below belong to
DEFAULT_HW = {"tiny": (112, 200), "r18": (450, 800), "r50": (450, 800)}
# name: yaw (deg), position (m), focal length (px at 1600 x 900), nuScenes-like
RIG = (
    ("front", 0.0, (1.7, 0.0, 1.5), 1266.0),
    ("front_right", -55.0, (1.5, -0.5, 1.5), 1260.0),
    ("front_left", 55.0, (1.5, 0.5, 1.5), 1260.0),
    ("back", 180.0, (0.0, 0.0, 1.5), 800.0),
    ("back_left", 110.0, (1.0, 0.5, 1.5), 1260.0),
    ("back_right", -110.0, (1.0, -0.5, 1.5), 1260.0),
)


def load_preset(name: str, overrides: list[str]) -> ModelConfig:
    from hydra import compose, initialize_config_dir

    register_configs()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(None, overrides=[f"+model={name}", *overrides])  # the model group alone
    return to_dataclass(cfg.model, ModelConfig)


def rig_inputs(batch: int, cameras: int, hw: tuple[int, int], device: torch.device):
    """images (B, N, 3, H, W), intrinsics (of 1600 x 900), cam_to_ego, img_aug (scale to hw)."""
    if cameras > len(RIG):
        raise ValueError(f"--cameras must be <= {len(RIG)}, got {cameras}")
    ks, mats = [], []
    for _, yaw_deg, pos, f in RIG[:cameras]:
        yaw = math.radians(yaw_deg)
        c, s = math.cos(yaw), math.sin(yaw)
        ks.append(torch.tensor([[f, 0.0, ORIGINAL_HW[1] / 2], [0.0, f, ORIGINAL_HW[0] / 2], [0.0, 0.0, 1.0]]))
        t = torch.eye(4)
        t[:3, :3] = torch.tensor([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])  # OpenCV camera -> ego
        t[:3, 3] = torch.tensor(pos)
        mats.append(t)
    aug = torch.diag(torch.tensor([hw[1] / ORIGINAL_HW[1], hw[1] / ORIGINAL_HW[1], 1.0]))
    shape = (batch, cameras)
    images = torch.rand(*shape, 3, *hw, device=device)
    return (
        images,
        torch.stack(ks).expand(*shape, 3, 3).to(device),
        torch.stack(mats).expand(*shape, 4, 4).to(device),
        aug.expand(*shape, 3, 3).to(device),
    )


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_forward(model: MapModel, inputs, device: torch.device, warmup: int, iters: int, amp_dtype) -> list[float]:
    """Seconds per synchronised forward; amp_dtype None runs without autocast."""
    times = []
    amp = torch.autocast(device.type, dtype=amp_dtype or torch.float32, enabled=amp_dtype is not None)
    with torch.inference_mode(), amp:
        for i in range(warmup + iters):
            _sync(device)
            t0 = time.perf_counter()
            model(*inputs)
            _sync(device)
            if i >= warmup:
                times.append(time.perf_counter() - t0)
    return times


def time_stages(model: MapModel, inputs, device: torch.device, warmup: int, iters: int, amp_dtype) -> dict[str, float]:
    """Median seconds per stage, from synchronised forward hooks (they add a little overhead)."""
    stages = {
        "backbone+neck": (model.backbone, model.neck),  # (first module, last module) of the stage
        "view_transform": (model.view_transform,) * 2,
        "decoder": (model.decoder,) * 2,
    }
    marks: dict[str, list[float]] = {k: [] for k in stages}
    start: dict[str, float] = {}
    handles = []
    for name, (first, last) in stages.items():

        def pre(_m, _a, name=name):
            _sync(device)
            start[name] = time.perf_counter()

        def post(_m, _a, _o, name=name):
            _sync(device)
            marks[name].append(time.perf_counter() - start[name])

        handles += [first.register_forward_pre_hook(pre), last.register_forward_hook(post)]
    try:
        time_forward(model, inputs, device, warmup, iters, amp_dtype)
    finally:
        for h in handles:
            h.remove()
    return {k: statistics.median(v[warmup:]) for k, v in marks.items()}


def _summary(times: list[float], batch: int) -> dict[str, float]:
    q = statistics.quantiles(times, n=10) if len(times) >= 2 else [times[0]] * 9
    med = statistics.median(times)
    return {"median_ms": 1e3 * med, "p10_ms": 1e3 * q[0], "p90_ms": 1e3 * q[-1], "fps": batch / med}


def _line(label: str, s: dict[str, float]) -> str:
    ms = f"median {s['median_ms']:8.2f} ms  (p10 {s['p10_ms']:.2f}, p90 {s['p90_ms']:.2f})"
    return f"{label:8s} {ms}  {s['fps']:7.2f} FPS"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="r50", help="conf/model/<preset>.yaml")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1, ...")
    p.add_argument("--height", type=int, default=None, help="input height (default: preset's reference size)")
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--cameras", type=int, default=6)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--amp", action="store_true", help="also time autocast (fp16 on CUDA, bf16 on CPU)")
    p.add_argument("--breakdown", action="store_true", help="also time the stages")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    p.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. model.decoder.layers=3")
    args = p.parse_args()

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.device == "auto":
        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(args.device)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
    hw = DEFAULT_HW.get(args.preset, (450, 800))
    hw = (args.height or hw[0], args.width or hw[1])
    torch.manual_seed(0)
    model = MapModel(load_preset(args.preset, args.overrides)).to(device).eval()
    inputs = rig_inputs(args.batch, args.cameras, hw, device)
    if device.type == "cuda":
        name = torch.cuda.get_device_name(device)
    else:
        name = f"{platform.processor() or platform.machine()} ({torch.get_num_threads()} threads)"
    params = sum(p.numel() for p in model.parameters()) / 1e6
    print(
        f"model {args.preset} ({params:.1f} M params), {args.batch} x {args.cameras} x {hw[0]}x{hw[1]}, "
        f"BEV {model.bev_grid.shape}, device {name}, torch {torch.__version__}"
    )
    results: dict[str, object] = {
        "preset": args.preset,
        "device": name,
        "input": [args.batch, args.cameras, *hw],
        "torch": torch.__version__,
    }
    base = _summary(time_forward(model, inputs, device, args.warmup, args.iters, None), args.batch)
    results["fp32"] = base
    print(_line("fp32", base))
    amp_dtype = (torch.float16 if device.type == "cuda" else torch.bfloat16) if args.amp else None
    if amp_dtype is not None:
        amp = _summary(time_forward(model, inputs, device, args.warmup, args.iters, amp_dtype), args.batch)
        results[str(amp_dtype).replace("torch.", "")] = amp
        print(_line(str(amp_dtype)[6:], amp) + f"  x{base['median_ms'] / amp['median_ms']:.2f} vs fp32")
    if device.type == "cuda":
        results["peak_memory_mib"] = torch.cuda.max_memory_allocated(device) / 2**20
        print(f"peak memory {results['peak_memory_mib']:.0f} MiB")
    if args.breakdown:
        stages = time_stages(model, inputs, device, args.warmup, args.iters, amp_dtype)
        results["stages_ms"] = {k: 1e3 * v for k, v in stages.items()}
        mode = "autocast" if amp_dtype else "fp32"
        print("stages   " + "  ".join(f"{k} {1e3 * v:.2f} ms" for k, v in stages.items()) + f"  ({mode})")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
