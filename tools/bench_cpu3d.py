"""3D particle updates per second on the CPU (numba) backend.

    NUMBA_NUM_THREADS=1 python tools/bench_cpu3d.py [--n 100000] [--steps 10]
        [--kernel C4O2] [--scheme KD] [--h-over-dx 2.7] [--scene sphere]

Runs the ``sphere`` scene (a gas ball on an fcc lattice, open boundaries; or
``sod_spherical``, then ``--n`` is n_sph) for a few leapfrog steps after a warm-up that
compiles every numba function (a small run of the same scene, kernel and scheme first,
then one step of the measured set), and prints particle updates per second (fluid
particles x steps / wall seconds) for the whole step and per stage (the driver's timer
names), with the mean neighbour count (r < H, self excluded), the thread count and the
precision (float64). Timings depend on the machine's load: run it on an idle machine and
report the load with the number.
"""
from __future__ import annotations

import argparse
import os
import sys
import time


def build(scene_name, n, kernel, scheme, h_over_dx):
    from psph.config import resolve
    from psph.driver import Simulation
    from psph.scenes import get_scene
    cls = get_scene(scene_name)
    sets = {"kernel": kernel, "scheme": scheme, "progress": "false"}
    sets["n_particles" if scene_name == "sphere" else "n_sph"] = str(n)
    if h_over_dx is not None:
        sets["h_over_dx"] = str(h_over_dx)
    cfg = resolve(cls, {}, sets)
    scene = cls(cfg)
    return Simulation(scene, cfg)


def bench(scene_name="sphere", n=100_000, steps=10, kernel="C4O2", scheme="KD", h_over_dx=None):
    import numba
    warm = build(scene_name, 2000 if scene_name == "sphere" else 10, kernel, scheme, h_over_dx)
    warm.step(warm.dt_next)  # compiles density, rhs, grid for this kernel and scheme
    sim = build(scene_name, n, kernel, scheme, h_over_dx)
    sim.step(sim.dt_next)
    nb = sim.backend.grid.mean_neighbours(sim.ps, sim.cfg.H)
    sim.timers.total.clear()
    t0 = time.perf_counter()
    for _ in range(steps):
        sim.step(sim.dt_next)
    wall = time.perf_counter() - t0
    N = sim.n_fluid
    res = {"scene": scene_name, "kernel": kernel, "scheme": scheme, "n_fluid": N,
           "n_total": sim.n_total, "H": sim.cfg.H, "mean_neighbours": nb, "steps": steps,
           "threads": numba.get_num_threads(), "precision": "float64", "wall_s": wall,
           "updates_per_s": N * steps / wall,
           "stages": {k: {"s": v, "updates_per_s": N * steps / v if v > 0 else None}
                      for k, v in sim.timers.total.items()}}
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="sphere", choices=("sphere", "sod_spherical"))
    ap.add_argument("--n", type=int, default=100_000,
                    help="particles in the ball (sphere) or n_sph (sod_spherical)")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--kernel", default="C4O2")
    ap.add_argument("--scheme", default="KD", choices=("KD", "DF"))
    ap.add_argument("--h-over-dx", type=float, default=None, help="default: the scene's")
    args = ap.parse_args(argv)
    r = bench(args.scene, args.n, args.steps, args.kernel, args.scheme, args.h_over_dx)
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float("nan")
    print(f"{r['scene']} {r['scheme']} {r['kernel']}: {r['n_fluid']} fluid particles "
          f"({r['n_total']} total), H = {r['H']:.4g}, {r['mean_neighbours']:.1f} neighbours, "
          f"{r['threads']} thread(s), {r['precision']}, load average {load:.2f}")
    print(f"  whole step: {r['updates_per_s']:.4g} particle updates/s "
          f"({r['steps']} steps, {r['wall_s']:.3g} s; "
          f"{r['updates_per_s'] * r['mean_neighbours']:.4g} neighbour pairs/s)")
    for k, v in sorted(r["stages"].items(), key=lambda kv: -kv[1]["s"]):
        rate = v["updates_per_s"]
        print(f"  {k:11s} {v['s']:8.3f} s  {rate:.4g} updates/s" if rate else f"  {k:11s} {v['s']:8.3f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
