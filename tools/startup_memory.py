"""Peak host memory per rank of a run's start-up (initial particles, first
evaluation), from the resource module (ru_maxrss), for the distributed initial
conditions of issue "speed and scale":

    python tools/startup_memory.py --n 16e6                       # 1 rank
    mpiexec -n 4 python tools/startup_memory.py --n 16e6          # 4 ranks
    mpiexec -n 4 python tools/startup_memory.py --n 16e6 --all    # every rank builds all

Builds a Simulation of the sphere (fixed H = h_over_dx dx, 1.6 by default: a cheap
first evaluation; the initial particles do not depend on it) and prints, on rank 0,
each rank's particles and peak resident memory in MB.
"""
from __future__ import annotations

import argparse
import resource
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=float, default=16e6)
    ap.add_argument("--h-over-dx", type=float, default=1.6)
    ap.add_argument("--all", action="store_true",
                    help="every rank builds the whole initial set (the old start-up)")
    a = ap.parse_args(argv)
    from psph.config import resolve
    from psph.driver import Simulation
    from psph.parallel.comm import get_comm
    from psph.scenes import get_scene

    comm = get_comm()
    cls = get_scene("sphere")
    cfg = resolve(cls, {}, {"n_particles": str(int(a.n)), "h_mode": "fixed",
                            "h_over_dx": str(a.h_over_dx), "progress": "false"})
    scene = cls(cfg)
    if a.all:
        scene.initial_x_weights = lambda: None
    t0 = time.perf_counter()
    sim = Simulation(scene, cfg, comm=comm)
    wall = time.perf_counter() - t0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB -> MB (Linux)
    import numpy as np
    mine = np.zeros((comm.size, 4))
    mine[comm.rank] = (comm.rank, sim.ps.n_owned, rss, wall)
    rows = [(int(r), int(n), m, w) for r, n, m, w in comm.allreduce(mine)]
    if comm.rank == 0:
        mode = "every rank builds all" if a.all else "each rank builds its slab"
        print(f"sphere n_particles={int(a.n)} on {comm.size} rank(s), {mode}")
        print("| rank | particles | peak RSS MB | set-up s |")
        print("|---|---|---|---|")
        for r, n, m, w in rows:
            print(f"| {r} | {n} | {m:.0f} | {w:.1f} |")
        print(f"max peak RSS per rank: {max(r[2] for r in rows):.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
