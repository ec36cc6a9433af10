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


def _support_rows(ps, grid):
    """(H_a, lo, hi) of the owned particles: their support radii and their candidate
    rows on ``grid`` cut to them (Grid.reach), for the loops over r < H_a below."""
    Ha = np.ascontiguousarray(ps.H[:ps.n_owned])
    lo, hi = grid.reach(ps.x, Ha)
    return Ha, lo, hi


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
    Ha, lo, hi = _support_rows(ps, grid)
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


def grow_marks(ps, grid, marked):
    """Boolean over the owned particles: the particle or one within its support radius
    (owned or halo, on ``grid``) is ``marked`` (boolean over all ps.n particles)."""
    n = ps.n_owned
    out = np.zeros(n, np.bool_)
    Ha, lo, hi = _support_rows(ps, grid)
    _grow(n, ps.x, grid.sorted(ps.x), lo, hi, Ha, np.ascontiguousarray(marked[grid.order]), out)
    return out


@njit(parallel=True, cache=True)
def _shock(n_owned, x, v, c, xs, vs, cs, lo, hi, Ha, mach, out):
    dim = x.shape[1]
    for i in prange(n_owned):
        H2 = Ha[i] * Ha[i]
        hit = False
        for k in range(lo.shape[1]):
            for j in range(lo[i, k], hi[i, k]):
                r2 = pair_r2(x, i, xs, j)
                if r2 >= H2 or r2 == 0.0:
                    continue
                vr = 0.0
                for a in range(dim):
                    vr += (v[i, a] - vs[j, a]) * (x[i, a] - xs[j, a])
                # approaching faster than mach x the smaller sound speed:
                # -v_ab . r_ab / r > mach min(c_a, c_b), squared (vr < 0)
                cm = mach * min(c[i], cs[j])
                if vr < 0.0 and vr * vr > cm * cm * r2:
                    hit = True
                    break
            if hit:
                break
        out[i] = hit


def shock_marks(ps, grid, mach):
    """Boolean over the owned particles: a shock within the support radius, i.e. some
    neighbour b (r_ab < H_a, on ``grid``, halos included) approaches faster than
    ``mach`` times the smaller of the two sound speeds, -v_ab . r_ab / r_ab > mach
    min(c_a, c_b) (supersonic convergence across one support: a shock whose velocity
    jump exceeds the pre-shock sound speed there, Mach > 1.77 for gamma = 1.4 if the
    whole jump lies within the support; not a contact or a rarefaction)."""
    n = ps.n_owned
    out = np.zeros(n, np.bool_)
    Ha, lo, hi = _support_rows(ps, grid)
    _shock(n, ps.x, ps.v, ps.c, grid.sorted(ps.x), grid.sorted(ps.v), grid.sorted(ps.c),
           lo, hi, Ha, float(mach), out)
    return out


@njit(parallel=True, cache=True)
def _nearest(n_owned, x, xs, me, lo, hi, Ha, out):
    for i in prange(n_owned):
        best = Ha[i] * Ha[i]
        for k in range(lo.shape[1]):
            for j in range(lo[i, k], hi[i, k]):
                if j == me[i]:
                    continue
                r2 = pair_r2(x, i, xs, j)
                if r2 < best:
                    best = r2
        out[i] = np.sqrt(best)


def nearest_distance(ps, grid):
    """Distance from each owned particle to its nearest other particle (owned or halo,
    on ``grid``), at most its support radius H_a (none nearer)."""
    n = ps.n_owned
    out = np.empty(n)
    Ha, lo, hi = _support_rows(ps, grid)
    _nearest(n, ps.x, grid.sorted(ps.x), grid.me, lo, hi, Ha, out)
    return out
