"""Inference speed and memory of the online map model (FPS at batch 1, like MapTRv2's FPS).

Inputs are synthetic: six cameras of a nuScenes-like rig, intrinsics for 1600 x 900
images and an img_aug that scales them to the input size (reference: 0.5 -> 800 x 450,
REFERENCE.md), random pixels. The baseline is the fp32 forward; `--amp` adds an
autocast run (fp16 on CUDA, bf16 on CPU) and its ratio to the baseline, measured in the
same process. `--breakdown` times backbone+neck, view transform and decoder separately
(and, on CUDA, each stage's peak memory above what was allocated when it started).

Memory, peak bytes of live tensors: on CUDA torch.cuda.max_memory_allocated, both of all
allocations (weights included) in the fp32 warm-up, which holds cuDNN's autotuning
workspaces under cudnn.benchmark, and in the timed iterations, and of one forward above
the weights and inputs; on the CPU that last number from a dispatch-mode tracker of the
storages every op creates (`LiveTensorBytes`; scratch space inside one op is not seen).
`--train-memory` adds the peak of one training forward + backward (train mode, fp32) at
--batch; `--no-cudnn-benchmark` turns the autotuning off.
`--splat twin|both` runs the LSS splat's pure-torch twin (the materialising outer product)
instead of / before the warp kernel, for its cost in the same process; `--op` first times
the splat op alone (forward + backward, twin and kernel alternating) at the preset's shapes.

    PYTHONPATH=. python scripts/bench_model.py --preset r50 --device cuda --amp --breakdown          # FPS, memory
    PYTHONPATH=. python scripts/bench_model.py --preset r50 --device cuda --op --splat both --train-memory
    PYTHONPATH=. python scripts/bench_model.py --preset tiny --device cpu --threads 1 --op --splat both  # this machine
"""

from __future__ import annotations

import argparse
import contextlib
import math
import statistics
import weakref
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

from benchmarks.harness import Phases, Stopwatch, device_name, sample_times, sync, write_json
from engine.kernels.bev_splat import _splat_bev, splat_bev
from mapping.configs import register_configs, to_dataclass
from mapping.model import MapModel, ModelConfig

CONF = Path(__file__).resolve().parents[1] / "conf"
ORIGINAL_HW = (900, 1600)  # nuScenes image size the intrinsics below belong to
DEFAULT_HW = {"tiny": (112, 200), "r18": (450, 800), "r50": (450, 800)}
SPLATS = {"kernel": splat_bev, "twin": _splat_bev}  # --splat: the warp kernel, its pure-torch twin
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


class LiveTensorBytes(TorchDispatchMode):
    """Peak bytes of the CPU tensor storages created by ops while active (forward and backward).

    Each new storage counts from the op that returns it until it is freed (a weakref
    finalizer; torch keeps one Python object per storage). Storages made before entering
    (weights, inputs) and scratch space inside a single op are not counted.
    """

    def __init__(self):
        super().__init__()
        self.live = self.peak = 0
        self._seen: set[int] = set()

    def _free(self, key: int, nbytes: int) -> None:
        self._seen.discard(key)
        self.live -= nbytes

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in tree_flatten(out)[0]:
            if isinstance(t, torch.Tensor) and t.device.type == "cpu":
                storage = t.untyped_storage()
                key, nbytes = id(storage), storage.nbytes()
                if key not in self._seen and nbytes > 0:
                    self._seen.add(key)
                    self.live += nbytes
                    weakref.finalize(storage, self._free, key, nbytes)
        self.peak = max(self.peak, self.live)
        return out


def _reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        sync(device)
        torch.cuda.reset_peak_memory_stats(device)


def _peak_mib(device: torch.device) -> float:
    return torch.cuda.max_memory_allocated(device) / 2**20


def time_forward(
    model: MapModel, inputs, device: torch.device, warmup: int, iters: int, amp_dtype, memory: dict | None = None
) -> list[float]:
    """Seconds per synchronised forward; amp_dtype None runs without autocast.

    On CUDA, `memory` receives the peak MiB of the warm-up and of the timed iterations.
    """
    amp = torch.autocast(device.type, dtype=amp_dtype or torch.float32, enabled=amp_dtype is not None)
    track = device.type == "cuda" and memory is not None

    def after_warmup() -> None:
        if track:
            memory["warmup_peak_mib"] = _peak_mib(device)
            _reset_peak(device)

    _reset_peak(device)
    with torch.inference_mode(), amp:
        times = sample_times(lambda: model(*inputs), device, warmup, iters, after_warmup)
    if track:
        memory["peak_mib"] = _peak_mib(device)
    return times


