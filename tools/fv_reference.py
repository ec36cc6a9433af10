#!/usr/bin/env python3
"""High-resolution 1D finite-volume reference solutions for psph test scenes.

Solver
------
Second-order Godunov-type finite-volume scheme for the 1D Euler equations of an
ideal gas, in planar (slab) or spherical (radial) geometry:

* piecewise-linear (MUSCL) reconstruction of the *primitive* variables
  (rho, u, p) with a slope limiter (``minmod``, ``vanleer`` or ``mc``);
* time integration either by MUSCL-Hancock (Toro, ch. 14: half-step predictor
  of the primitive variables, default) or by method of lines with SSP-RK2
  (Heun / Shu-Osher two-stage);
* HLLC approximate Riemann solver (Toro, Spruce & Speares 1994) with Einfeldt
  (Roe-averaged) wave-speed estimates.

Spherical geometry is written in the standard finite-volume form::

    V_i dU_i/dt = -(A_{i+1/2} F_{i+1/2} - A_{i-1/2} F_{i-1/2}) + S_i

with face areas ``A = r^2`` and cell volumes ``V_i = (r_{i+1/2}^3 - r_{i-1/2}^3)/3``
(the common 4*pi cancels) and the geometric pressure source in the momentum
equation ``S_i = p_i (A_{i+1/2} - A_{i-1/2})`` (the ``p dA/dr`` term, equal to
``2 p / r`` per unit volume in the continuum limit).  This form is exactly
well balanced: a uniform-pressure state at rest stays at rest.  The Hancock
predictor of the spherical scheme includes the primitive-form geometric
sources ``-2 rho u / r`` and ``-2 gamma p u / r``.  The origin ``r = 0`` is a
reflecting boundary (mirror ghost cells; the face area there is zero).

Outer boundaries are transmissive (zero-gradient ghost cells).

Time step: ``dt = CFL * min_i(w_i / (|u_i| + c_i))`` with the effective width
``w_i = 2 V_i / (A_{i-1/2} + A_{i+1/2})`` (``= dx`` in planar geometry and
away from the origin; ``2 dr / 3`` in the first spherical cell).  With the
plain ``dr``, MUSCL-Hancock is unstable in the first spherical cell for
CFL >~ 0.7 (round-off perturbations at r = 0 grow exponentially); the width
correction removes that at the default CFL 0.8.

Problems
--------
``shu_osher``      Shu & Osher (1989) shock / entropy-wave interaction,
                   x in [-5, 5], gamma = 1.4, t = 1.8.
``sod_spherical``  Spherical Sod blast: ball r < 0.5 at (rho, p) = (1, 1),
                   outside (0.125, 0.1), gamma = 1.4, t = 0.2, r in [0, 1]
                   (the outgoing shock is at r ~ 0.83 at t = 0.2, so the
                   outer boundary is never reached; this is checked).

Usage
-----
The stored files psph/exact/data/*_ref.txt were made with (about 1.5 min and
1 min on one core; numpy only)::

    python tools/fv_reference.py shu_osher --cells 16000 -o psph/exact/data/shu_osher_ref.txt
    python tools/fv_reference.py sod_spherical --cells 16000 -o psph/exact/data/sod_spherical_ref.txt

Comparison with an independent table, and a convergence study::

    python tools/fv_reference.py shu_osher --cells 8000 --check /work/shared/reference/shuosher_ref_8000.txt
    python tools/fv_reference.py shu_osher --convergence 2000 4000 8000 16000

Output files are plain text: comment lines (``#``) with the solver settings
and the generating command, then a ``# x rho u p`` header, then one line per
stored cell centre.  To keep the files small the rows are thinned with an
error-controlled criterion (``--thin TOL``, default 1e-5): a cell is left out
only when linear interpolation between the stored neighbours reproduces its
rho, u and p to TOL times the field's range.  Shocks, contacts and the
short entropy waves keep every cell; constant and smooth regions are thinned.
``--stride k`` in addition keeps only every k-th cell before thinning.  Stored
values are the computed cell values (nothing is averaged).
"""

import argparse
import math
import shlex
import sys
import time
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "Problem",
    "PROBLEMS",
    "Solution",
    "solve",
    "hllc_flux",
    "write_solution",
    "read_table",
    "l1_differences",
]


