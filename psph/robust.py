"""Helpers of the a posteriori per-particle fallback (``mood``, DESIGN.md section 1c).

The driver (psph/driver.py, ``Simulation._mood_step``) takes a step with the run's
kernel and scheme, marks the particles whose new state is invalid or leaves a relaxed
local maximum principle, and redoes the step with those particles evaluated by a second
backend (the base kernel CkO2, scheme KD). This module holds the neighbourhood loops
that needs, on the CPU backend's grid of the last evaluation (read only; no pair loop
of a scheme changes): one walk for the local bounds of rho and e and DF's a priori
marks (neighbourhood_scan, once a step), and the growth of a set of marks (grow_marks).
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
def _scan(n_owned, x, xs, v, vs, c, cs, me, lo, hi, Ha, rho_s, e_s, bounds, mach, near,
          vmin, vmax, shock, dmin):
    """One walk over the particles within Ha[i] of each owned particle i (i itself
    included: r = 0): where ``bounds``, min and max of rho and e (sorted like xs:
    columns 0, 1 of vmin, vmax); where mach > 0, shock[i]: some neighbour b (r > 0)
    approaches faster than mach min(c_i, c_b); where ``near``, dmin[i]: the distance to
    the nearest other particle (capped at Ha[i])."""
    dim = x.shape[1]
    for i in prange(n_owned):
        H2 = Ha[i] * Ha[i]
        rmin = np.inf
        rmax = -np.inf
        emin = np.inf
        emax = -np.inf
        hit = False
        best = H2
        for k in range(lo.shape[1]):
            for j in range(lo[i, k], hi[i, k]):
                r2 = pair_r2(x, i, xs, j)
                if r2 >= H2:
                    continue
                if bounds:
                    rmin = min(rmin, rho_s[j])
                    rmax = max(rmax, rho_s[j])
                    emin = min(emin, e_s[j])
                    emax = max(emax, e_s[j])
                if mach > 0.0 and not hit and r2 > 0.0:
                    vr = 0.0
                    for a in range(dim):
                        vr += (v[i, a] - vs[j, a]) * (x[i, a] - xs[j, a])
                    # approaching faster than mach x the smaller sound speed:
                    # -v_ab . r_ab / r > mach min(c_a, c_b), squared (vr < 0)
                    cm = mach * min(c[i], cs[j])
                    if vr < 0.0 and vr * vr > cm * cm * r2:
                        hit = True
                if near and r2 < best and j != me[i]:
                    best = r2
        if bounds:
            vmin[i, 0] = rmin
            vmax[i, 0] = rmax
            vmin[i, 1] = emin
            vmax[i, 1] = emax
        if mach > 0.0:
            shock[i] = hit
        if near:
            dmin[i] = np.sqrt(best)


def neighbourhood_scan(ps, grid, bounds=True, mach=0.0, nearest=False):
    """One loop over the neighbours (r < H_a, on ``grid``: a psph.backends.cpu.Grid of
    the current particle set, halos included) of every owned particle, for what the
    fallback reads of a neighbourhood. Returns (vmin, vmax, shock, dmin):
    - vmin, vmax (n_owned, 2; where ``bounds``, else None): min / max of rho (column 0)
      and e (column 1) over the neighbours, self included (the local bounds);
    - shock (bool, n_owned; where mach > 0, else None): a shock within the support, i.e.
      some neighbour b approaches faster than ``mach`` times the smaller of the two
      sound speeds, -v_ab . r_ab / r_ab > mach min(c_a, c_b) (supersonic convergence
      across one support: a shock whose velocity jump exceeds the pre-shock sound speed
      there, Mach > 1.77 for gamma = 1.4 if the whole jump lies within the support; not
      a contact or a rarefaction);
    - dmin (n_owned; where ``nearest``, else None): the distance to the nearest other
      particle, at most H_a (none nearer)."""
    n = ps.n_owned
    srt = grid.sorted
    vmin = np.empty((n, 2))
    vmax = np.empty((n, 2))
    shock = np.zeros(n, np.bool_)
    dmin = np.empty(n)
    mach = float(mach)
    Ha, lo, hi = _support_rows(ps, grid)
    none1, none2 = ps.m[:0], ps.x[:0]
    rho_s, e_s = (srt(ps.rho), srt(ps.e)) if bounds else (none1, none1)
    v, vs, c, cs = (ps.v, srt(ps.v), ps.c, srt(ps.c)) if mach > 0 else (none2, none2, none1, none1)
    _scan(n, ps.x, srt(ps.x), v, vs, c, cs, grid.me, lo, hi, Ha, rho_s, e_s, bool(bounds),
          mach, bool(nearest), vmin, vmax, shock, dmin)
    return ((vmin, vmax) if bounds else (None, None)) + (shock if mach > 0 else None,
                                                           dmin if nearest else None)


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
