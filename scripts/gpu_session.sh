#!/usr/bin/env bash
# CUDA correctness and kernel benchmarks on a GPU machine, in two phases that match the
# two bundles of ../shared/gpu (warp first, then OR-Tools/shapely/Hydra), e.g.
#   bash scripts/gpu_session.sh kernels   (with .gpu/ = warp bundle + setup.sh)
#   bash scripts/gpu_session.sh extras    (with .gpu_extras/ = extras bundle + setup.sh)
# Logs and JSON go to $OUT (default ./gpu_out); a short table is printed last.
set -uo pipefail
phase=${1:?usage: gpu_session.sh kernels|extras|recon|train|experiments}
OUT=${OUT:-gpu_out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
have_pytest=$(python -c "import pytest" 2>/dev/null && echo 1 || echo 0)
run() { local name=$1; shift; echo "=== $name: $*"; "$@" > "$OUT/$name.log" 2>&1; local rc=$?; tail -n 25 "$OUT/$name.log"; echo "=== $name rc=$rc"; }
case $phase in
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
    run bench_train python scripts/bench_train.py --preset r50 --device cuda --batch 2 --amp --out "$OUT/bench_train.json" \
        --modes plain plain_before plain_dice mask_aware mask_aware_before
    # the model imports the warp splat kernel, so it is measured here with both bundles
    run bench_model python scripts/bench_model.py --preset r50 --device cuda --amp --breakdown --out "$OUT/bench_model.json"
    run bench_model_nobench python scripts/bench_model.py --preset r50 --device cuda --amp --no-cudnn-benchmark \
        --out "$OUT/bench_model_nobench.json"
    ;;
  experiments)  # both bundles unpacked; Tab. 2 rows on the default world with the demo's tiny-model recipe
    # The label stores are the ones recon=cpu makes (carry data/labels/<world> from a CPU run, or they
    # are built here). One probe epoch of the slowest run (mask-aware) sizes the schedule so that the
    # five runs, trained side by side on the one GPU, finish within BUDGET_S seconds.
    source .gpu_extras/setup.sh
    budget=${BUDGET_S:-400}
    common=(recon=cpu device=cuda data.num_workers=2 train.checkpoint_every=1000 train.resume=false)
    run probe python scripts/train.py "+exp=[demo,multitrip]" "${common[@]}" train.epochs=1 \
        train.name=gpu_probe train.log_dir=data/runs/gpu_probe
    epochs=$(python -c "import json; s = json.load(open('data/runs/gpu_probe/report.json'))['seconds']; \
print(max(4, min(${MAX_EPOCHS:-60}, int($budget / (2.5 * s)))))")
    echo "probe epoch ${epochs} epochs"
    for exp in gt naive_single naive_multi singletrip multitrip; do
      python scripts/train.py "+exp=[demo,$exp]" "${common[@]}" train.epochs="$epochs" train.name="gpu_$exp" \
          train.log_dir="data/runs/gpu_$exp" > "$OUT/train_$exp.log" 2>&1 &
    done
    wait
    for exp in gt naive_single naive_multi singletrip multitrip; do
      mkdir -p "$OUT/runs/$exp" && cp data/runs/gpu_$exp/report.{json,md} "$OUT/runs/$exp/" 2>/dev/null
      echo "=== $exp"; tail -n 4 "$OUT/train_$exp.log"
    done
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
