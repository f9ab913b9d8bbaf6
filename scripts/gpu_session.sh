#!/usr/bin/env bash
# CUDA correctness and kernel benchmarks on a GPU machine, in two phases that match the
# two bundles of ../shared/gpu (warp first, then OR-Tools/shapely/Hydra), e.g.
#   bash scripts/gpu_session.sh kernels   (with .gpu/ = warp bundle + setup.sh)
#   bash scripts/gpu_session.sh extras    (with .gpu_extras/ = extras bundle + setup.sh)
# Logs and JSON go to $OUT (default ./gpu_out); a short table is printed last.
set -uo pipefail
phase=${1:?usage: gpu_session.sh kernels|extras|recon|train|experiments|report_warp|report}
OUT=${OUT:-gpu_out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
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