def time_graph_forward(model: MapModel, inputs, device: torch.device, warmup: int, iters: int):
    """Seconds per fp32 forward replayed from a CUDA graph (static inputs, inference mode) and the largest
    difference of its outputs to the eager forward's; or the reason the capture failed."""
    static = [x.clone() for x in inputs]
    with torch.inference_mode():
        eager = model(*static)
        side = torch.cuda.Stream(device)
        side.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(side):  # warm-up off the default stream, as torch.cuda.graphs asks
            for _ in range(3):
                model(*static)
        torch.cuda.current_stream(device).wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        try:
            with torch.cuda.graph(graph):
                out = model(*static)
        except Exception as e:  # noqa: BLE001 (report why, the other numbers stand)
            return None, f"{type(e).__name__}: {e}"
        graph.replay()
        sync(device)
        diff = max(float((a - b).abs().max()) for a, b in ((out.cls_logits, eager.cls_logits), (out.points, eager.points)))
        times = sample_times(graph.replay, device, warmup, iters)
    return times, diff


def train_peak_mib(model: MapModel, inputs, device: torch.device) -> float:
    """Peak MiB of tensors during one training forward + backward (fp32), above what was allocated
    before; on CUDA after a warm-up pass (cuDNN autotuning of the backward convolutions)."""
    model.train()
    passes = 2 if device.type == "cuda" else 1
    try:
        for i in range(passes):
            model.zero_grad(set_to_none=True)
            _reset_peak(device)
            base = torch.cuda.memory_allocated(device) if device.type == "cuda" else 0
            tracker = LiveTensorBytes() if device.type == "cpu" else None
            with tracker or contextlib.nullcontext():
                out = model(*inputs)
                heads = (out.cls_logits, out.points, out.bev_seg, out.pv_seg, out.depth_logits)
                loss = sum(t.float().mean() for t in heads)
                loss.backward()
                del out, loss
        sync(device)
        if device.type == "cuda":
            return (torch.cuda.max_memory_allocated(device) - base) / 2**20
        return tracker.peak / 2**20
    finally:
        model.zero_grad(set_to_none=True)
        model.eval()


def time_stages(
    model: MapModel, inputs, device: torch.device, warmup: int, iters: int, amp_dtype
) -> tuple[dict[str, float], dict[str, float]]:
    """Median seconds per stage, from synchronised forward hooks (they add a little overhead),
    and on CUDA each stage's median peak MiB above the memory allocated when it started."""
    stages = {
        "backbone+neck": (model.backbone, model.neck),  # (first module, last module) of the stage
        "view_transform": (model.view_transform,) * 2,
        "decoder": (model.decoder,) * 2,
    }
    phases = Phases(device, tuple(stages))  # every call recorded; the warm-up's are dropped below
    peaks: dict[str, list[float]] = {k: [] for k in stages}
    start: dict[str, tuple[object, int]] = {}
    cuda = device.type == "cuda"
    handles = []
    for name, (first, last) in stages.items():

        def pre(_m, _a, name=name):
            _reset_peak(device)
            start[name] = (phases(name).__enter__(), torch.cuda.memory_allocated(device) if cuda else 0)

        def post(_m, _a, _o, name=name):
            phase, mem0 = start[name]
            phase.__exit__(None, None, None)
            if cuda:
                peaks[name].append((torch.cuda.max_memory_allocated(device) - mem0) / 2**20)

        handles += [first.register_forward_pre_hook(pre), last.register_forward_hook(post)]
    try:
        time_forward(model, inputs, device, warmup, iters, amp_dtype)
    finally:
        for h in handles:
            h.remove()
    times = {k: statistics.median(v[warmup:]) for k, v in phases.seconds.items()}
    return times, ({k: statistics.median(v[warmup:]) for k, v in peaks.items()} if cuda else {})


