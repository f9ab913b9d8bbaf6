#!/usr/bin/env bash
# CUDA correctness and kernel benchmarks on a GPU machine, in two phases that match the
# two bundles of ../shared/gpu (warp first, then OR-Tools/shapely/Hydra), e.g.
#   bash scripts/gpu_session.sh kernels   (with .gpu/ = warp bundle + setup.sh)
#   bash scripts/gpu_session.sh extras    (with .gpu_extras/ = extras bundle + setup.sh)
# Logs and JSON go to $OUT (default ./gpu_out); a short table is printed last.
set -uo pipefail
phase=${1:?usage: gpu_session.sh kernels|extras|recon|recon21|labels21|train|experiments}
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
