"""CPU backend (numba, threads over particles): neighbour grid, density, EOS, rhs.

Neighbour grid: cells of size H over the bounding box of all particles (owned and
halos); each particle gets the int64 key ``ix + nx (iy + ny iz)``; particles are sorted
by key and a particle's neighbour cells are found by binary search in the sorted keys.
Memory is O(N) however empty the bounding box is (a ball expanding into vacuum, a few
particles flying far away): no per-cell array exists. The three cells ix-1..ix+1 of a
row are consecutive keys, so each particle needs 1 (1D), 3 (2D) or 9 (3D) key ranges,
stored as ``lo, hi`` (n_owned, 3^(d-1)) and reused by the density and rhs stages.

Adaptive mode (``cpu_trim``, default on): the particles of a key are sorted by x as well,
so each row of cells is sorted by x, and a stage cuts each particle's rows to the x range
it can reach (``Grid.reach``: two binary searches a row). The cells follow the largest
H_a; without the cut a particle with a small H_a walks the candidates of the largest
(on the default Sod, 8x more than its neighbours). The cut drops only candidates with
|x_a - x_b| >= the reach, which the distance test rejects anyway, and keeps the order of
the rest: the sums are those of the uncut walk of the same sorted set.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..config import av_floor, eta_d
from ..kernels import get_kernel
from ..particles import array_module
from ..schemes import SCHEMES
from ..schemes.common import pair_r2

# Cell keys are int64; this many cells per axis still fits in 3D.
MAX_CELLS_PER_AXIS = 2_000_000


@njit(parallel=True, cache=True)
def _cell_coords(x, xmin, inv_cell, ic):
    for i in prange(x.shape[0]):
        for a in range(x.shape[1]):
            ic[i, a] = np.int64((x[i, a] - xmin[a]) * inv_cell)


@njit(parallel=True, cache=True)
def _keys(ic, nc, key):
    dim = ic.shape[1]
    for i in prange(ic.shape[0]):
        k = ic[i, dim - 1]
        for a in range(dim - 2, -1, -1):
            k = k * nc[a] + ic[i, a]
        key[i] = k


@njit(parallel=True, cache=True)
def _ranges(n_owned, ic, nc, skeys, lo, hi):
    """Key ranges of the 3^(d-1) rows of neighbour cells of each owned particle."""
    dim = ic.shape[1]
    for i in prange(n_owned):
        cx = ic[i, 0]
        kx_lo = max(cx - 1, 0)
        kx_hi = min(cx + 1, nc[0] - 1)
        r = 0
        ny = 3 if dim > 1 else 1
        nz = 3 if dim > 2 else 1
        for dz in range(nz):
            for dy in range(ny):
                lo[i, r] = 0
                hi[i, r] = 0
                row = np.int64(0)
                ok = True
                if dim > 2:
                    cz = ic[i, 2] + dz - 1
                    ok = ok and 0 <= cz < nc[2]
                    row = cz
                if dim > 1:
                    cy = ic[i, 1] + dy - 1
                    ok = ok and 0 <= cy < nc[1]
                    row = row * nc[1] + cy
                if ok:
                    base = row * nc[0]
                    lo[i, r] = np.searchsorted(skeys, base + kx_lo, side="left")
                    hi[i, r] = np.searchsorted(skeys, base + kx_hi, side="right")
                r += 1


@njit(parallel=True, cache=True)
def _cut_rows(x, xs0, lo, hi, R, lo2, hi2):
    """lo2, hi2: each row range of lo, hi cut to the candidates j with
    x_i - R_i <= xs0[j] <= x_i + R_i (xs0 ascending within every row), padded by a
    few ulps so that no candidate with |dx| < R_i is cut."""
    for i in prange(lo.shape[0]):
        xi = x[i, 0]
        r = R[i] * (1.0 + 1e-12) + 1e-14 * abs(xi)
        a = xi - r
        b = xi + r
        for k in range(lo.shape[1]):
            l = lo[i, k]
            h = hi[i, k]
            if h > l:
                row = xs0[l:h]
                lo2[i, k] = l + np.searchsorted(row, a, side="left")
                hi2[i, k] = l + np.searchsorted(row, b, side="right")
            else:
                lo2[i, k] = l
                hi2[i, k] = h


@njit(parallel=True, cache=True)
def _rhs_reach(Ha, Hs, lo, hi, R):
    """R_i = max(H_i, the largest H_j among i's candidates): every b with
    r_ab < max(H_a, H_b) lies within it."""
    for i in prange(lo.shape[0]):
        m = Ha[i]
        for k in range(lo.shape[1]):
            for j in range(lo[i, k], hi[i, k]):
                if Hs[j] > m:
                    m = Hs[j]
        R[i] = m


class Grid:
    """Result of the neighbour stage: sorted copies of the fields the pair loops read
    (suffix s), the sort order and each owned particle's key ranges. ``xs0``: the
    sorted x coordinates when every row is sorted by x (``reach`` cuts rows), else
    None."""

    def __init__(self, order, me, lo, hi, xs0=None):
        self.order, self.me, self.lo, self.hi, self.xs0 = order, me, lo, hi, xs0
        self._cut = None  # (R, lo, hi) of the last rhs_reach: reused for smaller reaches

    def sorted(self, field):
        return np.ascontiguousarray(field[self.order])

    def reach(self, x, R):
        """(lo, hi) of the owned particles cut to |dx| <= R_i (array over the owned
        particles); the uncut ranges where rows are not sorted by x."""
        if self.xs0 is None or self.lo.shape[0] == 0:
            return self.lo, self.hi
        if self._cut is not None and np.all(R <= self._cut[0]):
            return self._cut[1], self._cut[2]  # a superset: the distance test does the rest
        lo2, hi2 = np.empty_like(self.lo), np.empty_like(self.hi)
        _cut_rows(x, self.xs0, self.lo, self.hi, np.ascontiguousarray(R, dtype=np.float64),
                  lo2, hi2)
        return lo2, hi2

    def rhs_reach(self, x, Ha, Hs):
        """(lo, hi) for a pair loop over r < max(H_a, H_b)."""
        if self.xs0 is None or self.lo.shape[0] == 0:
            return self.lo, self.hi
        R = np.empty(self.lo.shape[0])
        _rhs_reach(np.ascontiguousarray(Ha[:self.lo.shape[0]]), Hs, self.lo, self.hi, R)
        self._cut = None
        lo, hi = self.reach(x, R)
        self._cut = (R, lo, hi)
        return lo, hi

    def mean_neighbours(self, ps, H):
        """Mean number of neighbours (r < H, self excluded) of owned particles; a
        diagnostic, O(N * neighbours)."""
        return _count_neighbours(ps.n_owned, ps.x, self.sorted(ps.x), self.lo, self.hi, H) / max(ps.n_owned, 1)


@njit(parallel=True, cache=True)
def _count_within(n_owned, x, xs, lo, hi, Ha, out):
    """Particles within Ha[i] of owned particle i, self included."""
    for i in prange(n_owned):
        H2 = Ha[i] * Ha[i]
        cnt = 0
        for k in range(lo.shape[1]):
            for j in range(lo[i, k], hi[i, k]):
                if pair_r2(x, i, xs, j) < H2:
                    cnt += 1
        out[i] = cnt


def _count_neighbours(n_owned, x, xs, lo, hi, H):
    """Neighbours (r < H, self excluded) summed over the owned particles."""
    out = np.zeros(n_owned, np.int64)
    _count_within(n_owned, x, xs, lo, hi, np.full(n_owned, float(H)), out)
    return float(out.sum() - n_owned)


def build_grid(x, n_owned, H, sort_x=False) -> Grid:
    """The grid of cells of size H; ``sort_x``: the particles of a key ordered by x too
    (rows sorted by x, so Grid.reach can cut them)."""
    n, dim = x.shape
    if n == 0:
        z = np.zeros((0, 3 ** (dim - 1)), np.int64)
        return Grid(np.zeros(0, np.int64), np.zeros(0, np.int64), z, z)
    xmin = x.min(axis=0)
    xmax = x.max(axis=0)
    nc = (np.floor((xmax - xmin) / H).astype(np.int64) + 1)
    if np.any(nc > MAX_CELLS_PER_AXIS):
        raise RuntimeError(f"particles span {int(nc.max())} cells of size H along an axis "
                           f"(more than {MAX_CELLS_PER_AXIS}); is a particle far astray?")
    ic = np.empty((n, dim), np.int64)
    _cell_coords(x, xmin, 1.0 / H, ic)
    np.minimum(ic, nc - 1, out=ic)  # x == xmax exactly can round up to nc
    key = np.empty(n, np.int64)
    _keys(ic, nc, key)
    if not sort_x:
        order = np.argsort(key, kind="stable")
    elif dim == 1:  # the key grows with x
        order = np.argsort(x[:, 0], kind="stable")
    else:
        order = np.lexsort((x[:, 0], key))
    skeys = key[order]
    me = np.empty(n, np.int64)
    me[order] = np.arange(n)
    nr = 3 ** (dim - 1)
    lo = np.empty((n_owned, nr), np.int64)
    hi = np.empty((n_owned, nr), np.int64)
    _ranges(n_owned, ic, nc, skeys, lo, hi)
    return Grid(order, me[:n_owned], lo, hi,
                np.ascontiguousarray(x[order, 0]) if sort_x else None)


class CPUBackend:
    """numba backend. Stage methods read and write a ParticleSet in place."""

    name = "cpu"
    xp = np  # particles stay numpy arrays

    def __init__(self, kernel, cfg):
        self.kernel = kernel
        self.cfg = cfg
        self.H = cfg.H
        self.gamma = cfg.gamma
        self.scheme = SCHEMES[cfg.scheme]
        self.n, self.sigma, self.qc, self.gc = kernel.packed()
        d = kernel.dim
        self.normw = self.sigma / self.H ** d
        self.normf = self.sigma / self.H ** (d + 2)
        self.w0 = kernel.w0(self.H)
        # AV/AC gradient: the kernel's own, or its positive base kernel CkO2
        self.own_av = cfg.av_kernel == "base" and not kernel.name.endswith("O2")
        self.gc_av = (get_kernel(kernel.name[:3] + "2", kernel.dim).packed()[3]
                      if self.own_av else self.gc)
        # adaptive support radii: closure with the base kernel CkO2 (DESIGN.md 1b)
        self.adaptive = getattr(cfg, "h_mode", "fixed") == "adaptive"
        base = get_kernel(kernel.name[:3] + "2", kernel.dim)
        self.high_order = not kernel.name.endswith("O2")
        self.qcb, self.gcb = base.packed()[2:]
        self.eta_d = eta_d(cfg, kernel.dim) if self.adaptive else 0.0
        # the density guard (config rho_guard): adaptive high-order runs only; its flags
        # of the last density pass (owned particles) go to the rhs
        self.rho_guard = (float(cfg.get("rho_guard", 0.0))
                          if self.adaptive and self.high_order else 0.0)
        self.guard = np.zeros(0, np.uint8)
        self.grid = None
        self.h_search, self.grow = None, 0.0  # set by neighbours()
        # adaptive: rows sorted by x and cut to each particle's reach (module doc)
        self.trim = self.adaptive and bool(getattr(cfg, "cpu_trim", True))
        # AV switch (av_switch = balsara): div v, |curl v| from the density pass with the
        # base kernel's gradient, the factor s_a from them in av_switch()
        self.av_switch = cfg.get("av_switch", "none") != "none" and bool(cfg.av)
        self.div = self.curl = np.zeros(0)

    def neighbours(self, ps, h_search=None, grow=0.0) -> None:
        """Stage 'neighbours': sort all particles by cell (cells of size H, or of the
        search radius ``h_search`` >= every H_a in adaptive mode) and find the key
        ranges. ``grow`` > 0: the next closure lets each H_a grow to at most
        min(grow H_a, h_search) (0: to h_search)."""
        self.grid = build_grid(ps.x, ps.n_owned, self.H if h_search is None else h_search,
                               sort_x=self.trim)
        self.h_search = h_search
        self.grow = float(grow or 0.0)

    def neighbour_counts(self, ps):
        """Particles within H_a of each owned particle, self included (the number the
        adaptive closure aims at, n_ngb), on the current grid."""
        g = self.grid
        out = np.zeros(ps.n_owned, np.int64)
        lo, hi = g.reach(ps.x, ps.H[:ps.n_owned])
        _count_within(ps.n_owned, ps.x, g.sorted(ps.x), lo, hi, ps.H, out)
        return out

    def density(self, ps) -> dict | None:
        """Stage 'density': rho of owned fluid particles (frozen ones keep theirs); in
        adaptive mode also H_a (from the closure, starting at ps.H) and zeta_a, with
        per-particle ``status`` (psph.schemes.common.H_OK, ...) and ``iters``."""
        g = self.grid
        from ..schemes.common import density, density_adaptive
        n = ps.n_owned
        grad = self.av_switch
        if grad:
            vel = (ps.v, g.sorted(ps.v))
            self.div, self.curl = np.empty(n), np.empty(n)
        else:
            vel = (ps.v[:0], ps.v[:0])
        if not self.adaptive:
            density(n, ps.x, ps.kind, g.sorted(ps.x), g.sorted(ps.m), g.lo, g.hi,
                    self.H, self.n, self.qc, self.normw, ps.rho,
                    grad, *vel, self.gcb, self.normf, self.div, self.curl)
            return None
        cfg = self.cfg
        if self.rho_guard > 0.0:
            self.guard = np.zeros(n, np.uint8)
        status = np.empty(n, np.int8)
        iters = np.empty(n, np.int32)
        # the closure's bracket top: min(grow H_a, h_search), or h_search
        top = (np.minimum(self.grow * ps.H[:n], self.h_search) if self.grow > 0
               else np.full(n, float(self.h_search)))
        lo, hi = g.reach(ps.x, top)
        density_adaptive(n, ps.x, ps.kind, ps.m, g.sorted(ps.x), g.sorted(ps.m), lo, hi,
                         self.sigma, self.n, self.qc, self.gc, self.qcb, self.gcb,
                         self.high_order, self.eta_d, cfg.h_tol, cfg.h_iter_max,
                         self.h_search, self.grow, ps.H, ps.rho, ps.zeta, status, iters,
                         self.rho_guard, self.guard, grad, *vel, self.div, self.curl)
        return {"status": status, "iters": iters}

    def av_switch_factor(self, ps) -> None:
        """Stage 'av_switch' (after the EOS, which gives c_a): ps.av_s of the owned
        particles from the last density pass's div v and |curl v|
        (psph.schemes.common.balsara_switch; FROZEN particles 1); a no-op without the
        switch (av_s stays 1)."""
        if not self.av_switch:
            return
        from ..schemes.common import balsara_switch
        balsara_av_s(np, self, ps, balsara_switch)

    def eos(self, ps) -> None:
        """Stage 'eos': ideal gas p = (gamma - 1) rho e, c = sqrt(gamma p / rho), owned
        fluid particles."""
        n = ps.n_owned
        fluid = ps.kind[:n] == 0
        rho, e = ps.rho[:n][fluid], ps.e[:n][fluid]
        p = (self.gamma - 1.0) * rho * e
        ps.p[:n][fluid] = p
        with np.errstate(invalid="ignore"):
            ps.c[:n][fluid] = np.sqrt(self.gamma * p / rho)

    def rhs(self, ps) -> dict:
        """Stage 'rhs': fill ps.dv, ps.de; return per-particle diagnostics (vsig, and
        S for DF) as arrays over the owned particles."""
        g, cfg, n = self.grid, self.cfg, ps.n_owned
        vsig = np.empty(n)
        srt = g.sorted
        Hs = srt(ps.H)
        lo, hi = g.rhs_reach(ps.x, ps.H, Hs) if self.adaptive else (g.lo, g.hi)
        common = (srt(ps.x), srt(ps.v), srt(ps.e), srt(ps.m), srt(ps.rho), srt(ps.p), srt(ps.c),
                  lo, hi)
        sw = (self.av_switch, ps.av_s, srt(ps.av_s))
        if cfg.scheme == "KD":
            self.scheme.rhs(n, ps.x, ps.v, ps.e, ps.rho, ps.p, ps.c, ps.kind, g.me, *common,
                            self.H, self.n, self.gc, self.normf, cfg.av, cfg.alpha, cfg.beta,
                            cfg.eps, cfg.ac, cfg.alpha_tc, self.gc_av, self.own_av,
                            self.adaptive, ps.H, ps.zeta, Hs, srt(ps.zeta), self.sigma,
                            self.gcb, self.high_order, *sw, ps.dv, ps.de, vsig)
            return self._with_guard({"vsig": vsig}, n)
        S = np.empty(n)
        fallback = np.zeros(n, np.uint8)
        self.scheme.rhs(n, ps.x, ps.v, ps.e, ps.rho, ps.p, ps.c, ps.m, ps.kind, g.me, *common,
                        self.H, self.n, self.qc, self.gc, self.normw, self.normf, self.w0,
                        cfg.av, cfg.alpha, cfg.beta, cfg.eps, cfg.ac, cfg.alpha_tc,
                        cfg.eps_df, cfg.s_floor, cfg.df_norm == "moment", self.gc_av,
                        self.adaptive, ps.H, Hs, self.sigma, cfg.df_kd_jump, cfg.df_kd_s,
                        self._guard_of(n), self.gcb, *sw, ps.dv, ps.de, vsig, S, fallback)
        return self._with_guard({"vsig": vsig, "S": S, "fallback": fallback}, n)

    def _guard_of(self, n):
        """The last density pass's guard flags when they are this evaluation's (n owned
        particles; a length-0 array otherwise: no guard)."""
        return self.guard if self.rho_guard > 0.0 and self.guard.shape[0] == n else self.guard[:0]

    def _with_guard(self, diag, n):
        g = self._guard_of(n)
        if self.rho_guard > 0.0 and g.shape[0] == n:
            diag["guard"] = g
        return diag


def balsara_av_s(xp, backend, ps, switch) -> None:
    """ps.av_s[:n_owned] of either backend (``xp`` numpy or cupy, the backend's div and
    curl arrays of the owned particles): the Balsara factor of the fluid particles, 1
    for FROZEN ones. One function, so both backends form it with the same operations."""
    cfg, n = backend.cfg, ps.n_owned
    s_min = av_floor(cfg) / cfg.alpha if cfg.alpha > 0 else 0.0
    H = ps.H[:n] if backend.adaptive else backend.H
    s = xp.empty(n)
    switch(xp, backend.div[:n], backend.curl[:n], xp.asarray(ps.c[:n]),
           xp.asarray(H) if backend.adaptive else H, cfg.av_switch_eps, s_min, s)
    s = xp.where(xp.asarray(ps.kind[:n]) == 1, 1.0, s)
    if array_module(ps.av_s) is np and xp is not np:
        ps.av_s[:n] = s.get()
    else:
        ps.av_s[:n] = s