def _summary(times: list[float], batch: int) -> dict[str, float]:
    q = statistics.quantiles(times, n=10, method="inclusive") if len(times) >= 2 else [times[0]] * 9
    med = statistics.median(times)
    return {"median_ms": 1e3 * med, "p10_ms": 1e3 * q[0], "p90_ms": 1e3 * q[-1], "fps": batch / med}


def _line(label: str, s: dict[str, float]) -> str:
    ms = f"median {s['median_ms']:8.2f} ms  (p10 {s['p10_ms']:.2f}, p90 {s['p90_ms']:.2f})"
    return f"{label:8s} {ms}  {s['fps']:7.2f} FPS"


def inference_peak_mib(model: MapModel, inputs, device: torch.device) -> float:
    """Peak MiB of tensors during one fp32 inference forward, above what was allocated before."""
    with torch.inference_mode():
        if device.type == "cpu":
            with LiveTensorBytes() as tracker:
                model(*inputs)
            return tracker.peak / 2**20
        _reset_peak(device)
        base = torch.cuda.memory_allocated(device)
        model(*inputs)
        sync(device)
        return (torch.cuda.max_memory_allocated(device) - base) / 2**20


def bench_splat(model: MapModel, inputs, device: torch.device, args, amp_dtype) -> dict[str, object]:
    """Timings and memory of the model with the splat currently set on its view transform."""
    res: dict[str, object] = {}
    mem: dict[str, float] = {}
    base = res["fp32"] = _summary(time_forward(model, inputs, device, args.warmup, args.iters, None, mem), args.batch)
    print(_line("fp32", base))
    if amp_dtype is not None:
        amp = _summary(time_forward(model, inputs, device, args.warmup, args.iters, amp_dtype), args.batch)
        res[str(amp_dtype).replace("torch.", "")] = amp
        print(_line(str(amp_dtype)[6:], amp) + f"  x{base['median_ms'] / amp['median_ms']:.2f} vs fp32")
    res["inference_peak_mib"] = inference_peak_mib(model, inputs, device)
    print(f"memory   inference peak {res['inference_peak_mib']:.0f} MiB above weights and inputs")
    if mem:
        res.update(warmup_peak_mib=mem["warmup_peak_mib"], timed_peak_mib=mem["peak_mib"])
        print(
            f"memory   all allocations: fp32 warm-up (cuDNN autotuning included) {mem['warmup_peak_mib']:.0f} MiB, "
            f"timed fp32 iterations {mem['peak_mib']:.0f} MiB"
        )
    if args.train_memory:
        res["train_peak_mib"] = train_peak_mib(model, inputs, device)
        print(f"memory   training forward + backward (fp32, batch {args.batch}) peak {res['train_peak_mib']:.0f} MiB")
    if args.breakdown:
        times, peaks = time_stages(model, inputs, device, args.warmup, args.iters, amp_dtype)
        res["stages_ms"] = {k: 1e3 * v for k, v in times.items()}
        mode = "autocast" if amp_dtype else "fp32"
        print("stages   " + "  ".join(f"{k} {1e3 * v:.2f} ms" for k, v in times.items()) + f"  ({mode})")
        if peaks:
            res["stages_peak_mib"] = peaks
            print("stages   peak above input " + "  ".join(f"{k} {v:.0f} MiB" for k, v in peaks.items()))
    return res


