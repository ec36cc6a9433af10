"""Snapshot I/O speed: write throughput of each write mode and the time to read back.

    mpiexec -n 2 python tools/bench_io.py --n 2000000 --mode all
    python tools/bench_io.py --n 2000000 --mode serial

Each rank holds an even share of n random particles (``--dim`` dimensions, all
snapshot fields filled). Per mode, it reports:
    write s     wall time of the collective write (first rank's start to the last
                rename, fsync included unless --no-fsync), and GB/s = bytes of all
                datasets / that time;
    restart s   load_for_restart on every rank, each its own share (max over ranks);
    slab s      load_for_restart with a new slab cut (each rank scans x[:, 0]);
    read s      read_snapshot of the whole file on rank 0 alone.
Reads right after the write come mostly from the page cache (no cache is dropped:
the machine is shared); read a file written earlier for cold numbers. Files go to
--dir (default: a temporary folder) and are deleted after each mode.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from psph.io.parallel import choose_mode, h5py_has_mpi, load_for_restart, write  # noqa: E402
from psph.io.snapshot import read_snapshot  # noqa: E402
from psph.parallel.comm import get_comm  # noqa: E402
from psph.particles import ParticleSet  # noqa: E402


def make_particles(comm, n, dim, seed=0):
    lo, hi = (n * comm.rank) // comm.size, (n * (comm.rank + 1)) // comm.size
    k = hi - lo
    rng = np.random.default_rng(seed + comm.rank)
    x = rng.random((k, dim))
    x[:, 0] = (comm.rank + x[:, 0]) / comm.size  # rank r's slab of [0, 1)
    return ParticleSet(dim, x=x, v=rng.normal(size=(k, dim)), m=np.full(k, 1.0 / n),
                       e=rng.random(k), rho=1 + rng.random(k), p=rng.random(k),
                       id=np.arange(lo, hi))


def timed(comm, fn):
    comm.barrier()
    t0 = time.perf_counter()
    out = fn()
    dt = comm.allreduce(time.perf_counter() - t0, "max")
    return out, dt


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=2_000_000, help="particles in all (default 2M)")
    ap.add_argument("--dim", type=int, default=3, choices=(1, 2, 3))
    ap.add_argument("--mode", default="all",
                    help="auto, serial, mpio, virtual, or all (every mode that runs here)")
    ap.add_argument("--dir", help="output folder (default: a new temporary folder)")
    ap.add_argument("--repeat", type=int, default=1, help="writes per mode (best is shown)")
    ap.add_argument("--no-fsync", action="store_true", help="do not fsync before renames")
    args = ap.parse_args(argv)
    comm = get_comm()
    if args.mode == "all":
        modes = ["serial"] if comm.size == 1 else (["mpio"] if comm.is_mpi and h5py_has_mpi() else [])
        modes.append("virtual")
    else:
        modes = [choose_mode(comm, args.mode)]
    base = Path(args.dir) if args.dir else None
    made = None
    if base is None:
        made = comm.bcast(tempfile.mkdtemp(prefix="psph_bench_io_") if comm.rank == 0 else None)
        base = Path(made)
    ps = make_particles(comm, args.n, args.dim)
    cut = np.linspace(0.0, 1.0, comm.size + 1)[1:-1] + 0.25 / comm.size  # new slabs

    def new_slab(x0):
        return np.searchsorted(cut, x0, side="right")

    rows = []
    for mode in modes:
        path = base / f"bench_{mode}.h5"
        best = None
        for _ in range(args.repeat):
            w = write(path, ps, comm, {"time": 0.0, "step": 0, "scene": "bench"}, mode=mode,
                      fsync=not args.no_fsync)
            best = w if best is None or w.seconds < best.seconds else best
        got, t_restart = timed(comm, lambda: load_for_restart(path, comm)[0])
        ok = np.array_equal(got.id, ps.id)
        got, t_slab = timed(comm, lambda: load_for_restart(path, comm, new_slab)[0])
        ok &= comm.allreduce(got.n_owned) == args.n
        s, t_read = timed(comm, lambda: read_snapshot(path) if comm.rank == 0 else None)
        if comm.rank == 0:
            ok &= bool(np.array_equal(s["id"], np.arange(args.n)))
        ok = comm.allreduce(int(not ok)) == 0
        rows.append((mode, best, t_restart, t_slab, t_read, ok))
        comm.barrier()
        if comm.rank == 0:
            path.unlink(missing_ok=True)
            path.with_suffix(".xmf").unlink(missing_ok=True)
            shutil.rmtree(path.with_name(path.name + ".parts"), ignore_errors=True)
        comm.barrier()
    if made and comm.rank == 0:
        shutil.rmtree(made, ignore_errors=True)
    if comm.rank == 0:
        print(f"# {args.n} particles, {args.dim}D, {comm.size} rank(s), h5py MPI: {h5py_has_mpi()}, "
              f"fsync: {not args.no_fsync}, folder {base}")
        print(f"{'mode':8s} {'MB':>8s} {'write s':>8s} {'GB/s':>6s} {'restart s':>9s} "
              f"{'slab s':>7s} {'read s':>7s}  check")
        for mode, w, tr, ts, trd, ok in rows:
            print(f"{mode:8s} {w.nbytes / 1e6:8.1f} {w.seconds:8.3f} {w.gb_per_s:6.2f} "
                  f"{tr:9.3f} {ts:7.3f} {trd:7.3f}  {'ok' if ok else 'MISMATCH'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
