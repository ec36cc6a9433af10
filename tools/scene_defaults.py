"""Run every registered scene on its own defaults (optionally at reduced size) and print a
table: survived to t_end or failed (with the message's first words), steps, wall seconds,
the DF fallback fraction (KD form inside DF's loop), the mood fraction (particle-steps
recomputed by the base pass), step retries, and the scene's first error metric.

    python tools/scene_defaults.py            # full size (shu_osher: tens of minutes)
    python tools/scene_defaults.py --quick    # the reduced sizes of tests/test_scene_defaults.py
"""
import argparse
import time

from psph.config import ConfigError, resolve
from psph.driver import Simulation, SimulationFailure
from psph.scenes import SCENES

#: reduced sizes: the resolution key and, where the scene's end time is long, nothing
#: else (every scene runs to its own t_end)
QUICK = {
    "sod": {"n_sph": "500", "dt": "4e-4"},
    "shu_osher": {"n_sph": "100", "dt": "4e-4"},
    "sphere": {"n_particles": "3000", "n_ngb": "120"},
    "sod_spherical": {"n_sph": "16"},
    "strong_shock": {"n_sph": "400"},
    "double_rarefaction": {"n_sph": "200"},
    "noh": {"n_sph": "200"},
    "sedov": {"n_cells": "8"},
    "lattice": {"n_side": "16"},
    "sound_wave": {},
    "sound_wave3d": {"n_side": "10"},
}
FIRST_METRIC = ("L1_rho", "L1_rho_rel_xi08", "R_front_rel_err", "disp_rms_dx", "err_rel_rho")


def run_scene(name, sets):
    cls = SCENES[name]
    t0 = time.perf_counter()
    try:
        cfg = resolve(cls, {}, {"progress": "false", **sets})
        s = Simulation(cls(cfg), cfg).run()
    except (SimulationFailure, ConfigError) as exc:
        return {"scene": name, "status": "FAIL " + str(exc)[:90], "wall_s": time.perf_counter() - t0}
    m = s["metrics"] or {}
    metric = next((f"{k} = {m[k]:.3g}" for k in FIRST_METRIC if k in m), "")
    return {"scene": name, "status": "ok", "steps": s["steps"], "wall_s": time.perf_counter() - t0,
            "kernel": s["kernel"], "scheme": s["scheme"], "h_mode": s["config"]["h_mode"],
            "fallback": s.get("df_fallback_fraction", 0.0), "mood": s.get("mood_fraction"),
            "retries": len(s.get("retries", [])),
            "metric": metric, "n": s["n_particles"]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="reduced sizes")
    ap.add_argument("--scenes", default=",".join(sorted(SCENES)))
    args = ap.parse_args()
    print("| scene | scheme kernel h_mode | N | status | steps | wall s | DF fallback | mood | retries | error |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in args.scenes.split(","):
        r = run_scene(name, QUICK.get(name, {}) if args.quick else {})
        if r["status"] != "ok":
            print(f"| {name} | | | {r['status']} | | {r['wall_s']:.1f} | | | | |", flush=True)
            continue
        print(f"| {name} | {r['scheme']} {r['kernel']} {r['h_mode']} | {r['n']} | ok | {r['steps']} | "
              f"{r['wall_s']:.1f} | {r['fallback']:.3g} | "
              f"{'off' if r['mood'] is None else format(r['mood'], '.3g')} | {r['retries']} | "
              f"{r['metric']} |", flush=True)


if __name__ == "__main__":
    main()
