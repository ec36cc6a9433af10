"""The bare pair-loop ceiling of one GPU: psph's fixed-H density and KD force pair bodies
(tools/ceiling.cu: the records, pair functions and kernel polynomials of common.cuh) on
a cubic lattice whose neighbours are found by lattice offsets, with no grid search,
sort, halos, EOS or integrator. What the driver's step does beyond its pair loops is
the gap between its updates/s and this one (tools/bench_adaptive.py --ceiling prints
the ratio).

    PYTHONPATH=. python tools/bench_ceiling.py --n 16e6 [--h-over-dx 2.7] [--dtype mixed]

N: the lattice has round(N^(1/3)) particles per axis; the updates/s count the interior
ones (whose whole support is inside the lattice: the threads), N_in / (density + force
time), CUDA events, median of --repeats after --warmup. H = h_over_dx dx: 2.7 gives 80
neighbours (lattice shells |n|^2 <= 6), as tools/bench_adaptive.py's runs. State: rho
= 1 + 0.1 sin, p = 1 + 0.2 cos, v = 0.1 sin (smooth, so the AV acts on part of the
pairs), gamma = 5/3; AV and AC on, with psph's default AV gradient (av_kernel = base).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from psph.backends import gpu  # noqa: E402
from psph.kernels import get_kernel  # noqa: E402

SOURCE = Path(__file__).resolve().parent / "ceiling.cu"
BLOCK = gpu.BLOCK


def offsets(h_over_dx: float, dim: int = 3) -> np.ndarray:
    """Integer lattice offsets d with |d| < h_over_dx (d = 0 included), int32 (k, 3)."""
    w = int(math.ceil(h_over_dx))
    rng = range(-w, w + 1)
    out = [(i, j, k) for k in (rng if dim > 2 else [0]) for j in (rng if dim > 1 else [0])
           for i in rng if i * i + j * j + k * k < h_over_dx ** 2]
    return np.array(out, np.int32)


def lattice_state(cp, n: int, dim: int = 3, gamma: float = 5.0 / 3.0):
    """x, v, m, e, rho, p, c of an n^dim lattice of spacing 1/n (cupy arrays)."""
    dx = 1.0 / n
    idx = cp.arange(n ** dim, dtype=cp.int64)
    x = cp.empty((n ** dim, dim))
    for a in range(dim):
        x[:, a] = ((idx // n ** a) % n + 0.5) * dx
    s = cp.sin(2 * np.pi * x[:, 0])
    rho = 1.0 + 0.1 * s
    p = 1.0 + 0.2 * cp.cos(2 * np.pi * x[:, -1])
    v = 0.1 * cp.sin(2 * np.pi * x[:, ::-1])
    m = cp.full(n ** dim, dx ** dim)
    e = p / ((gamma - 1.0) * rho)
    c = cp.sqrt(gamma * p / rho)
    return x, v, m, e, rho, p, c


def records(cp, x, v, m, e, rho, p, c, real):
    """The P, V, T records of common.cuh (lattice order is the sorted order)."""
    n, dim = x.shape
    P, V, T = (cp.zeros((n, 4), real) for _ in range(3))
    P[:, :dim] = x
    P[:, 3] = m
    V[:, :dim] = v
    V[:, 3] = e
    T[:, 0], T[:, 1], T[:, 2], T[:, 3] = rho, p, c, p / (rho * rho)
    return P, V, T


def run(n_side, h_over_dx=2.7, kernel="C4O4", dtype="float64", dim=3, repeats=5, warmup=1,
        alpha=1.0, beta=2.0, eps=0.01, alpha_tc=0.5, av_kernel="base", keep=False):
    """Time the two pair loops; returns a dict (and the arrays, with ``keep``)."""
    import cupy as cp

    k = get_kernel(kernel, dim)
    src = (gpu._prefix(dim, 2, dtype, k, True, True, av_kernel=av_kernel)
           + gpu._inline_common(SOURCE.read_text()))
    mod = cp.RawModule(code=src, options=gpu.nvrtc_options(True))
    real = np.float32 if dtype == "float32" else np.float64
    dx = 1.0 / n_side
    H = h_over_dx * dx
    offs = cp.asarray(offsets(h_over_dx, dim))
    w = int(math.ceil(h_over_dx))
    m_in = n_side - 2 * w
    if m_in < 1:
        raise ValueError(f"n_side={n_side}: needs more than 2 x {w} particles per axis")
    n_in = m_in ** dim
    state = lattice_state(cp, n_side, dim)
    x, v, m, e, rho, p, c = state
    P, V, T = records(cp, *state, real)
    sigma = k.packed()[1]
    normw, normf = sigma / H ** dim, sigma / H ** (dim + 2)
    N = n_side ** dim
    rho_out = cp.zeros(N)
    dv, de, vsig = cp.zeros((N, dim)), cp.zeros(N), cp.zeros(N)
    grid = ((n_in + BLOCK - 1) // BLOCK,)
    dens = mod.get_function("ceiling_density")
    force = mod.get_function("ceiling_force")
    args_d = (np.int64(n_in), np.int32(n_side), np.int32(w), P, offs, np.int32(len(offs)),
              real(H), real(normw), rho_out)
    args_f = (np.int64(n_in), np.int32(n_side), np.int32(w), P, V, T, offs,
              np.int32(len(offs)), real(H), real(normf), real(alpha), real(beta), real(eps),
              real(alpha_tc), dv, de, vsig)
    times = {"density": [], "force": []}
    for it in range(warmup + repeats):
        ev = [cp.cuda.Event() for _ in range(3)]
        ev[0].record()
        dens(grid, (BLOCK,), args_d)
        ev[1].record()
        force(grid, (BLOCK,), args_f)
        ev[2].record()
        ev[2].synchronize()
        if it >= warmup:
            times["density"].append(cp.cuda.get_elapsed_time(ev[0], ev[1]))
            times["force"].append(cp.cuda.get_elapsed_time(ev[1], ev[2]))
    d_ms, f_ms = float(np.median(times["density"])), float(np.median(times["force"]))
    out = {"ceiling": True, "n_lattice": N, "n": n_in, "ngb": len(offs) - 1, "dtype": dtype,
           "kernel": kernel, "h_over_dx": h_over_dx, "density_ms": d_ms, "force_ms": f_ms,
           "updates_per_s": n_in / (1e-3 * (d_ms + f_ms))}
    if keep:
        out["arrays"] = {"x": x, "v": v, "m": m, "e": e, "rho": rho, "p": p, "c": c, "H": H,
                         "w": w, "rho_out": rho_out, "dv": dv, "de": de, "vsig": vsig}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=float, default=16e6, help="lattice particles (default 16e6)")
    ap.add_argument("--h-over-dx", type=float, default=2.7)
    ap.add_argument("--kernel", default="C4O4")
    ap.add_argument("--dtype", default="float64", choices=list(gpu.DTYPES))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", help="write the row here too")
    a = ap.parse_args(argv)
    n_side = max(int(round(a.n ** (1.0 / 3.0))), 1)
    row = run(n_side, a.h_over_dx, a.kernel, a.dtype, repeats=a.repeats)
    print(json.dumps(row))
    print(f"ceiling {a.kernel} {a.dtype}: {row['n']} interior particles, {row['ngb']} "
          f"neighbours: density {row['density_ms']:.2f} ms + force {row['force_ms']:.2f} ms "
          f"= {row['updates_per_s']:.3g} updates/s")
    if a.json:
        Path(a.json).write_text(json.dumps(row) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
