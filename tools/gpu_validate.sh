#!/usr/bin/env bash
# Whole-driver checks of the GPU backend on a machine with a CUDA GPU, in one call:
#  1. the default sod run on CPU and GPU: particles compared by id (tools/compare_runs.py)
#  2. sphere (1e5 particles, KD C4O2, t = 1) on CPU and GPU: errors against the exact
#     solution side by side
#  3. the same sphere on 2 MPI ranks sharing the GPU (device selection, host-staged halos)
#  4. full-driver speed: sphere with N particles (h_over_dx 2.7, ~80 neighbours), a few
#     steps, updates/s from the driver's own summary
#  5. a 20M-particle snapshot written and read back (tools/bench_io.py)
# Usage (repo root): OUT=/tmp/gv bash tools/gpu_validate.sh [N_BIG]
set -uo pipefail
export PYTHONPATH=$PWD PYTHONUNBUFFERED=1 OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
OUT=${OUT:-/tmp/gpu_validate}
W=$OUT/w
rm -rf "$W"; mkdir -p "$W"
NBIG=${1:-16000000}
nvidia-smi --query-gpu=name,memory.total,clocks.sm,clocks.max.sm --format=csv,noheader
run() { echo "+ $*"; /usr/bin/time -f "  (%e s wall)" "$@" 2>&1 | grep -v "^psph: snapshot" | tail -4; }
SPH="--set kernel=C4O2 --set scheme=KD --set progress=false"
run python -m psph.run sod --backend cpu --set progress=false -o $W/sod_cpu
run python -m psph.run sod --backend gpu --set progress=false -o $W/sod_gpu
python tools/compare_runs.py $W/sod_cpu/snap_0001.h5 $W/sod_gpu/snap_0001.h5
run python -m psph.run sphere --backend gpu $SPH -o $W/sph_gpu
run python -m psph.run sphere --backend cpu $SPH -o $W/sph_cpu
run mpirun -n 2 python -m psph.run sphere --backend gpu $SPH --set rebalance_every=5 -o $W/sph_gpu2
python tools/compare_runs.py $W/sph_gpu/snap_0001.h5 $W/sph_gpu2/snap_0001.h5
run python -m psph.run sphere --backend gpu --set n_particles=$NBIG --set h_over_dx=2.7 \
    --set kernel=C4O4 --set scheme=DF --set t_end=0.06 --set progress=false -o $W/sph_big
python tools/bench_io.py --n 20000000 --mode serial --dim 3 --dir $W 2>&1 | tail -6
python - "$W" <<'PY'
import json, sys
from pathlib import Path
w = Path(sys.argv[1])
print("\n| run | backend | ranks | N | steps | wall s | updates/s | R_sph/R-1 | L1 v_r/U | L1 rho xi<0.8 | L1 rho (sod) |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
for name in ("sod_cpu", "sod_gpu", "sph_cpu", "sph_gpu", "sph_gpu2", "sph_big"):
    f = w / name / "summary.json"
    if not f.exists():
        print(f"| {name} | missing |"); continue
    s = json.loads(f.read_text()); m = s.get("metrics") or {}
    g = lambda k: (f"{m[k]:.3e}" if isinstance(m.get(k), (int, float)) else "")
    print(f"| {name} | {s['backend']} | {s['n_ranks']} | {s['n_particles']} | {s['steps']} | "
          f"{s['wall_s']:.1f} | {s['particle_updates_per_s']:.3g} | {g('R_sph_rel_err')} | "
          f"{g('L1_vr_rel')} | {g('L1_rho_rel_xi08')} | {g('L1_rho')} |")
    if name == "sph_big":
        t = s["timers_s"]; n = max(s["steps"], 1)
        print("  sph_big per-step ms: " + ", ".join(f"{k} {1e3 * v / n:.1f}" for k, v in t.items() if k not in ("setup", "output")))
PY
