"""Helpers of the a posteriori per-particle fallback (``mood``, DESIGN.md section 1c).

The driver (psph/driver.py, ``Simulation._mood_step``) takes a step with the run's
kernel and scheme, marks the particles whose new state is invalid or leaves a relaxed
local maximum principle, and redoes the step with those particles evaluated by a second
backend (the base kernel CkO2, scheme KD). This module holds the one neighbourhood loop
that needs: the min / max of a field over each owned particle's neighbourhood, on the
CPU backend's grid of the last evaluation (read only; no pair loop of a scheme changes).
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from .schemes.common import pair_r2


@njit(parallel=True, cache=True)
def _local_minmax(n_owned, x, xs, lo, hi, Ha, vals_s, vmin, vmax):
    """Min and max of each column of ``vals_s`` (sorted like xs) over the particles
    within Ha[i] of owned particle i (i itself included: r = 0)."""
    nf = vals_s.shape[1]
    for i in prange(n_owned):
        H2 = Ha[i] * Ha[i]
        for f in range(nf):
            vmin[i, f] = np.inf
            vmax[i, f] = -np.inf
        for k in range(lo.shape[1]):
            for j in range(lo[i, k], hi[i, k]):
                if pair_r2(x, i, xs, j) < H2:
                    for f in range(nf):
                        v = vals_s[j, f]
                        if v < vmin[i, f]:
                            vmin[i, f] = v
                        if v > vmax[i, f]:
                            vmax[i, f] = v


def local_minmax(ps, grid, fields=("rho", "e")):
    """(vmin, vmax), arrays (n_owned, len(fields)): min / max of each field over the
    neighbours of every owned particle within its support radius ps.H (self included),
    on ``grid`` (a psph.backends.cpu.Grid of the current particle set, halos included).
    """
    n = ps.n_owned
    vals = np.ascontiguousarray(np.stack([getattr(ps, f) for f in fields], axis=1)[grid.order])
    vmin = np.empty((n, len(fields)))
    vmax = np.empty((n, len(fields)))
    Ha = np.ascontiguousarray(ps.H[:n])
    lo, hi = grid.reach(ps.x, Ha)
    _local_minmax(n, ps.x, grid.sorted(ps.x), lo, hi, Ha, vals, vmin, vmax)
    return vmin, vmax


def outside_bounds(new, vmin, vmax, tol):
    """Boolean per row: some column of ``new`` lies outside the relaxed bounds
    [vmin (1 - tol), vmax (1 + tol)] (the fields are positive: a relative relaxation)."""
    return ((new < vmin * (1.0 - tol)) | (new > vmax * (1.0 + tol))).any(axis=1)


@njit(parallel=True, cache=True)
def _grow(n_owned, x, xs, lo, hi, Ha, marked_s, out):
    for i in prange(n_owned):
        H2 = Ha[i] * Ha[i]
        hit = False
        for k in range(lo.shape[1]):
            for j in range(lo[i, k], hi[i, k]):
                if marked_s[j] and pair_r2(x, i, xs, j) < H2:
                    hit = True
                    break
            if hit:
                break
        out[i] = hit


def grow_marks(ps, grid, marked_ids):
    """Boolean over the owned particles: the particle or one within its support radius
    (owned or halo, on ``grid``) has an id in ``marked_ids``."""
    n = ps.n_owned
    marked = np.isin(ps.id, marked_ids)
    out = np.zeros(n, np.bool_)
    Ha = np.ascontiguousarray(ps.H[:n])
    lo, hi = grid.reach(ps.x, Ha)
    _grow(n, ps.x, grid.sorted(ps.x), lo, hi, Ha, np.ascontiguousarray(marked[grid.order]), out)
    return out
