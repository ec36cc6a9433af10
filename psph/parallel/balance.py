"""Load balance: slab cuts from weighted quantiles of x.

``weighted_cuts(x, w, size)`` returns size + 1 cuts such that every slab holds about
the same total weight (the weight of a particle: 1, its neighbour count, or its measured
cost). It is a pure function of the particles it is given; under MPI the driver first
reduces a histogram over ranks (``global_cuts``), so every rank computes the same cuts.
"""
from __future__ import annotations

import numpy as np


def weighted_cuts(x, w, size):
    """Cuts at the weighted quantiles k / size of x (cuts[0] = -inf, cuts[-1] = inf)."""
    cuts = np.full(size + 1, -np.inf)
    cuts[-1] = np.inf
    if size == 1 or len(x) == 0:
        return cuts
    order = np.argsort(x, kind="stable")
    xs, cw = x[order], np.cumsum(w[order])
    targets = cw[-1] * np.arange(1, size) / size
    k = np.searchsorted(cw, targets, side="left")
    k = np.clip(k, 0, len(xs) - 1)
    # cut halfway between the quantile particle and the next one
    nxt = np.clip(k + 1, 0, len(xs) - 1)
    cuts[1:-1] = 0.5 * (xs[k] + xs[nxt])
    return cuts


def global_cuts(comm, x, w, size, bins=4096):
    """Weighted quantile cuts of the particles of all ranks, via a global histogram of
    weight over x (one allreduce of ``bins`` numbers plus the global range), then a
    linear interpolation inside the bin. Identical on every rank."""
    lo = comm.allreduce(float(x.min(initial=np.inf)), "min")
    hi = comm.allreduce(float(x.max(initial=-np.inf)), "max")
    cuts = np.full(size + 1, -np.inf)
    cuts[-1] = np.inf
    if size == 1 or not np.isfinite(lo) or hi <= lo:
        return cuts
    edges = np.linspace(lo, hi, bins + 1)
    hist, _ = np.histogram(x, bins=edges, weights=w)
    hist = comm.allreduce(hist.astype(np.float64))
    cw = np.concatenate([[0.0], np.cumsum(hist)])
    targets = cw[-1] * np.arange(1, size) / size
    cuts[1:-1] = np.interp(targets, cw, edges)
    return cuts


def imbalance(comm, load) -> float:
    """max / mean of a per-rank load over all ranks."""
    loads = np.array(comm.allgather(float(load)))
    mean = loads.mean()
    return float(loads.max() / mean) if mean > 0 else 1.0