def bench_splat_op(model: MapModel, inputs, hw: tuple[int, int], device: torch.device, args) -> dict[str, object]:
    """The LSS splat alone, forward + backward, at the model's shapes and rig geometry: twin and
    kernel alternate every iteration (so load and clocks hit both alike); medians and peak MiB."""
    _, k, c2e, aug = inputs
    vt, (h, w) = model.view_transform, model.feature_shape(hw)
    b, n = k.shape[:2]
    cells = vt.splat_cells((h, w), model.feature_stride, k.float(), c2e.float(), aug.float(), hw)
    gen = torch.Generator(device).manual_seed(0)
    prob = torch.randn(*cells.shape, generator=gen, device=device).softmax(2).requires_grad_(True)
    context = torch.randn(b, n, model.cfg.view.channels, h, w, generator=gen, device=device).requires_grad_(True)
    cot = torch.randn(b, model.cfg.view.channels, *vt.splat_grid.shape, generator=gen, device=device)
    times: dict[str, list[float]] = {name: [] for name in SPLATS}
    peaks: dict[str, float] = {}
    for i in range(args.warmup + args.iters):
        for name, splat in SPLATS.items():
            tracker = LiveTensorBytes() if device.type == "cpu" and i == 0 else None
            _reset_peak(device)
            base = torch.cuda.memory_allocated(device) if device.type == "cuda" else 0
            with Stopwatch(device, sync_start=False) as sw, tracker or contextlib.nullcontext():  # synced by _reset_peak
                torch.autograd.grad(splat(prob, context, cells, vt.splat_grid.shape), (prob, context), cot)
            if i >= args.warmup:
                times[name].append(sw.seconds)
            if tracker is not None:
                peaks[name] = tracker.peak / 2**20
            elif device.type == "cuda" and i == args.warmup:
                peaks[name] = (torch.cuda.max_memory_allocated(device) - base) / 2**20
    res = {name: {"median_ms": 1e3 * statistics.median(v), "peak_mib": peaks[name]} for name, v in times.items()}
    kept = (cells >= 0).float().mean().item()
    print(
        f"splat op forward + backward, {tuple(cells.shape)} frustum points ({kept:.0%} in range), "
        f"C {context.shape[2]}, splat grid {vt.splat_grid.shape}:"
    )
    for name, r in res.items():
        print(f"  {name:6s} median {r['median_ms']:8.2f} ms  peak {r['peak_mib']:7.1f} MiB")
    print(f"  kernel / twin: time x{res['kernel']['median_ms'] / res['twin']['median_ms']:.2f}")
    return res


def main(argv: list[str] | None = None) -> dict:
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
    p.add_argument("--splat", choices=["kernel", "twin", "both"], default="kernel", help="LSS splat (both: twin first)")
    p.add_argument("--train-memory", action="store_true", help="also the peak of a training forward + backward")
    p.add_argument("--op", action="store_true", help="also time the LSS splat op alone, twin vs kernel")
    p.add_argument("--no-cudnn-benchmark", action="store_true", help="CUDA: cudnn.benchmark off (no autotuning)")
    p.add_argument("--cuda-graph", action="store_true", help="CUDA: also the fp32 forward replayed from a CUDA graph")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    p.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. model.decoder.layers=3")
    args = p.parse_args(argv)

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.device == "auto":
        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(args.device)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = not args.no_cudnn_benchmark
    hw = DEFAULT_HW.get(args.preset, (450, 800))
    hw = (args.height or hw[0], args.width or hw[1])
    torch.manual_seed(0)
    model = MapModel(load_preset(args.preset, args.overrides)).to(device).eval()
    inputs = rig_inputs(args.batch, args.cameras, hw, device)
    name = device_name(device)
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
    if args.op:
        results["splat_op"] = bench_splat_op(model, inputs, hw, device, args)
    amp_dtype = (torch.float16 if device.type == "cuda" else torch.bfloat16) if args.amp else None
    for splat in ("twin", "kernel") if args.splat == "both" else (args.splat,):
        print(f"-- LSS splat: {splat}")
        model.view_transform.splat = SPLATS[splat]
        results[f"splat_{splat}"] = bench_splat(model, inputs, device, args, amp_dtype)
    if args.splat == "both":
        twin, kern = results["splat_twin"], results["splat_kernel"]
        ratio = f"kernel vs twin: fp32 forward time x{kern['fp32']['median_ms'] / twin['fp32']['median_ms']:.2f}"
        for key, label in (("inference_peak_mib", "inference peak"), ("train_peak_mib", "training peak")):
            if key in kern:
                ratio += f", {label} {twin[key]:.0f} -> {kern[key]:.0f} MiB"
        print(ratio)
    if args.cuda_graph and device.type == "cuda":
        times, diff = time_graph_forward(model, inputs, device, args.warmup, args.iters)
        if times is None:
            print(f"CUDA graph forward: capture failed ({diff})")
            results["cuda_graph"] = {"failed": diff}
        else:
            s = _summary(times, args.batch)
            print(_line("fp32 forward, CUDA graph", s) + f"  (outputs vs eager: max |diff| {diff:.2e})")
            results["cuda_graph"] = {**s, "max_abs_diff_vs_eager": diff}
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, results)
    return results


if __name__ == "__main__":
    main()