# --------------------------------------------------------------------------
# problem definitions
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class Problem:
    name: str
    geometry: str  # "planar" or "spherical"
    xmin: float
    xmax: float
    t_end: float
    gamma: float
    left_bc: str  # "transmissive" | "reflecting" | "periodic"
    right_bc: str
    init: object  # callable(x) -> (rho, u, p)
    description: str = ""


def _shu_osher_init(x):
    x = np.asarray(x, dtype=float)
    left = x < -4.0
    rho = np.where(left, 27.0 / 7.0, 1.0 + 0.2 * np.sin(5.0 * x))
    u = np.where(left, 4.0 * math.sqrt(35.0) / 9.0, 0.0)
    p = np.where(left, 31.0 / 3.0, 1.0)
    return rho, u, p


def _sod_spherical_init(r):
    r = np.asarray(r, dtype=float)
    inside = r < 0.5
    rho = np.where(inside, 1.0, 0.125)
    u = np.zeros_like(r)
    p = np.where(inside, 1.0, 0.1)
    return rho, u, p


PROBLEMS = {
    "shu_osher": Problem(
        name="shu_osher",
        geometry="planar",
        xmin=-5.0,
        xmax=5.0,
        t_end=1.8,
        gamma=1.4,
        left_bc="transmissive",
        right_bc="transmissive",
        init=_shu_osher_init,
        description=(
            "Shu-Osher shock/entropy-wave interaction: x<-4: rho=27/7, "
            "u=4*sqrt(35)/9, p=31/3; else rho=1+0.2*sin(5x), u=0, p=1"
        ),
    ),
    "sod_spherical": Problem(
        name="sod_spherical",
        geometry="spherical",
        xmin=0.0,
        xmax=1.0,
        t_end=0.2,
        gamma=1.4,
        left_bc="reflecting",
        right_bc="transmissive",
        init=_sod_spherical_init,
        description=(
            "spherical Sod: r<0.5: rho=1, p=1; r>0.5: rho=0.125, p=0.1; u=0"
        ),
    ),
}

# Default resolutions used for the stored files in psph/exact/data.
DEFAULT_CELLS = {"shu_osher": 16000, "sod_spherical": 16000}
# Default thinning tolerance (relative to each field's range) for stored files.
DEFAULT_THIN = 1e-5


# --------------------------------------------------------------------------
# numerics
# --------------------------------------------------------------------------
NG = 2  # ghost cells per side


def _limited_slope(dm, dp, limiter):
    """Limited slope from backward (dm) and forward (dp) differences."""
    if limiter == "minmod":
        return np.where(dm * dp > 0.0, np.sign(dm) * np.minimum(np.abs(dm), np.abs(dp)), 0.0)
    if limiter == "vanleer":
        prod = dm * dp
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(prod > 0.0, 2.0 * prod / (dm + dp), 0.0)
        return s
    if limiter == "mc":
        c = 0.5 * (dm + dp)
        m = np.minimum(np.minimum(2.0 * np.abs(dm), 2.0 * np.abs(dp)), np.abs(c))
        return np.where(dm * dp > 0.0, np.sign(c) * m, 0.0)
    if limiter == "none":  # first order
        return np.zeros_like(dm)
    raise ValueError(f"unknown limiter {limiter!r}")


