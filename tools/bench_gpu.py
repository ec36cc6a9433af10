"""Benchmark of one full step of the GPU backend on a 3D uniform ball (sphere-like).

    PYTHONPATH=. python tools/bench_gpu.py                 # 1M, 4M, 16M, then the largest N
    PYTHONPATH=. python tools/bench_gpu.py --sizes 1e6 4e6 --no-max --json out.json

Particles: a cubic lattice of spacing dx cut to the unit ball (R = 1), rho = 1
(m = dx^3), p = 1 - r^2, v = 0, gamma = 5/3; built directly on the device. H = 2.7 dx,
so an interior particle has 80 neighbours (lattice shells |n|^2 <= 6). Scheme DF with
kernel C4O4 (the defaults), AV and AC on; one KD run.

One step = neighbours (grid, sort) + density + EOS + RHS + a kick-drift integrate
(cupy elementwise: v += dv dt, x += v dt, e += de dt). Each stage is timed with CUDA
events; the step with a host clock around it (synchronised), median of --repeats after
--warmup steps. Particle updates/s = N / step wall time. Grid variants (cells per H,
``nsub``) and neighbour-walk variants (``compact``) are timed at --sizes; the fastest
at the largest of them runs the float32, KD and largest-N runs. FLOP and byte counts
are per pair / per particle as written in the sources (see flops_per_pair, BYTES).

Defaults (psph.backends.gpu): cells of H/2, direct neighbour walk, rhs register cap
80; the variants are options (--nsub, --compact, --maxrreg).

Peak used: 34 TFLOP/s FP64, the H100 SXM5's vector (non-tensor) FP64 rate; 67 TFLOP/s
is its FP64 *tensor-core* rate (and its FP32 vector rate), which pair loops cannot use.
Memory 3.35 TB/s (SXM5 datasheet). An H200 has the same FP64 rates and 4.8 TB/s.
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import numpy as np

PEAK_FP64 = 34e12
PEAK_FP32 = 67e12
PEAK_BW = 3.35e12
H_OVER_DX = 2.7
GAMMA = 5.0 / 3.0
STAGES = ("neighbours", "density", "eos", "rhs", "integrate")


class DeviceParticles:
    """The ParticleSet fields the backend reads, as cupy arrays (no halos)."""

    def __init__(self, dim, x, v, m, e, kind):
        import cupy as cp

        self.dim = dim
        self.x, self.v, self.m, self.e, self.kind = x, v, m, e, kind
        n = len(x)
        self.rho = cp.zeros(n)
        self.p = cp.zeros(n)
        self.c = cp.zeros(n)
        self.dv = cp.zeros((n, dim))
        self.de = cp.zeros(n)
        self.n_owned = n

    @property
    def n(self):
        return len(self.x)


def ball(n_target, cp):
    """Cubic lattice cut to the unit ball, built slab by slab on the device."""
    dx = (4.0 * math.pi / (3.0 * n_target)) ** (1.0 / 3.0)
    L = int(math.ceil(1.0 / dx))
    ax = cp.arange(-L, L + 1, dtype=cp.float64) * dx
    gx, gy = cp.meshgrid(ax, ax, indexing="ij")
    gx, gy = gx.ravel(), gy.ravel()
    r2xy = gx * gx + gy * gy
    parts = []
    for iz in range(-L, L + 1):
        z = iz * dx
        sel = r2xy + z * z < 1.0
        k = int(sel.sum())
        if k:
            parts.append(cp.stack((gx[sel], gy[sel], cp.full(k, z)), axis=1))
    x = cp.concatenate(parts)
    del parts, gx, gy, r2xy
    return x, dx


def make_state(n_target, cp):
    x, dx = ball(n_target, cp)
    n = len(x)
    r2 = (x * x).sum(axis=1)
    e = (1.0 - r2) / ((GAMMA - 1.0) * 1.0)   # p = 1 - r^2 at rho = 1
    ps = DeviceParticles(3, x, cp.zeros((n, 3)), cp.full(n, dx ** 3), e,
                         cp.zeros(n, cp.uint8))
    return ps, dx


def make_cfg(scheme, kernel, H):
    from psph.config import RUN_PARAMS, Config

    values = {p.name: p.default for p in RUN_PARAMS}
    values.update(gamma=GAMMA, scheme=scheme, kernel=kernel, H=H, av=True, ac=True)
    return Config(values)


def flops_per_pair(kernel, scheme):
    """Floating-point operations per neighbour pair (r < H) and per candidate, counted
    from the sources: +, -, * = 1, fused a*b+c = 2, / and sqrt = 1 each (they cost
    about ten instructions each in FP64; counted as 1, the usual convention). The AV
    arithmetic (mu and Pi_ab, 11 flops) is counted for every pair, although receding
    pairs skip it (about half here): an upper bound by ~5%. Kernel C4O4 in 3D: 8 per
    candidate, 20 per density pair, 102 per DF and 73 per KD rhs pair."""
    n, _, qc, gc = kernel.packed()
    nq, ng = len(qc), len(gc)
    cand = 8                               # 3 sub, 3 mul, 2 add: r^2, then the test
    kw = 2 * (nq - 1) + 1 + n + 1          # Horner, 1 - q, (1-q)^n, product
    kf = 2 * (ng - 1) + 1 + (n - 1) + 1
    dens = 1 + 1 + kw + 2                  # sqrt, q, W, s += m W
    common = 8 + 1 + 1                     # vr (3 sub, 3 mul, 2 add), sqrt, q
    vsig = 4
    av = 2 + 5 + 6                         # cbar, mu, Pi_ab
    ac = 7 + 2 + 1 + 2                     # Theta, * f * r, h +=, heat += m h
    if scheme == "DF":
        rhs = common + (kw + 1 + 1 + 1 + 1) + 3 + 6 + 3 + 3  # wr, gp, g +=, div +=, msum +=
        rhs += (kf + 1) + 2                            # f (gc_av), rhobar
        rhs += av + 2 + 6 + 4                          # Pi, coef, a -= coef dx, h
        rhs += ac + vsig
    else:
        # f, rhobar, Pi, coef = m ((pa + pb) f + Pi fa), acc -= coef dx, work_p, h
        rhs = common + (kf + 1) + 2 + av + 5 + 6 + 3 + 4 + ac + vsig
    return {"candidate": cand, "density": dens, "rhs": rhs}


# bytes per particle each stage must move at least (inputs read once, outputs written
# once; neighbour records assumed to come from cache), by the arrays in gpu.py
BYTES = {
    # bbox 24, keys: x 24 + key 4, argsort of int32 keys with int64 values (4 radix
    # passes of 8 bits, read + write of 12 B) 96 + iota 8, skey gather 16, flags 8,
    # scan 8, cell table 12, ranges ~4
    "neighbours": 24 + 28 + 104 + 16 + 8 + 8 + 12 + 4,
    # gather_pos: order 8 + x 24 + m 8 + P 32; density: order 8, kind 1, P 32, scell 4,
    # ranges ~4, rho 8
    "density": 72 + 57,
    "eos": 1 + 8 + 8 + 8 + 8,
    # gather_rhs: order 8 + 11 doubles 88 + P V T 96; rhs: order, kind, P V T, scell,
    # ranges, dv 24, de, vsig, S
    "rhs": 192 + 8 + 1 + 96 + 4 + 4 + 24 + 8 + 8 + 8,
    # v, dv, x read, v, x written; e, de read, e written
    "integrate": 72 + 48 + 16 + 8,
}

_KERNELS = {}


def integrate(ps, dt, cp):
    """Kick-drift (cupy elementwise), the bench's stand-in for the leapfrog:
    v += dv dt, x += v dt, e += de dt."""
    if not _KERNELS:
        _KERNELS["kd"] = cp.ElementwiseKernel("float64 dv, float64 dt", "float64 v, float64 x",
                                              "v = v + dv * dt; x = x + v * dt",
                                              "psph_kick_drift")
        _KERNELS["e"] = cp.ElementwiseKernel("float64 de, float64 dt", "float64 e",
                                             "e = e + de * dt", "psph_heat")
    _KERNELS["kd"](ps.dv, np.float64(dt), ps.v, ps.x)
    _KERNELS["e"](ps.de, np.float64(dt), ps.e)


def bench_one(n_target, dtype, scheme, kernel_name, nsub, compact, maxrreg, repeats, warmup,
              cp):
    from psph.backends.gpu import GPUBackend
    from psph.kernels import get_kernel

    ps, dx = make_state(n_target, cp)
    H = H_OVER_DX * dx
    kernel = get_kernel(kernel_name, 3)
    b = GPUBackend(kernel, make_cfg(scheme, kernel_name, H), dtype=dtype, nsub=nsub,
                   compact=compact, maxrreg=int(maxrreg or 0))
    n = ps.n
    dt = 1e-4
    ev = [cp.cuda.Event() for _ in range(len(STAGES) + 1)]

    def step():
        t0 = time.perf_counter()
        ev[0].record()
        b.neighbours(ps)
        ev[1].record()
        b.density(ps)
        ev[2].record()
        b.eos(ps)
        ev[3].record()
        b.rhs(ps)
        ev[4].record()
        integrate(ps, dt, cp)
        ev[5].record()
        ev[5].synchronize()
        wall = time.perf_counter() - t0
        return wall, [cp.cuda.get_elapsed_time(ev[k], ev[k + 1]) for k in range(len(STAGES))]

    for _ in range(warmup):
        step()
    walls, stages = [], []
    for _ in range(repeats):
        w, s = step()
        walls.append(w)
        stages.append(s)
    nb, cand = b.grid.counts(ps)
    mean_nb = float(nb.sum(dtype=cp.int64)) / n
    mean_cand = float(cand.sum(dtype=cp.int64)) / n
    finite = bool(cp.isfinite(ps.dv).all()) and bool(cp.isfinite(ps.de).all())
    pool = cp.get_default_memory_pool()
    wall = statistics.median(walls)
    st = {name: statistics.median(s[k] for s in stages) for k, name in enumerate(STAGES)}
    fl = flops_per_pair(kernel, scheme)
    flops = n * (mean_cand * fl["candidate"] * 2 + mean_nb * (fl["density"] + fl["rhs"]))
    nbytes = n * sum(BYTES.values())
    out = {
        "N": n, "dtype": dtype, "scheme": scheme, "kernel": kernel_name, "nsub": nsub,
        "compact": bool(compact), "maxrreg": int(maxrreg or 0), "finite": finite,
        "H_over_dx": H_OVER_DX, "mean_neighbours": mean_nb, "mean_candidates": mean_cand,
        "wall_ms": wall * 1e3, "wall_all_ms": [w * 1e3 for w in walls], "stage_ms": st,
        "updates_per_s": n / wall, "ns_per_particle_step": wall / n * 1e9,
        "flops_per_pair": fl, "flops_step": flops,
        "gflops": flops / wall / 1e9,
        "peak_fraction": flops / wall / (PEAK_FP64 if dtype == "float64" else PEAK_FP32),
        "bytes_step": nbytes, "bw_fraction": nbytes / wall / PEAK_BW,
        "pool_bytes_per_particle": pool.total_bytes() / n,
        "cells": b.grid.n_cells,
    }
    del b, ps, nb, cand
    pool.free_all_blocks()
    return out


def is_oom(exc, cp):
    return isinstance(exc, (cp.cuda.memory.OutOfMemoryError, MemoryError)) or \
        "out of memory" in str(exc).lower()


def _variant(r):
    return (r["dtype"], r["nsub"], r["compact"], r.get("maxrreg", 0), r["scheme"])


def table(rows):
    base = {}
    for r in rows:
        if r["N"] < 1.5e6:
            base.setdefault(_variant(r), r["ns_per_particle_step"])
    head = (f"{'N':>11} {'prec':>4} {'sch':>3} {'nsub':>4} {'cmp':>3} {'reg':>3} {'nbrs':>5} "
            f"{'cand':>5} "
            + " ".join(f"{s[:6]:>7}" for s in STAGES)
            + f" {'step ms':>8} {'upd/s':>9} {'cost/1M':>7} {'GFLOP/s':>8} {'%peak':>6} {'%BW':>5}")
    lines = [head, "-" * len(head)]
    for r in rows:
        b0 = base.get(_variant(r))
        rel = r["ns_per_particle_step"] / b0 if b0 else float("nan")
        lines.append(
            f"{r['N']:>11,d} {r['dtype'][-2:]:>4} {r['scheme']:>3} {r['nsub']:>4} "
            f"{int(r['compact']):>3} {r.get('maxrreg', 0):>3} "
            f"{r['mean_neighbours']:>5.1f} {r['mean_candidates']:>5.0f} "
            + " ".join(f"{r['stage_ms'][s]:>7.2f}" for s in STAGES)
            + f" {r['wall_ms']:>8.2f} {r['updates_per_s']:>9.3g} {rel:>7.3f} "
            f"{r['gflops']:>8.0f} {100 * r['peak_fraction']:>6.2f} {100 * r['bw_fraction']:>5.2f}")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=float, nargs="*", default=[1e6, 4e6, 16e6])
    ap.add_argument("--max-sizes", type=float, nargs="*",
                    default=[32e6, 64e6, 100e6, 128e6, 160e6, 200e6, 256e6])
    ap.add_argument("--no-max", action="store_true", help="skip the largest-N search")
    ap.add_argument("--max-dtype", default="float64", choices=("float64", "float32", "mixed"),
                    help="float type of the largest-N search (float32: records of 48 instead "
                         "of 96 B per particle)")
    ap.add_argument("--max-nsub", type=int, default=None,
                    help="cells per H of the largest-N search (default: the fastest variant's; "
                         "1 keeps the cell ranges at ~4 instead of ~84 B per particle)")
    ap.add_argument("--scheme", default="DF", choices=("DF", "KD"))
    ap.add_argument("--kernel", default="C4O4")
    ap.add_argument("--nsub", type=int, nargs="*", default=[2, 1],
                    help="grid variants: cells per H")
    ap.add_argument("--compact", type=int, nargs="*", default=[0, 1],
                    help="neighbour-walk variants: 1 per-lane lists, 0 direct")
    ap.add_argument("--maxrreg", type=int, nargs="*", default=[80],
                    help="register caps of the rhs kernels (0: the compiler's choice)")
    ap.add_argument("--float32-at", type=float, default=16e6,
                    help="N of the float32 run (0: none)")
    ap.add_argument("--kd-at", type=float, default=16e6, help="N of a KD run (0: none)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--json", default=None)
    ap.add_argument("--time-budget", type=float, default=200.0,
                    help="seconds; the largest-N search stops before a size that would exceed it")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()

    import cupy as cp
    from psph.kernels import get_kernel

    dev = cp.cuda.Device()
    props = cp.cuda.runtime.getDeviceProperties(dev.id)
    card = props["name"].decode() if isinstance(props["name"], bytes) else props["name"]
    print(f"card: {card}, {props['multiProcessorCount']} SMs, "
          f"{props['totalGlobalMem'] / 2**30:.1f} GiB; cupy {cp.__version__}", flush=True)
    rows = []

    def dump():
        if args.json:
            with open(args.json, "w") as fh:
                json.dump(rows, fh, indent=1)

    def run(n, dtype, nsub, compact, maxrreg, scheme, repeats):
        r = bench_one(int(n), dtype, scheme, args.kernel, nsub, compact, maxrreg, repeats,
                      args.warmup, cp)
        r["card"] = card
        rows.append(r)
        dump()
        print(f"  N={r['N']:,} {dtype} {scheme} nsub={nsub} compact={int(compact)} "
              f"maxrreg={maxrreg}: "
              f"{r['wall_ms']:.2f} ms/step, {r['updates_per_s']:.3g} upd/s, stages "
              f"{ {k: round(v, 2) for k, v in r['stage_ms'].items()} }, "
              f"{r['pool_bytes_per_particle']:.0f} B/particle in the pool, "
              f"finite {r['finite']}", flush=True)
        return r

    for nsub in args.nsub:
        for compact in args.compact:
            for maxrreg in args.maxrreg:
                for n in args.sizes:
                    run(n, "float64", nsub, bool(compact), maxrreg, args.scheme, args.repeats)
    # the fastest variant at the largest of --sizes runs the rest
    top = max(r["N"] for r in rows)
    best = min((r for r in rows if r["N"] == top), key=lambda r: r["wall_ms"])
    nsub, compact, maxrreg = best["nsub"], best["compact"], best["maxrreg"]
    print(f"fastest variant at N={top:,}: nsub={nsub} compact={int(compact)} "
          f"maxrreg={maxrreg}", flush=True)
    if args.float32_at:
        run(args.float32_at, "float32", nsub, compact, maxrreg, args.scheme, args.repeats)
    if args.kd_at:
        run(args.kd_at, "float64", nsub, compact, maxrreg, "KD", args.repeats)
    largest = None
    if not args.no_max:
        for n in args.max_sizes:
            ref = largest or best
            steps = args.warmup + max(2, args.repeats // 2) + 2
            predicted = n * ref["ns_per_particle_step"] * 1e-9 * steps + 1e-7 * n
            if time.perf_counter() - t_start + predicted > args.time_budget:
                print(f"  N={n:.3g}: skipped, about {predicted:.0f} s would exceed "
                      f"--time-budget {args.time_budget:.0f} s", flush=True)
                break
            try:
                largest = run(n, args.max_dtype, args.max_nsub or nsub, compact, maxrreg,
                              args.scheme, max(2, args.repeats // 2))
            except Exception as exc:  # noqa: BLE001 -- stop at the first out-of-memory
                if not is_oom(exc, cp):
                    raise
                print(f"  N={n:.3g}: out of memory ({type(exc).__name__}); largest that fit: "
                      f"{largest['N'] if largest else None}", flush=True)
                cp.get_default_memory_pool().free_all_blocks()
                break
    fl = flops_per_pair(get_kernel(args.kernel, 3), args.scheme)
    print(f"\nflops counted per candidate {fl['candidate']}, per pair density {fl['density']}, "
          f"rhs {fl['rhs']} ({args.scheme}, {args.kernel}); bytes counted per particle-step "
          f"{sum(BYTES.values())}; peaks {PEAK_FP64 / 1e12:.0f} TFLOP/s FP64, "
          f"{PEAK_FP32 / 1e12:.0f} FP32, {PEAK_BW / 1e12:.2f} TB/s")
    print("cost/1M: ns per particle-step relative to the ~1M run of the same variant")
    print(table(rows))
    dump()


if __name__ == "__main__":
    main()
