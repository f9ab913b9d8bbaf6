#!/usr/bin/env bash
# CUDA correctness and kernel benchmarks on a GPU machine, in two phases that match the
# two bundles of ../shared/gpu (warp first, then OR-Tools/shapely/Hydra), e.g.
#   bash scripts/gpu_session.sh kernels   (with .gpu/ = warp bundle + setup.sh)
#   bash scripts/gpu_session.sh extras    (with .gpu_extras/ = extras bundle + setup.sh)
# Logs and JSON go to $OUT (default ./gpu_out); a short table is printed last.
set -uo pipefail
phase=${1:?usage: gpu_session.sh kernels|extras|recon|recon21|labels21|train|train_bench|experiments|report_warp|report}
OUT=${OUT:-gpu_out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"  # scripts/bench_* import benchmarks/ (the timing harness)
run() { local name=$1; shift; echo "=== $name: $*"; "$@" > "$OUT/$name.log" 2>&1; local rc=$?; tail -n 25 "$OUT/$name.log"; echo "=== $name rc=$rc"; }

# ---- report phases (issue 20): a report preset (PRESET, default bench_gpu) spread over GPU jobs.
# A job returns <= 8 files, so phase logs go into results.tgz, not $OUT. Sequence on a fresh machine:
#   1. report_warp  with .gpu/ (warp bundle + setup.sh; nothing else fits beside it): unpacks warp
#   2. report       with .gpu_extras/ (extras bundle + setup.sh) and .bench/ (the last job's files, if any)
#   3. report       again while the machine is warm, carrying nothing (its /tmp/site and /tmp/d are there;
#                   a lost machine starts again at 1). Calls, sizes and GPU minutes: conf/report/bench_gpu.yaml
# `report` = prepare (simulate the world; segment every trip once a label run is next: both skipped when
# present) + unpack .bench/ (label stores, checkpoints) + scripts/report.py with run_missing and a deadline (BUDGET_S of wall clock for the
# whole job, PACK_S kept for packing) + pack ($OUT: labels-*.tar.xz, runs-*.tar, results.tgz). After each
# job: unpack results.tgz in the repository root and commit docs/results/<preset>/ (summaries under runs/),
# and put $OUT's files into .bench/ for the next job. DEVICE=cpu (and PRESET=bench_smoke) runs it on a CPU;
# REPORT_OVERRIDES (e.g. "report.estimate_scale=1.5") go to every step.
report_phase() {
  local t0 preset logs left rc
  t0=$(date +%s)
  preset=${PRESET:-bench_gpu}
  export PMT_DATA_ROOT=${PMT_DATA_ROOT:-/tmp/d}
  logs="$PMT_DATA_ROOT/phase_logs/$(date +%Y%m%d-%H%M%S)"
  mkdir -p "$logs"
  step() { local name=$1; shift; echo "=== $name: $*"; "$@" > "$logs/$name.log" 2>&1; rc=$?; tail -n 15 "$logs/$name.log"; echo "=== $name rc=$rc"; }
  local over=("report=$preset" ${REPORT_OVERRIDES:-})  # REPORT_OVERRIDES: further report.* overrides of every step
  step prepare python scripts/report_session.py prepare "${over[@]}"
  [ "$rc" = 0 ] || { echo "prepare failed: see $logs/prepare.log"; tail -n 40 "$logs/prepare.log"; return 1; }
  step unpack python scripts/report_session.py unpack --archives "${ARCHIVES:-.bench}" "${over[@]}"
  left=$(( ${BUDGET_S:-540} - ($(date +%s) - t0) - ${PACK_S:-60} ))
  echo "report runs get ${left} s"
  step runs python scripts/report.py "${over[@]}" report.run_missing=true "report.deadline_s=$left"
  step pack python scripts/report_session.py pack --out "$OUT" --logs "$logs" "${over[@]}"
  python scripts/report_session.py status --claims "${over[@]}"
  cat "$logs/pack.log"
}

case $phase in
  report_warp|report) ;;
  *)
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
    have_pytest=$(python -c "import pytest" 2>/dev/null && echo 1 || echo 0)
    ;;
