#!/usr/bin/env bash
# Sphere runs on the GPU to t = 1 with psph's defaults (adaptive H, n_ngb 250), one
# table at the end (tools/sphere_table.py): R_sph/R - 1, interior density error, the
# neighbour number's range over the run, DF fallback fraction, updates/s.
# Usage (repo root): OUT=/tmp/s RUNS="KD:C4O4:1e6 DF:C4O4:1e6 KD:C4O4:8e6" \
#     [T_RUN=120] bash tools/gpu_spheres.sh
# Each run is limited to T_RUN seconds, or to its own fourth field (KD:C4O4:8e6:240); a
# run stopped there has no summary.json and is listed as such; snapshots other than
# the last are deleted (8M: GBs each).
set -uo pipefail
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1 NUMBA_CACHE_DIR=${NUMBA_CACHE_DIR:-/tmp/nbcache}
OUT=${OUT:-/tmp/gpu_spheres}; mkdir -p "$OUT"
PY=${PY:-python3}
W=${W:-/tmp/gpu_spheres_runs}
RUNS=${RUNS:-KD:C4O4:1e6 KD:C6O4:1e6 DF:C4O4:1e6 DF:C6O4:1e6}
dirs=()
for r in $RUNS; do
    IFS=: read -r s k n lim <<< "$r"
    d=$W/sph_${n}_${s}_$k
    dirs+=("$d")
    TIMEFORMAT="$r: %R s wall"
    time timeout ${lim:-${T_RUN:-120}} $PY -m psph.run sphere --backend gpu \
        --set n_particles=$n --set scheme=$s --set kernel=$k --set progress=false \
        --set snap_dt=0.5 ${EXTRA:-} -o "$d" --overwrite > "$OUT/sph_${n}_${s}_$k.log" 2>&1
    tail -2 "$OUT/sph_${n}_${s}_$k.log"
    ls "$d"/snap_*.h5 2>/dev/null | head -n -1 | xargs -r rm -f
    cp "$d/summary.json" "$OUT/sph_${n}_${s}_$k.summary.json" 2>/dev/null
done
$PY tools/sphere_table.py "${dirs[@]}" | tee "$OUT/spheres.md"
