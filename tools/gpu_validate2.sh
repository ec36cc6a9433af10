#!/usr/bin/env bash
# Device-resident driver runs (particles as cupy arrays for the whole run): sod and the
# 1e5 sphere against the CPU figures of gpu_validate.sh, then the driver's own speed on
# a 16M-particle sphere (KD C4O2, h_over_dx 2.7: ~80 neighbours) for a few steps.
set -uo pipefail
export PYTHONPATH=$PWD PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/gpu_validate2}; W=$OUT/w; rm -rf "$W"; mkdir -p "$W"
SPH="--set kernel=C4O2 --set scheme=KD --set progress=false"
python -m psph.run sod --backend gpu --set progress=false -o $W/sod_gpu 2>&1 | grep -v snapshot | tail -3
python -m psph.run sphere --backend gpu $SPH -o $W/sph_gpu 2>&1 | grep -v snapshot | tail -3
python -m psph.run sphere --backend gpu $SPH --set n_particles=${1:-16000000} --set h_over_dx=2.7 \
    --set t_end=0.03 -o $W/sph_big 2>&1 | tail -6
python - "$W" <<'PY'
import json, sys
from pathlib import Path
for name in ("sod_gpu", "sph_gpu", "sph_big"):
    f = Path(sys.argv[1]) / name / "summary.json"
    if not f.exists():
        print(name, "missing"); continue
    s = json.loads(f.read_text()); n = max(s["steps"], 1); t = s["timers_s"]
    print(f"{name}: N {s['n_particles']}, steps {s['steps']}, loop {s['wall_s']:.2f} s, setup "
          f"{s['setup_s']:.2f} s, {s['particle_updates_per_s']:.3g} updates/s; per step ms: "
          + ", ".join(f"{k} {1e3 * v / n:.1f}" for k, v in t.items() if k != "setup"))
PY