def hllc_flux(rl, ul, pl, rr, ur, pr, gamma):
    """HLLC numerical flux (mass, momentum, energy) for arrays of L/R states.

    Wave speeds: Einfeldt estimates S_L = min(u_L - c_L, u~ - c~),
    S_R = max(u_R + c_R, u~ + c~) with Roe averages (~).
    """
    g1 = gamma - 1.0
    cl = np.sqrt(gamma * pl / rl)
    cr = np.sqrt(gamma * pr / rr)
    El = pl / g1 + 0.5 * rl * ul * ul
    Er = pr / g1 + 0.5 * rr * ur * ur
    # Roe averages
    srl = np.sqrt(rl)
    srr = np.sqrt(rr)
    w = 1.0 / (srl + srr)
    ut = (srl * ul + srr * ur) * w
    Hl = (El + pl) / rl
    Hr = (Er + pr) / rr
    Ht = (srl * Hl + srr * Hr) * w
    ct = np.sqrt(np.maximum(g1 * (Ht - 0.5 * ut * ut), 1e-300))
    SL = np.minimum(ul - cl, ut - ct)
    SR = np.maximum(ur + cr, ut + ct)
    ml = rl * (SL - ul)
    mr = rr * (SR - ur)
    Ss = (pr - pl + ul * ml - ur * mr) / (ml - mr)

    # physical fluxes
    Fl0 = rl * ul
    Fl1 = Fl0 * ul + pl
    Fl2 = (El + pl) * ul
    Fr0 = rr * ur
    Fr1 = Fr0 * ur + pr
    Fr2 = (Er + pr) * ur

    # star states
    fl = ml / (SL - Ss)
    Usl0 = fl
    Usl1 = fl * Ss
    Usl2 = fl * (El / rl + (Ss - ul) * (Ss + pl / ml))
    fr = mr / (SR - Ss)
    Usr0 = fr
    Usr1 = fr * Ss
    Usr2 = fr * (Er / rr + (Ss - ur) * (Ss + pr / mr))

    F = np.empty((3,) + np.shape(rl))
    # select the region of the Riemann fan containing x/t = 0
    m_l = SL >= 0.0
    m_sl = Ss >= 0.0
    m_r = SR <= 0.0
    for k, (Flk, Frk, Ulk, Urk, Uslk, Usrk) in enumerate(
        (
            (Fl0, Fr0, rl, rr, Usl0, Usr0),
            (Fl1, Fr1, Fl0, Fr0, Usl1, Usr1),
            (Fl2, Fr2, El, Er, Usl2, Usr2),
        )
    ):
        F[k] = np.where(
            m_l, Flk,
            np.where(m_sl, Flk + SL * (Uslk - Ulk),
                     np.where(m_r, Frk, Frk + SR * (Usrk - Urk))),
        )
    return F


@dataclass
class Solution:
    problem: Problem
    x: np.ndarray
    rho: np.ndarray
    u: np.ndarray
    p: np.ndarray
    t: float
    cells: int
    cfl: float
    limiter: str
    scheme: str
    steps: int
    wall: float
    info: dict = field(default_factory=dict)


class _Grid:
    def __init__(self, problem: Problem, cells: int):
        self.n = cells
        self.dx = (problem.xmax - problem.xmin) / cells
        self.xf = problem.xmin + self.dx * np.arange(cells + 1)  # faces
        self.xc = problem.xmin + self.dx * (np.arange(cells) + 0.5)  # centres
        self.spherical = problem.geometry == "spherical"
        if self.spherical:
            if problem.xmin < 0.0:
                raise ValueError("spherical grid needs r >= 0")
            self.A = self.xf ** 2
            self.V = (self.xf[1:] ** 3 - self.xf[:-1] ** 3) / 3.0
            self.dA = self.A[1:] - self.A[:-1]
            # ratio dA/V (-> 2/r for r >> dr); used in the Hancock predictor
            # through the primitive-form source -2 u/r
            self.two_over_r = self.dA / self.V
            # effective cell width for the time-step limit: 2 V / (A_- + A_+)
            # (= dr away from the origin, 2 dr / 3 in the first cell).  With
            # the plain dr, MUSCL-Hancock is unstable in the first cell for
            # CFL >~ 0.7 (V/A = dr/3 there): perturbations at r = 0 grow.
            self.width = 2.0 * self.V / (self.A[:-1] + self.A[1:])
        else:
            self.A = np.ones(cells + 1)
            self.V = np.full(cells, self.dx)
            self.dA = np.zeros(cells)
            self.two_over_r = np.zeros(cells)
            self.width = np.full(cells, self.dx)


def _fill_ghosts(W, problem: Problem):
    """W has shape (3, n + 2*NG); fill ghosts in place."""
    n = W.shape[1] - 2 * NG
    for side, bc in (("left", problem.left_bc), ("right", problem.right_bc)):
        for g in range(NG):
            if side == "left":
                dst = NG - 1 - g
                src_mirror = NG + g
                src_edge = NG
                src_per = NG + n - 1 - g
            else:
                dst = NG + n + g
                src_mirror = NG + n - 1 - g
                src_edge = NG + n - 1
                src_per = NG + g
            if bc == "transmissive":
                W[:, dst] = W[:, src_edge]
            elif bc == "reflecting":
                W[:, dst] = W[:, src_mirror]
                W[1, dst] = -W[1, src_mirror]
            elif bc == "periodic":
                W[:, dst] = W[:, src_per]
            else:
                raise ValueError(f"unknown boundary condition {bc!r}")


