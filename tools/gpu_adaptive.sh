#!/usr/bin/env bash
# Adaptive smoothing length on a GPU machine, in one call (repo root):
#   1. the GPU unit tests (tests/test_gpu.py: fixed and adaptive vs numba, compile tests)
#   2. whole-driver CPU vs GPU: default sod (adaptive) KD and DF, sphere 2e4 KD C4O4
#   3. sphere, adaptive, GPU, to t = 1 at N = $SIZES for the kernels $KERNELS (KD),
#      n_ngb = $NGB: errors against the exact solution and the neighbour log
# Usage: OUT=/tmp/ga SIZES="1e6" KERNELS="C4O4 C6O4" NGB=100 bash tools/gpu_adaptive.sh [tests]
set -uo pipefail
export PYTHONPATH=$PWD PYTHONUNBUFFERED=1 NUMBA_CACHE_DIR=${NUMBA_CACHE_DIR:-/tmp/nbcache}
OUT=${OUT:-/tmp/gpu_adaptive}
W=$OUT/w
mkdir -p "$W"
SIZES=${SIZES:-1e6}
KERNELS=${KERNELS:-C4O4 C6O4}
NGB=${NGB:-100}
PY=${PY:-python3}
nvidia-smi --query-gpu=name,memory.total,clocks.sm,clocks.max.sm --format=csv,noheader
run() { echo "+ $*"; /usr/bin/time -f "  (%e s wall)" "$@" 2>&1 | grep -v "^psph: snapshot" | tail -3; }
if [ "${1:-}" = tests ]; then
    $PY -m pytest -q -p no:cacheprovider tests/test_gpu.py > $OUT/pytest_gpu.txt 2>&1
    tail -3 $OUT/pytest_gpu.txt
    P="--set progress=false"
    for s in KD DF; do
        run $PY -m psph.run sod --backend cpu $P --set scheme=$s -o $W/sod_cpu_$s --overwrite
        run $PY -m psph.run sod --backend gpu $P --set scheme=$s -o $W/sod_gpu_$s --overwrite
        $PY tools/compare_runs.py $W/sod_cpu_$s/snap_0001.h5 $W/sod_gpu_$s/snap_0001.h5
    done
    S="$P --set n_particles=20000 --set kernel=C4O4 --set scheme=KD --set t_end=0.3"
    run $PY -m psph.run sphere --backend cpu $S -o $W/sph_cpu --overwrite
    run $PY -m psph.run sphere --backend gpu $S -o $W/sph_gpu --overwrite
    $PY tools/compare_runs.py $W/sph_cpu/snap_0001.h5 $W/sph_gpu/snap_0001.h5
fi
for n in $SIZES; do
    for k in $KERNELS; do
        run $PY -m psph.run sphere --backend gpu --set progress=false --set n_particles=$n \
            --set kernel=$k --set scheme=${SCHEME:-KD} --set n_ngb=$NGB --set snap_dt=0.25 \
            -o $W/sph_${n}_${k}_${NGB} --overwrite
        rm -f $W/sph_${n}_${k}_${NGB}/snap_000[1-3].h5
    done
done
$PY - "$W" <<'PY'
import json, sys
from pathlib import Path
w = Path(sys.argv[1])
print("\n| run | backend | N | steps | wall s | updates/s | R_sph/R-1 | L1 rho xi<0.8 | L1 rho (sod) | ngb mean (min..max over time) |")
print("|---|---|---|---|---|---|---|---|---|---|")
for f in sorted(w.glob("*/summary.json")):
    s = json.loads(f.read_text()); m = s.get("metrics") or {}
    g = lambda k: (f"{m[k]:.3e}" if isinstance(m.get(k), (int, float)) else "")
    log = s.get("neighbour_log") or []
    ng = (f"{min(e['ngb_mean'] for e in log):.1f}..{max(e['ngb_mean'] for e in log):.1f} "
          f"(particle min {min(e['ngb_min'] for e in log)}, max {max(e['ngb_max'] for e in log)})") if log else ""
    ups = s['particle_updates_per_s'] or 0
    print(f"| {f.parent.name} | {s['backend']} | {s['n_particles']} | {s['steps']} | "
          f"{s['wall_s']:.1f} | {ups:.3g} | {g('R_sph_rel_err')} | {g('L1_rho_rel_xi08')} | "
          f"{g('L1_rho')} | {ng} |" + (f" FAILED {s['failed'][:80]}" if s.get('failed') else ""))
PY
$PY - "$W" <<'PY'
import json, sys
from pathlib import Path
for f in sorted(Path(sys.argv[1]).glob("sph_*/summary.json")):
    s = json.loads(f.read_text()); n = max(s["steps"], 1)
    print(f.parent.name, "ms/step:", ", ".join(f"{k} {1e3 * v / n:.1f}" for k, v in s["timers_s"].items()
                                               if k not in ("setup", "output")))
    for e in s.get("neighbour_log") or []:
        print(f"   t {e['t']:.3f} ngb {e['ngb_min']}..{e['ngb_mean']:.1f}..{e['ngb_max']}  H {e['H_min']:.4g}..{e['H_max']:.4g}")
PY
[ -f $OUT/pytest_gpu.txt ] && { echo "pytest tests/test_gpu.py:"; grep -E "passed|failed|Error" $OUT/pytest_gpu.txt | tail -12; }
