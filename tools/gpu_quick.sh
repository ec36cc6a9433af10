#!/usr/bin/env bash
# One device call when device time is short: the GPU unit tests (tests/test_gpu.py,
# numba references included), the whole-driver throughput table at 16M particles
# (tools/bench_adaptive.py), the driver tests (tests/test_gpu_driver.py), each under
# its own time limit, and the sphere at 1M to t = 1 with psph's defaults (DF C4O4, DF
# C6O4, KD C6O4; tools/sphere_table.py). Everything lands in $OUT (logs, tables).
# Usage (repo root): OUT=/tmp/q [VARIANTS="adaptive-KD ..."] bash tools/gpu_quick.sh
set -uo pipefail
export PYTHONPATH=$PWD PYTHONUNBUFFERED=1 NUMBA_CACHE_DIR=${NUMBA_CACHE_DIR:-/tmp/nbcache}
OUT=${OUT:-/tmp/gpu_quick}; mkdir -p "$OUT"
PY=${PY:-python3}
VARIANTS=${VARIANTS:-adaptive-KD-lists adaptive-KD fixed-KD adaptive-DF-lists}
nvidia-smi --query-gpu=name,memory.total,clocks.sm,clocks.max.sm --format=csv,noheader
echo "== unit"
timeout ${T_UNIT:-240} $PY -m pytest -q -p no:cacheprovider -x tests/test_gpu.py > "$OUT/unit.log" 2>&1
echo "unit rc=$?"; tail -4 "$OUT/unit.log"
echo "== bench 16M"
timeout ${T_BENCH:-210} $PY tools/bench_adaptive.py --n ${BENCH_N:-16e6} --ngb 80 --t-end 0.04 \
    --variants $VARIANTS --out /tmp/ba --json "$OUT/bench.json" > "$OUT/bench.log" 2>&1
echo "bench rc=$?"; grep -A8 "^| variant" "$OUT/bench.log"
echo "== driver"
timeout ${T_DRIVER:-100} $PY -m pytest -q -p no:cacheprovider tests/test_gpu_driver.py -m "not mpi" \
    > "$OUT/driver.log" 2>&1
echo "driver rc=$?"; tail -4 "$OUT/driver.log"
if [ -n "${SPHERE:-}" ]; then
    echo "== sphere 1M, psph defaults"
    for sk in DF:C4O4 DF:C6O4 KD:C6O4; do
        s=${sk%%:*}; k=${sk##*:}
        timeout ${T_SPHERE:-100} $PY -m psph.run sphere --backend gpu --set n_particles=1000000 \
            --set scheme=$s --set kernel=$k --set progress=false -o /tmp/sph1M_${s}_$k --overwrite \
            > "$OUT/sph_${s}_$k.log" 2>&1
    done
    $PY tools/sphere_table.py /tmp/sph1M_* | tee "$OUT/sphere1M.md"
fi