def _prim_to_cons(rho, u, p, gamma):
    return np.array([rho, rho * u, p / (gamma - 1.0) + 0.5 * rho * u * u])


def _cons_to_prim(U, gamma):
    rho = U[0]
    u = U[1] / rho
    p = (gamma - 1.0) * (U[2] - 0.5 * rho * u * u)
    return rho, u, p


def _face_states(W, limiter):
    """Limited slopes for cells 1..m-2 of the padded array W (shape (3, m))."""
    d = np.diff(W, axis=1)  # d[:, j] = W[:, j+1] - W[:, j]
    return _limited_slope(d[:, :-1], d[:, 1:], limiter)  # slopes of cells 1..m-2


def _rhs(U, grid: _Grid, problem: Problem, limiter, W_pad):
    """Semi-discrete RHS dU/dt (method of lines) for interior cells."""
    g = problem.gamma
    n = grid.n
    rho, u, p = _cons_to_prim(U, g)
    W_pad[:, NG:NG + n] = (rho, u, p)
    _fill_ghosts(W_pad, problem)
    D = _face_states(W_pad, limiter)  # slopes for padded cells 1..n+2 (shape (3, n+2))
    Wc = W_pad[:, 1:-1]
    WL = Wc - 0.5 * D  # left-face value of each cell
    WR = Wc + 0.5 * D  # right-face value
    # face j (j=0..n) between padded cells NG-1+j and NG+j -> indices j and j+1 in Wc
    F = hllc_flux(WR[0, :-1], WR[1, :-1], WR[2, :-1], WL[0, 1:], WL[1, 1:], WL[2, 1:], g)
    AF = F * grid.A
    dU = -(AF[:, 1:] - AF[:, :-1]) / grid.V
    if grid.spherical:
        dU[1] += p * grid.dA / grid.V
    return dU


def _max_signal(U, gamma, width=None):
    """max(|u| + c), or with ``width`` max((|u| + c) / width) (an inverse time)."""
    rho, u, p = _cons_to_prim(U, gamma)
    if np.any(rho <= 0.0) or np.any(p <= 0.0) or not np.all(np.isfinite(U)):
        raise FloatingPointError("non-positive density/pressure or NaN in solution")
    s = np.abs(u) + np.sqrt(gamma * p / rho)
    if width is not None:
        s = s / width
    return float(np.max(s))


def solve(
    problem: Problem | str,
    cells: int,
    cfl: float = 0.8,
    limiter: str = "mc",
    scheme: str = "hancock",
    t_end: float | None = None,
    init=None,
    max_steps: int = 10_000_000,
) -> Solution:
    """Run the finite-volume solver; return the solution at ``t_end``.

    ``init`` may override the problem's initial condition (callable x ->
    (rho, u, p)); ``t_end`` overrides the end time.
    """
    if isinstance(problem, str):
        problem = PROBLEMS[problem]
    if scheme not in ("hancock", "rk2"):
        raise ValueError(f"unknown scheme {scheme!r}")
    t_end = problem.t_end if t_end is None else float(t_end)
    init = problem.init if init is None else init
    g = problem.gamma
    grid = _Grid(problem, cells)
    rho0, u0, p0 = (np.asarray(a, dtype=float) for a in init(grid.xc))
    U = _prim_to_cons(rho0, u0, p0, g)
    W_pad = np.empty((3, cells + 2 * NG))
    t = 0.0
    steps = 0
    t0 = time.perf_counter()
    while t < t_end * (1.0 - 1e-14):
        dt = cfl / _max_signal(U, g, grid.width)
        if t + dt >= t_end:
            dt = t_end - t
        if scheme == "rk2":
            U1 = U + dt * _rhs(U, grid, problem, limiter, W_pad)
            _max_signal(U1, g)
            U = 0.5 * (U + U1 + dt * _rhs(U1, grid, problem, limiter, W_pad))
        else:
            U = _hancock_step(U, dt, grid, problem, limiter, W_pad)
        t += dt
        steps += 1
        if steps > max_steps:
            raise RuntimeError("too many steps")
    wall = time.perf_counter() - t0
    _max_signal(U, g)
    rho, u, p = _cons_to_prim(U, g)
    # did any wave reach a transmissive boundary? (the boundary cells still
    # hold their initial values if not; the stored problems are set up so
    # that nothing leaves the domain before t_end)
    disturbed = {}
    for side, bc, i in (("left", problem.left_bc, 0), ("right", problem.right_bc, -1)):
        if bc == "transmissive":
            disturbed[side] = bool(
                abs(rho[i] - rho0[i]) > 1e-9 * abs(rho0[i])
                or abs(u[i] - u0[i]) > 1e-9 * (1.0 + abs(u0[i]))
                or abs(p[i] - p0[i]) > 1e-9 * abs(p0[i])
            )
    info = {"boundary_disturbed": disturbed}
    return Solution(problem, grid.xc.copy(), rho, u, p, t, cells, cfl, limiter, scheme, steps, wall,
                    info)