esac
case $phase in
  report_warp)  # warp bundle only: unpack it on this machine for the next call (report)
    source .gpu/setup.sh
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
    python -c "import warp; warp.init(); print('warp', warp.__version__)"
    ;;
  report)  # extras bundle (or a machine that has unpacked both already); DEVICE=cpu: no bundles, no GPU
    if [ "${DEVICE:-cuda}" != cpu ]; then
      [ -f .gpu_extras/setup.sh ] && source .gpu_extras/setup.sh
      [ -f .gpu_extras/setup.sh ] || { [ -d /tmp/site ] && export PYTHONPATH="/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH}"; }
      nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
    fi
    report_phase
    ;;
  kernels)
    source .gpu/setup.sh
    if [ "$have_pytest" = 1 ]; then
      run tests_kernels python -m pytest -q -p no:cacheprovider tests/test_surfel_raster.py tests/test_soft_raster.py tests/test_sim.py
    else echo "pytest not installed here: CUDA correctness comes from the benchmarks' own checks"; fi
    run bench_surfel python scripts/bench_surfel.py --device cuda --out "$OUT/bench_surfel.json"
    run bench_sim python scripts/bench_sim.py --device cuda --out "$OUT/bench_sim.json"
    run bench_soft_raster python scripts/bench_soft_raster.py --device cuda
    ;;
  recon)  # warp bundle: surfel kernels re-measured, then the reconstruction at reference scale
    source .gpu/setup.sh
    run bench_surfel python scripts/bench_surfel.py --device cuda --out "$OUT/bench_surfel.json"
    run bench_recon python scripts/bench_recon.py --device cuda --out "$OUT/bench_recon.json"
    # multi-trip pose correction (issue 17): its cost per step (it steps on the torch engine) and its registration
    # time, the same scene split into 3 trips; the default engine without it as the baseline
    run bench_recon_pose python scripts/bench_recon.py --device cuda --trips 3 --set pose_correction=true \
        --engines former --baseline pose_correction=false --out "$OUT/bench_recon_pose.json"
    ;;
  recon21)  # issue 21, warp bundle (+ .gsplat/ from scripts/pack_gsplat.py): CUDA checks, then the timings (~6 min)
    # bench_surfel: kernels vs twin (float32 / float64, both cameras), persp 800x225 and BEV timings;
    # bench_recon: fused kernels vs twins, the step engines' agreement, it/s at reference scale of the
    # graph / fused / former (baseline) engines, 8 small groups one at a time vs together;
    # bench_gsplat: gsplat's 2DGS subset built here (build seconds), images compared, fwd+bwd ratio.
    # DEVICE=cpu SMALL=1 runs the same phase on a CPU at small sizes (no bundle: the machine's own warp).
    dev=${DEVICE:-cuda}
    [ "$dev" = cuda ] && source .gpu/setup.sh
    small=${SMALL:+--small}
    run bench_surfel timeout ${SURFEL_S:-120} python scripts/bench_surfel.py --device $dev $small --out "$OUT/bench_surfel.json"
    run bench_recon timeout ${RECON_S:-200} python scripts/bench_recon.py --device $dev $small --out "$OUT/bench_recon.json"
    run bench_gsplat timeout ${GSPLAT_S:-200} python scripts/bench_gsplat.py --src .gsplat --jobs 16 $small \
        --out "$OUT/bench_gsplat.json"
    python -m benchmarks.summary "$OUT"
    ;;
  labels21)  # issue 21, both bundles (run right after a warp phase on the same machine): whole-world label
    # time, single- then multi-trip, the former path on a few groups as the baseline. WORLD: the world
    # overrides (default world=bench); the data root outside the tree (PMT_DATA_ROOT, default /tmp/d).
    dev=${DEVICE:-cuda}
    [ "$dev" = cuda ] && source .gpu_extras/setup.sh
    export PMT_DATA_ROOT=${PMT_DATA_ROOT:-/tmp/d}
    # EVAL=1 also scores both stores (Tab. 1 AP; minutes of CPU on a big world: left out of the time budget)
    run bench_labels timeout ${LABELS_S:-560} python scripts/bench_labels.py --baseline-groups ${BASELINE_GROUPS:-4} \
        ${EVAL:+--eval} --out "$OUT/bench_labels.json" -- ${WORLD:-world=bench} device=$dev ${LABELS:-labels=gpu}
    ;;
  train)  # needs both bundles unpacked (run right after a warp phase on the same machine)
    source .gpu_extras/setup.sh
    run bench_train timeout ${TRAIN_BENCH_S:-240} python scripts/bench_train.py --preset r50 --device cuda --batch 2 --amp --out "$OUT/bench_train.json" \
        --modes ${MODES:-plain plain_dice mask_aware}
    # the model imports the warp splat kernel, so it is measured here with both bundles
    run bench_model timeout ${MODEL_BENCH_S:-200} python scripts/bench_model.py --preset r50 --device cuda --amp --breakdown --splat both --train-memory \
        --out "$OUT/bench_model.json"
    [ "${NOBENCH:-0}" = 1 ] && run bench_model_nobench timeout 120 python scripts/bench_model.py --preset r50 --device cuda --amp \
        --no-cudnn-benchmark --out "$OUT/bench_model_nobench.json"
    ;;
  train_bench)  # both bundles unpacked (right after a warp phase on the same machine): issue 16's training throughput
    # Correctness on the device first (batched assignment = CP-SAT's optimum, device data path = loader path, no host
    # sync in a plain step, graphed forward = eager), then the real loop (scripts/bench_train_loop.py) on a world
    # simulated here (11 locations: ~330 training keyframes, so batches of 64 are mostly full), torch.compile in its
    # own capped process, the R50 step (scripts/bench_train.py, 6 x 450 x 800) and R50 inference FPS (with a CUDA
    # graph). DEVICE=cpu SMALL=1 runs the same phase with tiny sizes (its test on a CPU). One table is printed last.
    [ -f .gpu_extras/setup.sh ] && source .gpu_extras/setup.sh
    dev=${DEVICE:-cuda}
    # each piece's own cap, and never past TOTAL_S for the phase (one device call: 540 s, less the bundle's unpacking)
    cap() { local left=$(( ${TOTAL_S:-500} - SECONDS + phase_t0 - 5 )); [ "$left" -lt "$1" ] && echo $(( left > 1 ? left : 1 )) || echo "$1"; }
    phase_t0=$SECONDS
    export PMT_DATA_ROOT=${DATA:-/tmp/d}
    if [ "${SMALL:-0}" = 1 ]; then  # a CPU: every piece runs, the tiny model stands in for R50 (its CPU step takes minutes)
      world=(world=tiny); b=(2 2 2 2); r50=tiny; step=(--height 64 --width 128 --cameras 2 --warmup 1 --iters 2)
      fps=(--preset tiny --height 64 --width 128 --cameras 2 --warmup 1 --iters 3)
      steps=(--warmup 1 --steps 2 --chunk 1 --check-problems 20)
    else
      world=(world.locations.count=11 world.locations.val_count=1); b=(16 32 64 2); r50=r50; step=(--warmup 3 --iters 10)
      fps=(--preset r50 --warmup 5 --iters 20)
      steps=(--warmup 3 --steps 15 --chunk 5 --check-problems 200)
    fi
    run simulate timeout $(cap ${SIM_S:-120}) python scripts/simulate.py device=$dev "${world[@]}"
    wdir=$(ls -td "$PMT_DATA_ROOT"/worlds/*/ | head -n 1)
    wname=$(basename "$wdir")
    cfgs=(tiny:plain:${b[1]}:loader:eager tiny:plain:${b[1]}:device:eager tiny:plain:${b[2]}:device:eager
          tiny:plain:${b[1]}:device:graphs tiny:plain:${b[2]}:device:graphs
          tiny:plain:${b[0]}:device:eager tiny:mask_aware:${b[0]}:device:eager tiny:mask_aware:${b[2]}:device:eager
          $r50:plain:${b[3]}:device:eager $r50:mask_aware:${b[3]}:device:eager)
    run loop timeout $(cap ${LOOP_S:-240}) python scripts/bench_train_loop.py --device $dev --world-dir "$wdir" --check "${steps[@]}" \
        --out "$OUT/train_loop.json" --configs "${cfgs[@]}"
    run r50_step timeout $(cap ${R50_S:-90}) python scripts/bench_train.py --preset $r50 --device $dev --batch 2 --amp \
        --modes plain mask_aware "${step[@]}" --out "$OUT/bench_train_r50.json"
    run r50_fps timeout $(cap ${FPS_S:-60}) python scripts/bench_model.py "${fps[@]}" --device $dev --cuda-graph \
        --out "$OUT/bench_model_r50.json"
    # last: torch.compile's first compile can take minutes (capped)
    [ "${COMPILE:-1}" = 1 ] && run loop_compile timeout $(cap ${COMPILE_S:-150}) python scripts/bench_train_loop.py --device $dev \
        --world-dir "$wdir" "${steps[@]}" --out "$OUT/train_loop_compile.json" \
        --configs tiny:plain:${b[2]}:device:eager tiny:plain:${b[2]}:device:compile
    python - "$OUT" <<'PY'
import json, pathlib, sys
out = pathlib.Path(sys.argv[1])
load = lambda n: json.loads((out / n).read_text()) if (out / n).is_file() else {}
loop, comp, step, fps = load("train_loop.json"), load("train_loop_compile.json"), load("bench_train_r50.json"), load("bench_model_r50.json")
print(f"=== train_bench on {loop.get('device', step.get('device', '?'))}")
for k, v in loop.get("checks", {}).items():
    print(f"check {k}: {'ok' if v.get('ok', True) else 'FAILED'} " + json.dumps({a: b for a, b in v.items() if a != 'ok'})[:150])
rows = {**loop.get("loops", {}), **{k + " (compile run)": v for k, v in comp.get("loops", {}).items()}}
sps = {k: v.get("samples_per_s") for k, v in rows.items() if "error" not in v}
print("| configuration | samples/s | step ms | note |")
print("|---|---|---|---|")
for k, v in rows.items():
    b = int(k.split(":")[2])
    if "error" in v:
        print(f"| {k} | - | - | {v['error'][:70]} |")
    else:
        note = " ".join(x for x in ("partial (cut by its cap)" if v.get("partial") else "",
                                   f"left to host {v['left_to_host']}" if v.get("left_to_host") else "",
                                   f"graphs {v['graphs'][:40]}" if v.get("graphs") else "") if x)
        print(f"| {k} | {v['samples_per_s']:.0f} | {1e3 * b / v['samples_per_s']:.1f} | {note} |")
def ratio(a, b):
    return f"{sps[b] / sps[a]:.2f}x" if sps.get(a) and sps.get(b) else "-"
names = list(rows)
for bsz in sorted({k.split(":")[2] for k in names if ":mask_aware:" in k}):
    pre = f"{names[0].split(':')[0]}"
    for p in ("tiny", "r50"):
        plain, masked = f"{p}:plain:{bsz}:device:eager", f"{p}:mask_aware:{bsz}:device:eager"
        if plain in sps and masked in sps:
            print(f"{p} mask-aware / plain step, batch {bsz} (loop): {ratio(masked, plain)}")
if step.get("median_s"):
    m = step["median_s"]
    print(f"{step.get('args', {}).get('preset', 'r50')} step batch 2 (bench_train): plain {1e3 * m['plain']['total']:.1f} ms, mask-aware "
          f"{1e3 * m['mask_aware']['total']:.1f} ms, ratio {m['mask_aware']['total'] / m['plain']['total']:.2f}x")
k = fps.get("splat_kernel", {}).get("fp32", {})
g = fps.get("cuda_graph", {})
if k:
    print(f"R50 inference fp32: eager {k['fps']:.1f} FPS ({k['median_ms']:.1f} ms)" +
          (f", CUDA graph {g['fps']:.1f} FPS ({g['median_ms']:.1f} ms, max |diff| {g['max_abs_diff_vs_eager']:.1e})" if "fps" in g
           else f", CUDA graph: {g.get('failed', 'not run')}"))
PY
    ;;
  experiments)  # both bundles unpacked; Tab. 2 / Tab. 3 rows on the default world with the demo's tiny-model recipe
    # The world is simulated here (device=cuda) if missing; the label stores are the ones recon=cpu makes
    # (carry data/labels/<world>/{single,multi}_trip-* and data/segmentations/<world> from a CPU run, or they
    # are built here). One probe epoch of the slowest run (mask-aware multi-trip, alone) sizes the schedule
    # so that the runs, trained side by side on the one GPU, finish within BUDGET_S seconds (FACTOR: assumed
    # slow-down of a run among the others). Every run checkpoints each epoch: one cut short resumes when
    # the phase is started again on the same machine (RESUME=1 skips the simulation and the probe;
    # EPOCHS=n skips the probe and trains n epochs). The device tool returns only a few files per call,
    # so the runs' reports and logs come back as one archive, $OUT/experiments_s<seed>.tgz.
    source .gpu_extras/setup.sh
    budget=${BUDGET_S:-400}
    factor=${FACTOR:-3}
    exps=(${EXPS:-demo naive_multi multitrip ablation/r2_tau30 ablation/r3_render_dir ablation/r4_pv_seg singletrip})
    common=(recon=cpu device=${DEVICE:-cuda} data.num_workers=2 train.checkpoint_every=1 seed=${SEED:-0})
    mkdir -p data/runs
    if [ "${RESUME:-0}" != 1 ]; then
      run simulate python scripts/simulate.py device=cuda
    fi
    if [ -n "${EPOCHS:-}" ]; then
      echo "$EPOCHS" > data/runs/gpu_epochs.txt
    elif [ "${RESUME:-0}" != 1 ]; then
      run probe timeout 150 python scripts/train.py "+exp=[demo,multitrip]" "${common[@]}" train.epochs=1 \
          train.resume=false train.name=gpu_probe train.log_dir=data/runs/gpu_probe
      python -c "import json; s = json.load(open('data/runs/gpu_probe/report.json'))['seconds']; \
print(max(${MIN_EPOCHS:-4}, min(${MAX_EPOCHS:-60}, int($budget / ($factor * s)))))" > data/runs/gpu_epochs.txt || exit 1
    fi
    epochs=$(cat data/runs/gpu_epochs.txt)
    echo "schedule: ${epochs} epochs for ${#exps[@]} runs side by side"
    for exp in "${exps[@]}"; do
      name=gpu_${exp##*/}_s${SEED:-0}
      [ "$exp" = demo ] && spec=demo || spec="[demo,$exp]"
      timeout $((budget + 60)) python scripts/train.py "+exp=$spec" "${common[@]}" train.epochs="$epochs" \
          train.name="$name" train.log_dir="data/runs/$name" hydra.run.dir="data/runs/$name/hydra" > "$OUT/train_$name.log" 2>&1 &
    done
    wait
    for exp in "${exps[@]}"; do
      name=gpu_${exp##*/}_s${SEED:-0}
      mkdir -p "$OUT/runs/$name" && cp data/runs/$name/report.{json,md} "$OUT/runs/$name/" 2>/dev/null
      mv "$OUT/train_$name.log" "$OUT/runs/$name/train.log"
      echo "=== $name"; tail -n 3 "$OUT/runs/$name/train.log"
    done
    python - "$OUT/runs" <<'PY'
import pathlib, sys
from mapping.data.io import DataError
from mapping.report.collect import read_train_result
for folder in sorted(p.parent for p in pathlib.Path(sys.argv[1]).glob("*/report.json")):
    try:
        r = read_train_result(folder)
    except DataError as e:
        print(folder.name, e)
        continue
    aps = " ".join(f"{mode} {100 * a.mean:.1f} (" + "/".join(f"{100 * v:.1f}" for v in a.per_class.values()) + ")"
                   for mode, a in (("full", r.full), ("observed", r.observed)) if a is not None)
    print(folder.name, r.train_samples, r.steps, f"{r.seconds:.0f}s", f"{r.step_seconds * 1e3:.0f}ms", aps)
PY
    tar czf "$OUT/experiments_s${SEED:-0}.tgz" -C "$OUT" runs && rm -rf "$OUT/runs"
    ;;
  extras)
    source .gpu_extras/setup.sh
    if [ "$have_pytest" = 1 ]; then
      run tests_extras python -m pytest -q -p no:cacheprovider tests/test_geometry.py tests/test_assign.py tests/test_losses_raster.py
    fi
    run bench_model python scripts/bench_model.py --preset r50 --device cuda --amp --breakdown --out "$OUT/bench_model.json"
    run bench_geometry python scripts/bench_geometry.py --device cuda
    ;;
esac
