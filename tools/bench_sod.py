"""Speed of the default Sod run on the CPU backend: JIT warm-up (numba compile or cache
load) timed separately, then the whole default run, wall seconds and particle updates
per second, per stage.

    python tools/bench_sod.py [--set KEY=VALUE ...] [--repeat 2]
"""
from __future__ import annotations

import argparse
import os
import time

import numba

from psph.config import parse_set, resolve
from psph.driver import Simulation
from psph.scenes import get_scene


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scene", default="sod")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args(argv)
    cls = get_scene(args.scene)
    sets = {**parse_set(args.set), "progress": "false"}
    t0 = time.perf_counter()
    cfg = resolve(cls, {}, {**sets, "t_end": "0.0005"})
    Simulation(cls(cfg), cfg).run()
    warm = time.perf_counter() - t0
    print(f"warm-up (JIT compile or cache load + 5 steps): {warm:.2f} s; "
          f"numba threads {numba.get_num_threads()}, cores {os.cpu_count()}")
    cfg = resolve(cls, {}, sets)
    for r in range(args.repeat):
        t0 = time.perf_counter()
        sim = Simulation(cls(cfg), cfg)
        s = sim.run()
        total = time.perf_counter() - t0
        stages = ", ".join(f"{k} {v:.2f}" for k, v in s["timers_s"].items() if k != "setup")
        print(f"run {r + 1}: {s['n_fluid']} fluid particles, {s['steps']} steps: whole run "
              f"{total:.2f} s wall (loop {s['wall_s']:.2f} s), "
              f"{s['particle_updates_per_s']:.3g} particle updates/s; stages [s]: {stages}")


if __name__ == "__main__":
    main()