def _hancock_step(U, dt, grid: _Grid, problem: Problem, limiter, W_pad):
    """One MUSCL-Hancock step (primitive-variable predictor, Toro sec. 14.4)."""
    g = problem.gamma
    n = grid.n
    rho, u, p = _cons_to_prim(U, g)
    W_pad[:, NG:NG + n] = (rho, u, p)
    _fill_ghosts(W_pad, problem)
    D = _face_states(W_pad, limiter)  # slopes of padded cells 1..n+2
    Wc = W_pad[:, 1:-1]
    r_, u_, p_ = Wc
    drho, du, dp = D
    h = 0.5 * dt / grid.dx
    # primitive-form predictor: W_t + A(W) W_x = S(W)
    pr_r = -h * (u_ * drho + r_ * du)
    pr_u = -h * (u_ * du + dp / r_)
    pr_p = -h * (g * p_ * du + u_ * dp)
    if grid.spherical:
        # geometric sources -2 rho u / r, -2 gamma p u / r (2/r -> dA/V)
        tor = np.empty(n + 2)
        tor[1:-1] = grid.two_over_r
        # ghost cells: the mirror ghost at r < 0 has u -> -u and 1/r -> -1/r, so
        # its source mirrors that of cell 0 (it only enters the r = 0 flux,
        # which has zero area); the outer ghost copies the last cell.
        tor[0] = -grid.two_over_r[0] if problem.left_bc == "reflecting" else grid.two_over_r[0]
        tor[-1] = grid.two_over_r[-1]
        pr_r = pr_r - 0.5 * dt * tor * r_ * u_
        pr_p = pr_p - 0.5 * dt * tor * g * p_ * u_
    Wbar = Wc + np.array([pr_r, pr_u, pr_p])
    WL = Wbar - 0.5 * D
    WR = Wbar + 0.5 * D
    F = hllc_flux(WR[0, :-1], WR[1, :-1], WR[2, :-1], WL[0, 1:], WL[1, 1:], WL[2, 1:], g)
    AF = F * grid.A
    Unew = U - dt * (AF[:, 1:] - AF[:, :-1]) / grid.V
    if grid.spherical:
        # pressure at the half time level (cell centre of the predicted state)
        p_half = Wbar[2, 1:-1]
        Unew[1] += dt * p_half * grid.dA / grid.V
    return Unew


# --------------------------------------------------------------------------
# I/O and comparison
# --------------------------------------------------------------------------
def thin_indices(fields, tol, max_gap=None):
    """Indices of a subset of points reproducing ``fields`` by linear interpolation.

    Error-controlled thinning (Douglas-Peucker on several fields at once): a
    point is dropped only if linear interpolation between the kept
    neighbours reproduces every field at every dropped point to within
    ``tol * (max(f) - min(f))``.  Discontinuities and short waves therefore
    keep their full resolution while constant/smooth regions are thinned.
    ``max_gap`` (cells) optionally limits the spacing of kept points.
    """
    fields = [np.asarray(f, dtype=float) for f in fields]
    n = fields[0].size
    if n <= 2 or tol <= 0.0:
        return np.arange(n)
    scales = [max(float(np.ptp(f)), 1e-300) for f in fields]
    keep = np.zeros(n, bool)
    keep[0] = keep[-1] = True
    stack = [(0, n - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        k = np.arange(i + 1, j)
        w = (k - i) / (j - i)
        err = np.zeros(k.size)
        for f, sc in zip(fields, scales):
            err = np.maximum(err, np.abs(f[i] + w * (f[j] - f[i]) - f[k]) / sc)
        m = int(np.argmax(err))
        if err[m] > tol or (max_gap is not None and j - i > max_gap):
            mid = int(k[m]) if err[m] > tol else (i + j) // 2
            keep[mid] = True
            stack.append((i, mid))
            stack.append((mid, j))
    return np.flatnonzero(keep)


def write_solution(sol: Solution, path, stride: int = 1, thin: float = 0.0,
                   max_gap=None, command: str | None = None):
    """Write a subset of the cell centres as text (x rho u p).

    ``stride``: keep every ``stride``-th cell (first index ``stride // 2``);
    ``thin`` > 0: then drop further cells by error-controlled thinning
    (:func:`thin_indices`) with relative tolerance ``thin``.  Stored values
    are exact cell values; nothing is averaged.
    """
    stride = max(1, int(stride))
    idx = np.arange(stride // 2, sol.cells, stride)
    if thin > 0.0:
        sub = thin_indices([sol.rho[idx], sol.u[idx], sol.p[idx]], thin, max_gap)
        idx = idx[sub]
    pb = sol.problem
    lines = [
        f"# psph finite-volume reference solution: {pb.name}",
        f"# problem: {pb.description}",
        f"# solver: tools/fv_reference.py, 1D Euler, {pb.geometry} geometry, MUSCL ({sol.limiter} limiter on "
        f"primitive variables) + {'MUSCL-Hancock' if sol.scheme == 'hancock' else 'SSP-RK2'}, "
        f"HLLC flux (Einfeldt speeds), ideal gas",
        f"# domain = [{pb.xmin:g}, {pb.xmax:g}]; boundaries: left {pb.left_bc}, right {pb.right_bc}",
        f"# cells = {sol.cells}",
        f"# stored rows = {idx.size} cell centres (stride = {stride}, thinning tolerance = {thin:g}"
        f"{'' if max_gap is None else f', max gap = {max_gap} cells'}; "
        f"linear interpolation between rows reproduces all computed cell values to "
        f"{thin:g} x field range)" if thin > 0 else
        f"# stored rows = {idx.size} cell centres (every {stride}-th cell, first index {stride // 2})",
        f"# cfl = {sol.cfl:g}",
        f"# steps = {sol.steps}",
        f"# time = {sol.t:.10g}",
        f"# gamma = {pb.gamma:g}",
    ]
    if command:
        lines.append(f"# command: {command}")
    lines.append("# x rho u p")
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")
        for i in idx:
            fh.write(f"{sol.x[i]:.10g} {sol.rho[i]:.8g} {_fmt_u(sol.u[i])} {sol.p[i]:.8g}\n")
    return idx


def _fmt_u(v):
    # velocities that are pure round-off (|u| < 1e-12) are written as 0
    if abs(v) < 1e-12:
        return "0"
    return f"{v:.8g}"


def read_table(path):
    """Read a ``x rho u p`` text table (comments start with #)."""
    a = np.loadtxt(path, comments="#")
    if a.ndim != 2 or a.shape[1] < 4:
        raise ValueError(f"{path}: expected at least 4 columns x rho u p")
    return {"x": a[:, 0], "rho": a[:, 1], "u": a[:, 2], "p": a[:, 3]}


def l1_differences(x, fields, ref, window=None):
    """L1 differences of (rho, u, p) between a solution (x, fields) and ``ref``.

    The solution is linearly interpolated onto ``ref['x']``.  Returns a dict
    name -> (mean |diff|, integral of |diff| dx).  ``window=(a, b)`` restricts
    to a <= x_ref <= b.
    """
    xr = ref["x"]
    m = np.ones(xr.shape, bool) if window is None else (xr >= window[0]) & (xr <= window[1])
    xr = xr[m]
    dxr = np.gradient(xr) if xr.size > 1 else np.ones(1)
    out = {}
    for k in ("rho", "u", "p"):
        d = np.abs(np.interp(xr, x, fields[k]) - ref[k][m])
        out[k] = (float(np.mean(d)), float(np.sum(d * dxr)))
    return out


def _print_l1(label, l1):
    print(
        f"{label}: L1 mean |d|  rho {l1['rho'][0]:.3e}  u {l1['u'][0]:.3e}  p {l1['p'][0]:.3e}"
        f"   | integral |d|dx  rho {l1['rho'][1]:.3e}  u {l1['u'][1]:.3e}  p {l1['p'][1]:.3e}"
    )


# --------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("problem", choices=sorted(PROBLEMS))
    ap.add_argument("--cells", type=int, default=None,
                    help="number of cells (default: %s)" % DEFAULT_CELLS)
    ap.add_argument("--cfl", type=float, default=0.8)
    ap.add_argument("--limiter", choices=["minmod", "vanleer", "mc", "none"], default="mc")
    ap.add_argument("--scheme", choices=["hancock", "rk2"], default="hancock")
    ap.add_argument("--stride", type=int, default=1,
                    help="store every k-th cell (default 1, i.e. all cells before thinning)")
    ap.add_argument("--thin", type=float, default=DEFAULT_THIN,
                    help="error-controlled thinning of the stored rows: drop a cell when linear "
                         "interpolation between kept cells reproduces rho, u, p there to THIN x "
                         "field range (default %(default)g; 0 disables)")
    ap.add_argument("--max-gap", type=int, default=None,
                    help="with --thin: at most this many cells between stored rows")
    ap.add_argument("-o", "--output", default=None, help="write the solution to this file")
    ap.add_argument("--check", default=None, metavar="FILE",
                    help="compare with an independent x rho u p table; print L1 differences")
    ap.add_argument("--window", type=float, nargs=2, default=None, metavar=("A", "B"),
                    help="restrict --check / --convergence L1 to A <= x <= B")
    ap.add_argument("--convergence", type=int, nargs="+", default=None, metavar="N",
                    help="run at these resolutions and print L1 differences between successive levels")
    args = ap.parse_args(argv)
    pb = PROBLEMS[args.problem]
    cells = args.cells or DEFAULT_CELLS[pb.name]

    if args.convergence:
        sols = []
        for n in args.convergence:
            s = solve(pb, n, cfl=args.cfl, limiter=args.limiter, scheme=args.scheme)
            print(f"{pb.name}: {n} cells, {s.steps} steps, {s.wall:.1f} s")
            sols.append(s)
        for a, b in zip(sols[:-1], sols[1:]):
            # interpolate the finer level onto the coarser level's centres
            l1 = l1_differences(b.x, vars(b), {"x": a.x, "rho": a.rho, "u": a.u, "p": a.p},
                                window=args.window)
            _print_l1(f"  |{a.cells} - {b.cells}|", l1)
        if args.check:
            ref = read_table(args.check)
            for s in sols:
                _print_l1(f"  {s.cells} vs {args.check}",
                          l1_differences(s.x, vars(s), ref, window=args.window))
        return 0

    sol = solve(pb, cells, cfl=args.cfl, limiter=args.limiter, scheme=args.scheme)
    print(f"{pb.name}: {cells} cells, {sol.steps} steps, t = {sol.t:.6g}, wall {sol.wall:.1f} s")
    for side, hit in sol.info["boundary_disturbed"].items():
        if hit:
            print(f"WARNING: a wave reached the {side} (transmissive) boundary", file=sys.stderr)
    if args.output:
        cmd = "python tools/fv_reference.py " + " ".join(shlex.quote(a) for a in
                                                        (sys.argv[1:] if argv is None else argv))
        idx = write_solution(sol, args.output, stride=args.stride, thin=args.thin,
                             max_gap=args.max_gap, command=cmd)
        print(f"wrote {args.output}: {idx.size} rows (stride {args.stride}, thin {args.thin:g})")
    if args.check:
        ref = read_table(args.check)
        _print_l1(f"vs {args.check}", l1_differences(sol.x, vars(sol), ref, window=args.window))
    return 0


if __name__ == "__main__":
    sys.exit(main())
