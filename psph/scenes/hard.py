"""Hard cases of the stability suite (``tools/stability_suite.py``, DESIGN.md section 3).

Each scene is small enough that a run takes a few seconds on one core, so the suite can
run every case x kernel x scheme; each reports its error against an exact solution (or
an analytic law) and the particle-level measures that show how a run goes wrong.

``strong_shock`` (1D)
    Toro (2009), "Riemann Solvers and Numerical Methods for Fluid Dynamics", 3rd ed.,
    section 4.3.3, table 4.1, test 3 (the left half of the Woodward-Colella blast wave):
    rho 1, p 1000 | rho 1, p 0.01, u = 0, gamma 1.4, x0 = 0.5, t = 0.012; pressure ratio
    1e5. Exact: p* = 460.894, u* = 19.5975, rho*_R = 5.99924 (a shell 0.047 thin between
    the contact at 0.7352 and the shock at 0.7822), rarefaction head at 0.0510.
``double_rarefaction`` (1D)
    Toro (2009) table 4.1 test 2, the "123" problem: rho 1, p 0.4, u -2 | u +2,
    gamma 1.4, t = 0.15; two rarefactions leave a near vacuum at x0 = 0.5: p* = 0.001894,
    rho* = 0.021852 (equal-mass particles there are 46 times further apart than at
    rho = 1, about one per support radius).
``noh`` (1D planar)
    Noh (1987), J. Comput. Phys. 72, 78: cold gas (rho 1, e = 1e-6) at u = +1 left of
    x0 = 0.5 and -1 right of it, gamma 5/3. Exact (planar): two shocks at x0 +- t/3,
    between them rho = 4, u = 0, p = 4/3, e = 1/2; outside the initial state. Wall
    heating: the first particles to stop at x0 take too much entropy (a density dip and
    an energy spike at x0).
``sedov`` (3D)
    Sedov (1959) / Taylor (1950) point blast: E = 1 in rho0 = 1 with p0 = 1e-5, gamma 5/3,
    periodic box [-0.5, 0.5)^3 (fcc lattice). Shock radius R(t) = xi0 (E t^2 / rho0)^(1/5),
    xi0 = 1.15167 for gamma 5/3 (Kamm & Timmes 2007, LA-UR-07-2849), 1.033 for 1.4;
    post-shock density (gamma + 1) / (gamma - 1) rho0 = 4 rho0. t = 0.044: R = 0.330.
``lattice`` (2D periodic)
    A uniform gas (rho 1, p 1, gamma 5/3) on a square lattice with random displacements of
    ``jitter`` dx, v = 0, run for ``n_cross`` support-radius sound crossings H / c0.
    Tests the tensile (pairing) instability: particles of a kernel whose force changes
    sign pair up (nearest-neighbour distance << dx). Pass: min pair distance >= 0.3 dx.

Run, for example: ``python -m psph.run strong_shock --set scheme=KD --set kernel=C4O2``.
Costs on one loaded core (NUMBA_NUM_THREADS=1, after the numba compile) are given in
each class docstring. The vacuum-edge case of the suite is the ``sphere`` scene with few
particles and few neighbours.
"""
from __future__ import annotations

import numpy as np

from ..config import ConfigError, Param, positive
from ..diagnostics_radial import bin_index, binned_terms, finish_binned
from ..exact.riemann import riemann_exact, wave_positions
from ..particles import FLUID, FROZEN, ParticleSet
from .base import Scene, finish_l1, l1_terms_1d, register
from .sod import tube_particles

FIELDS = ("rho", "v", "p", "e")


def _check_gamma(cfg):
    if cfg.gamma <= 1.0:
        raise ConfigError(f"gamma={cfg.gamma!r} is out of range; allowed: gamma > 1")


# ----------------------------------------------------------------------------------
# 1D Riemann problems with frozen buffers (the sod construction, with velocities)
# ----------------------------------------------------------------------------------
def _riemann_params(rho_l, u_l, p_l, rho_r, u_r, p_r, n_sph, gamma):
    return (
        Param("n_sph", n_sph, "particles per unit length at unit density (m = 1 / n_sph)", int,
              minimum=1, strict_min=True),
        positive("gamma", gamma, "adiabatic index"),
        Param("x0", 0.5, "position of the initial discontinuity"),
        positive("rho_l", rho_l, "left density"), Param("u_l", u_l, "left velocity"),
        positive("p_l", p_l, "left pressure"),
        positive("rho_r", rho_r, "right density"), Param("u_r", u_r, "right velocity"),
        positive("p_r", p_r, "right pressure"),
        positive("buffer", 2.0, "frozen buffer width beyond [0, 1], in units of H"),
    )


class RiemannTube(Scene):
    """A 1D Riemann problem on [0, 1] (the ``sod`` construction): equal masses
    m = 1 / n_sph, spacing m / rho on each side of x0, frozen buffers ``buffer`` H wide
    beyond [0, 1] carrying the initial states (they drift with their velocity, a piston
    that matches the exact solution while no wave reaches it). Metrics over the fluid in
    0 < x < 1: volume-weighted L1 of rho, v, p, e against the exact Riemann solution."""
    dim = 1

    @classmethod
    def validate(cls, cfg):
        if not 0.0 < cfg.x0 < 1.0:
            raise ConfigError(f"x0={cfg.x0!r} is out of range; allowed: 0 < x0 < 1")
        _check_gamma(cfg)

    def box(self):
        return np.array([-np.inf]), np.array([np.inf]), (False,)

    @classmethod
    def valid_until(cls, cfg) -> float:
        from .sod import Sod
        return Sod.tube_valid_until(cfg, cfg.u_l, cfg.u_r)

    @classmethod
    def valid_until_reason(cls, cfg) -> str:
        return ("the fastest wave of the exact Riemann solution reaches a frozen buffer "
                f"(buffer = {cfg.buffer:g} H beyond [0, 1], drifting with u_l, u_r)")

    @property
    def left(self):
        return (self.cfg.rho_l, self.cfg.u_l, self.cfg.p_l)

    @property
    def right(self):
        return (self.cfg.rho_r, self.cfg.u_r, self.cfg.p_r)

    def initial_particles(self):
        return tube_particles(self.cfg, self.cfg.u_l, self.cfg.u_r)

    def reference(self, x, t):
        return riemann_exact(np.asarray(x), t, self.left, self.right, self.cfg.gamma,
                             x0=self.cfg.x0)

    def expected_momentum_change(self, t):
        # the fluid is pushed by the buffers' pressures at its two ends
        return np.array([(self.cfg.p_l - self.cfg.p_r) * t])

    def metric_terms(self, ps, t):
        n = ps.n_owned
        x = ps.x[:n, 0]
        window = (ps.kind[:n] == FLUID) & (x > 0.0) & (x < 1.0)
        ref = self.reference(x, t)
        terms = l1_terms_1d(ps, window, ref)
        terms.update(self.extra_terms(ps, t, window, ref))
        return terms

    def extra_terms(self, ps, t, window, ref):
        return {}

    def finish_metrics(self, terms, t):
        return finish_l1("", terms, FIELDS)


@register
class StrongShock(RiemannTube):
    """Toro test 3 (see the module doc): pressure ratio 1e5. Extra metrics: the peak
    density of the shocked shell relative to rho*_R (``shell_rho_max_rel``, exact 1; the
    shell is about 2.4 H thin, so a smoothed run stays below), and the shock position
    (the rightmost x where rho > (rho_R + rho*_R) / 2) minus the exact one, in units of H.

    Run: ``python -m psph.run strong_shock`` (1080 particles, 300 Courant steps: ~1 s on
    one loaded core)."""
    name = "strong_shock"
    summary = "strong shock tube (Toro test 3, p ratio 1e5), 1D, exact Riemann solution"
    # df_kd_jump = 2: DF particles within a pressure ratio of 2 of the 1e5 jump take the
    # KD form (measured, DF C4O4: L1(rho) 0.065, 21 % of particle-steps; with the general
    # 20 DF stops at step 69, the time step collapsing on cooling particles near the jump)
    defaults = {"H": 0.02, "t_end": 0.012, "dt": 1e-3, "dt_mode": "courant", "cfl": 0.3,
                "df_kd_jump": 2.0}
    params = _riemann_params(1.0, 0.0, 1000.0, 1.0, 0.0, 0.01, 1000, 1.4)

    def extra_terms(self, ps, t, window, ref):
        if t <= 0:
            return {}
        n = ps.n_owned
        x, rho = ps.x[:n, 0], ps.rho[:n]
        w = wave_positions(self.left, self.right, self.cfg.gamma, t, x0=self.cfg.x0)
        shell = window & (x > w["contact"]) & (x < w["right_shock"] + self.cfg.H)
        r_star = float(self.reference(np.array([0.5 * (w["contact"] + w["right_shock"])]), t)["rho"][0])
        half = 0.5 * (self.cfg.rho_r + r_star)
        front = window & (rho > half)
        return {"shell_rho_max": ("max", float(rho[shell].max(initial=0.0))),
                "x_front": ("max", float(x[front].max(initial=-np.inf)))}

    def finish_metrics(self, terms, t):
        out = finish_l1("", terms, FIELDS)
        if "shell_rho_max" in terms:
            w = wave_positions(self.left, self.right, self.cfg.gamma, t, x0=self.cfg.x0)
            r_star = float(self.reference(np.array([0.5 * (w["contact"] + w["right_shock"])]), t)["rho"][0])
            out["rho_star_R"] = r_star
            out["shell_rho_max_rel"] = terms["shell_rho_max"] / r_star
            out["shock_pos_err_H"] = (terms["x_front"] - w["right_shock"]) / self.cfg.H
        return out


@register
class DoubleRarefaction(RiemannTube):
    """Toro test 2, the "123" problem (see the module doc). Extra metrics in the near
    vacuum |x - x0| < H: the minimum density relative to the exact rho* (0.021852) and the
    maximum e relative to the exact e* = 0.21667 (None if no particle is left there);
    ``gap_H``, the largest distance between consecutive fluid particles in the window in
    units of H, and ``gap_rel`` the same relative to the exact spacing m / rho* at x0
    (1.14 H at the defaults): gap_rel >> 1 is an artificial vacuum (per rank: a gap
    across a slab face is missed).

    Run: ``python -m psph.run double_rarefaction`` (2160 particles, 150 Courant steps:
    ~1 s on one loaded core)."""
    name = "double_rarefaction"
    summary = "double rarefaction, the 123 problem (Toro test 2, near vacuum), 1D, exact"
    # h_mode = adaptive: the density falls 46-fold to rho*, where equal-mass particles
    # lie 1.14 H apart at the fixed H = 0.02: a support holds about one particle, so the
    # innermost particles lose their neighbours, feel no force and coast on (DF C4O4:
    # a gap of 5.5 exact spacings; KD's free-surface force holds them at 2.2). With
    # H_a = eta m / rho_a each keeps n_ngb neighbours (DF 0.82, KD 1.0; tools/NOTES.md,
    # "Robustness, session 4"); the method's setup pins h_mode = fixed.
    defaults = {"H": 0.02, "t_end": 0.15, "dt": 1e-3, "dt_mode": "courant", "cfl": 0.3,
                "h_mode": "adaptive"}
    params = _riemann_params(1.0, -2.0, 0.4, 1.0, 2.0, 0.4, 2000, 1.4)

    def extra_terms(self, ps, t, window, ref):
        if t <= 0:
            return {}
        n = ps.n_owned
        x = ps.x[:n, 0]
        centre = window & (np.abs(x - self.cfg.x0) < self.cfg.H)
        xs = np.sort(x[window])
        return {"centre_rho_min": ("min", float(ps.rho[:n][centre].min(initial=np.inf))),
                "centre_e_max": ("max", float(ps.e[:n][centre].max(initial=0.0))),
                "centre_count": ("sum", int(centre.sum())),
                "gap_max": ("max", float(np.diff(xs).max(initial=0.0)))}

    def finish_metrics(self, terms, t):
        out = finish_l1("", terms, FIELDS)
        if "centre_rho_min" in terms:
            ref = self.reference(np.array([self.cfg.x0]), t)
            have = terms["centre_count"] > 0
            out["centre_rho_min_rel"] = terms["centre_rho_min"] / float(ref["rho"][0]) if have else None
            out["centre_e_max_rel"] = terms["centre_e_max"] / float(ref["e"][0]) if have else None
            out["centre_particles"] = terms["centre_count"]
            out["gap_H"] = terms["gap_max"] / self.cfg.H
            out["gap_rel"] = terms["gap_max"] / (1.0 / (self.cfg.n_sph * float(ref["rho"][0])))
        return out


# ----------------------------------------------------------------------------------
# Noh
# ----------------------------------------------------------------------------------
def noh_exact(x, t, x0=0.5, gamma=5.0 / 3.0, rho0=1.0, u0=1.0, e0=0.0):
    """Planar Noh solution for gas at +u0 left of x0 and -u0 right of it (cold limit):
    shocks at x0 +- D t, D = (gamma - 1) u0 / 2; inside rho = rho0 (gamma + 1) / (gamma - 1),
    u = 0, e = u0^2 / 2, p = (gamma - 1) rho e; outside the initial state (p0 from e0)."""
    x = np.asarray(x, float)
    D = 0.5 * (gamma - 1.0) * u0
    inside = np.abs(x - x0) < D * t
    rho = np.where(inside, rho0 * (gamma + 1.0) / (gamma - 1.0), rho0)
    v = np.where(inside, 0.0, np.where(x < x0, u0, -u0))
    e = np.where(inside, 0.5 * u0 * u0, e0)
    return {"rho": rho, "v": v, "p": (gamma - 1.0) * rho * e, "e": e}


@register
class Noh(Scene):
    """Planar Noh problem (see the module doc). Equal masses m = rho0 / n_sph on a uniform
    lattice symmetric about x0 (no particle at x0); the gas streams in from both sides,
    so the set extends t_end + ``buffer`` H beyond [0, 1], the outermost ``buffer`` H
    frozen (pistons moving with the inflow). Metrics over the fluid in 0 < x < 1: L1 of
    rho, v, p, e against the exact solution; wall heating: ``wall_rho_dip`` = min rho over
    |x - x0| < H / rho_post - 1 (exact 0, negative for a dip) and ``wall_e_spike`` =
    max e there / e_post - 1; the shock position: the outermost |x - x0| with
    rho > (rho0 + rho_post) / 2, minus D t, in units of H (mean of both sides).

    Run: ``python -m psph.run noh`` (1162 particles, t = 0.6, about 640 Courant steps:
    ~2 s on one loaded core)."""
    name = "noh"
    dim = 1
    summary = "planar Noh problem (wall heating), 1D, exact solution"
    # df_kd_jump = 2, as strong_shock (a shock into cold gas: the KD form across it).
    # Measured with the mood fallback on (tools/NOTES.md, "Robustness layer, session 3"
    # and "Robustness, session 4"): with 10, DF stops on a collapsing time step with 5 of
    # the 9 kernels; with 2 and mood's a priori marks (the particles that pile up at the
    # wall are close pairs) all 9 reach t_end, 7 within the suite's bound (with 20: all
    # reach it, L1(rho) 0.53-0.96).
    defaults = {"H": 0.02, "t_end": 0.6, "dt": 1e-2, "dt_mode": "courant", "cfl": 0.3,
                "df_kd_jump": 2.0}
    params = (
        Param("n_sph", 500, "particles per unit length at rho0 (m = rho0 / n_sph)", int,
              minimum=1, strict_min=True),
        positive("gamma", 5.0 / 3.0, "adiabatic index"),
        positive("rho0", 1.0, "initial density"),
        positive("u0", 1.0, "inflow speed (+u0 left of x0, -u0 right of it)"),
        positive("e0", 1e-6, "initial specific internal energy (cold gas)"),
        positive("buffer", 2.0, "frozen piston width at both ends, in units of H"),
    )
    x0 = 0.5

    @classmethod
    def validate(cls, cfg):
        _check_gamma(cfg)

    @classmethod
    def valid_until(cls, cfg) -> float:
        """The inflow reaching x0 runs out when the frozen pistons (which move with the
        inflow, starting ``reach`` - ``buffer`` H from x0, ``reach`` built from the t_end
        the particles were made for) enter the metric window [0, 1]: t_end + H / u0."""
        return float(cfg.t_end + cfg.H / cfg.u0)

    @classmethod
    def valid_until_reason(cls, cfg) -> str:
        return (f"the frozen pistons enter the window [0, 1] (the set is built for "
                f"t_end = {cfg.t_end:g}; start a new run with a larger t_end instead)")

    def box(self):
        return np.array([-np.inf]), np.array([np.inf]), (False,)

    def initial_particles(self):
        c = self.cfg
        dx = 1.0 / c.n_sph
        reach = 0.5 + c.u0 * c.t_end + c.buffer * c.H + c.H  # x0 to each end
        k = np.arange(int(np.ceil(reach / dx)))
        half = self.x0 + dx * (k + 0.5)
        x = np.concatenate([(2 * self.x0 - half)[::-1], half])
        v = np.where(x < self.x0, c.u0, -c.u0)
        frozen = np.abs(x - self.x0) > reach - c.buffer * c.H
        kind = np.where(frozen, FROZEN, FLUID).astype(np.uint8)
        n = len(x)
        rho = np.full(n, c.rho0)
        e = np.full(n, c.e0)
        p = (c.gamma - 1.0) * rho * e
        return ParticleSet(1, x=x, v=v, m=np.full(n, c.rho0 * dx), e=e, rho=rho, p=p,
                           c=np.sqrt(c.gamma * p / rho), kind=kind)

    def reference(self, x, t):
        c = self.cfg
        return noh_exact(x, t, self.x0, c.gamma, c.rho0, c.u0, c.e0)

    def metric_terms(self, ps, t):
        c = self.cfg
        n = ps.n_owned
        x = ps.x[:n, 0]
        window = (ps.kind[:n] == FLUID) & (x > 0.0) & (x < 1.0)
        ref = self.reference(x, t)
        terms = l1_terms_1d(ps, window, ref)
        centre = window & (np.abs(x - self.x0) < c.H)
        rho_post = c.rho0 * (c.gamma + 1.0) / (c.gamma - 1.0)
        dense = window & (ps.rho[:n] > 0.5 * (c.rho0 + rho_post))
        terms.update({
            "wall_rho_min": ("min", float(ps.rho[:n][centre].min(initial=np.inf))),
            "wall_e_max": ("max", float(ps.e[:n][centre].max(initial=0.0))),
            "front_right": ("max", float((x[dense] - self.x0).max(initial=0.0))),
            "front_left": ("max", float((self.x0 - x[dense]).max(initial=0.0))),
        })
        return terms

    def finish_metrics(self, terms, t):
        c = self.cfg
        out = finish_l1("", terms, FIELDS)
        rho_post = c.rho0 * (c.gamma + 1.0) / (c.gamma - 1.0)
        out["wall_rho_dip"] = terms["wall_rho_min"] / rho_post - 1.0
        out["wall_e_spike"] = terms["wall_e_max"] / (0.5 * c.u0 ** 2) - 1.0
        D = 0.5 * (c.gamma - 1.0) * c.u0
        out["shock_pos_err_H"] = (0.5 * (terms["front_right"] + terms["front_left"]) - D * t) / c.H
        return out


# ----------------------------------------------------------------------------------
# Sedov-Taylor blast
# ----------------------------------------------------------------------------------
_FCC_BASIS = np.array([[0.0, 0.0, 0.0], [0.5, 0.5, 0.0], [0.5, 0.0, 0.5], [0.0, 0.5, 0.5]])
#: Sedov-Taylor constant xi0 of R = xi0 (E t^2 / rho)^(1/5), Kamm & Timmes (2007)
SEDOV_XI0 = {5.0 / 3.0: 1.15167, 1.4: 1.033}


def fcc_box(n_cells: int, lo: float, L: float) -> np.ndarray:
    """fcc points filling the periodic cube [lo, lo + L)^3 with ``n_cells`` cubic cells per
    axis (4 n^3 points; a site at the cube's centre when n_cells is even)."""
    i = np.arange(n_cells, dtype=float)
    cells = np.stack(np.meshgrid(i, i, i, indexing="ij"), axis=-1).reshape(-1, 3)
    return lo + ((cells[:, None, :] + _FCC_BASIS[None]) * (L / n_cells)).reshape(-1, 3)


def sedov_xi0(gamma: float) -> float:
    for g, xi in SEDOV_XI0.items():
        if abs(g - gamma) < 1e-9:
            return xi
    raise ConfigError(f"gamma={gamma!r}: the Sedov constant is tabulated for 5/3 and 1.4 only")


@register
class Sedov(Scene):
    """Sedov-Taylor point blast in 3D (see the module doc). Equal masses on an fcc lattice
    of ``n_cells``^3 cubic cells in the periodic box [-0.5, 0.5)^3 (4 n_cells^3 particles,
    a site at the origin), mean spacing dx = 1 / (4^(1/3) n_cells), H = h_over_dx dx (H = 0,
    the default, means "derive"). The energy E goes into the particles with r < r_dep H,
    weighted by the positive Wendland C2 shape (1 - r/r_dep)^4 (1 + 4 r/r_dep), the same for
    every kernel; all other particles carry e0 = p0 / ((gamma - 1) rho0).

    Metrics (mass-weighted radial profile of rho in bins dr = dx / 2 over r < 0.5, empty
    bins left out): ``R_peak`` the radius of the maximum of the profile (parabola through
    the top three bins), ``R_peak_rel_err`` = R_peak / R(t) - 1; ``R_front_rel_err``
    likewise for the outer half-height radius (where the profile falls to
    (rho_peak + rho_amb) / 2: the middle of the smoothed front); ``rho_peak_ratio`` =
    binned peak / ((gamma+1)/(gamma-1) rho0), ``rho_max_ratio`` the same for the densest
    particle; ``rho_ambient_rel`` = rho_amb / rho0 - 1, rho_amb the mass-weighted density
    in the box corners r >= 0.5 (ahead of every front: the summation bias of the kernel
    on the lattice, 0.3 % for C2O2 but 20 % for C6O6 at 2.7 dx).

    At the default size the shock is at R = 2.3 H: the front is smeared over about 2 H,
    so the peak density reaches only about 1.4 rho0 (exact 4 rho0) while R_peak is within
    2 % of R for C2O2 (measured). The test is of survival and of the shock's position.

    Run: ``python -m psph.run sedov --set scheme=KD --set kernel=C2O2`` (6912 particles,
    t = 0.044, 77 Courant steps: ~6 s on one loaded core)."""
    name = "sedov"
    dim = 3
    summary = "Sedov-Taylor point blast, 3D periodic box, analytic shock radius"
    defaults = {"H": 0.0, "t_end": 0.044, "dt": 1e-2, "dt_mode": "courant", "cfl": 0.3}
    params = (
        Param("n_cells", 12, "fcc cubic cells per axis of the unit box (4 n^3 particles)", int,
              minimum=2),
        positive("h_over_dx", 2.7, "support radius in mean spacings, H = h_over_dx dx "
                 "(2.7: about 80 neighbours); used when H = 0"),
        positive("gamma", 5.0 / 3.0, "adiabatic index (5/3 or 1.4: xi0 is tabulated)"),
        positive("E", 1.0, "blast energy"),
        positive("rho0", 1.0, "ambient density"),
        positive("p0", 1e-5, "ambient pressure"),
        positive("r_dep", 1.0, "deposit radius in units of H"),
    )

    def __init__(self, cfg):
        super().__init__(cfg)
        self.xi0 = sedov_xi0(cfg.gamma)

    @classmethod
    def validate(cls, cfg):
        _check_gamma(cfg)
        sedov_xi0(cfg.gamma)
        if cfg.n_cells % 2:
            raise ConfigError(f"n_cells={cfg.n_cells!r} must be even (a lattice site at the centre)")

    @staticmethod
    def spacing(values) -> float:
        """Mean fcc spacing (volume per particle dx^3) of a config or values dict."""
        return 1.0 / (4.0 ** (1.0 / 3.0) * values["n_cells"])

    @classmethod
    def derive(cls, values: dict) -> dict:
        """H = h_over_dx dx when H = 0 (no layer set it); called by psph.config.resolve."""
        if values["H"] > 0.0:
            return values
        return {**values, "H": values["h_over_dx"] * cls.spacing(values)}

    def box(self):
        return np.full(3, -0.5), np.full(3, 0.5), (True, True, True)

    def R_exact(self, t) -> float:
        c = self.cfg
        return self.xi0 * (c.E * t * t / c.rho0) ** 0.2

    @classmethod
    def valid_until(cls, cfg) -> float:
        """The blast (R = xi0 (E t^2 / rho0)^(1/5)) reaching the faces of the periodic
        unit box, where it meets its images: t = sqrt(rho0 / E) (0.5 / xi0)^(5/2)."""
        return float(np.sqrt(cfg.rho0 / cfg.E) * (0.5 / sedov_xi0(cfg.gamma)) ** 2.5)

    @classmethod
    def valid_until_reason(cls, cfg) -> str:
        return "the blast wave reaches the faces of the periodic box and meets its images"

    def initial_particles(self):
        c = self.cfg
        x = fcc_box(c.n_cells, -0.5, 1.0)
        n = len(x)
        m = c.rho0 / n
        r = np.sqrt((x * x).sum(axis=1))
        q = np.minimum(r / (c.r_dep * c.H), 1.0)
        w = (1.0 - q) ** 4 * (1.0 + 4.0 * q)
        e = np.full(n, c.p0 / ((c.gamma - 1.0) * c.rho0)) + c.E * w / (m * w.sum())
        return ParticleSet(3, x=x, m=np.full(n, m), e=e, rho=np.full(n, c.rho0))

    def _edges(self):
        dr = 0.5 * self.spacing(self.cfg)
        return np.arange(0.0, 0.5 + 0.5 * dr, dr)

    def metric_terms(self, ps, t):
        n = ps.n_owned
        r = np.sqrt((ps.x[:n] ** 2).sum(axis=1))
        edges = self._edges()
        terms = binned_terms("prof_", bin_index(r, edges), len(edges) - 1, ps.m[:n],
                             {"rho": ps.rho[:n]})
        terms["rho_max"] = ("max", float(ps.rho[:n].max(initial=0.0)))
        amb = r >= 0.5  # the box corners: at least 0.5 from the blast and all its images
        terms["amb_m"] = ("sum", float(ps.m[:n][amb].sum()))
        terms["amb_mrho"] = ("sum", float((ps.m[:n] * ps.rho[:n])[amb].sum()))
        return terms

    def finish_metrics(self, terms, t):
        c = self.cfg
        edges = self._edges()
        mid = 0.5 * (edges[1:] + edges[:-1])
        prof = finish_binned("prof_", terms, ("rho",))["rho"]  # NaN in empty bins
        ok = np.isfinite(prof)
        r_ok, p_ok = mid[ok], prof[ok]       # near the centre some lattice shells are empty
        k = int(np.argmax(p_ok))
        R_peak = r_ok[k]
        if 0 < k < len(p_ok) - 1:  # vertex of the parabola through the top three bins
            (x0, x1, x2), (a, b, cc) = r_ok[k - 1:k + 2], p_ok[k - 1:k + 2]
            den = (x1 - x0) * (x2 - x1) * (x2 - x0)
            A = ((cc - b) * (x1 - x0) - (b - a) * (x2 - x1)) / den
            if A < 0:
                R_peak = 0.5 * (x0 + x1) - (b - a) / ((x1 - x0) * 2 * A)
        rho_amb = terms["amb_mrho"] / terms["amb_m"] if terms["amb_m"] > 0 else c.rho0
        half = 0.5 * (p_ok[k] + rho_amb)
        out_k = np.flatnonzero(p_ok[k:] < half)
        R_front = np.nan
        if len(out_k):  # linear interpolation between the last bin above and first below
            j = k + int(out_k[0])
            f = (p_ok[j - 1] - half) / (p_ok[j - 1] - p_ok[j])
            R_front = r_ok[j - 1] + f * (r_ok[j] - r_ok[j - 1])
        R = self.R_exact(t) if t > 0 else 0.0
        jump = (c.gamma + 1.0) / (c.gamma - 1.0)
        return {"R_exact": R, "R_peak": float(R_peak), "R_front": float(R_front),
                "R_peak_rel_err": float(R_peak / R - 1.0) if R > 0 else None,
                "R_front_rel_err": float(R_front / R - 1.0) if R > 0 else None,
                "rho_peak_ratio": float(p_ok[k] / (jump * c.rho0)),
                "rho_max_ratio": float(terms["rho_max"] / (jump * c.rho0)),
                "rho_ambient_rel": float(rho_amb / c.rho0 - 1.0),
                "profile_r": r_ok.tolist(), "profile_rho": p_ok.tolist()}


# ----------------------------------------------------------------------------------
# perturbed lattice (tensile / pairing instability)
# ----------------------------------------------------------------------------------
def nearest_distance_periodic(x: np.ndarray, L: np.ndarray, chunk: int = 512) -> np.ndarray:
    """Distance from each point to its nearest other point, minimum image in a periodic
    box of side lengths L (O(N^2) in chunks; meant for the suite's few thousand points)."""
    n = len(x)
    out = np.empty(n)
    for s in range(0, n, chunk):
        d = x[s:s + chunk, None, :] - x[None, :, :]
        d -= L * np.round(d / L)
        r2 = (d * d).sum(axis=2)
        r2[np.arange(len(r2)), np.arange(s, s + len(r2))] = np.inf
        out[s:s + chunk] = np.sqrt(r2.min(axis=1))
    return out


@register
class Lattice(Scene):
    """Long-time relaxation of a perturbed lattice, 2D periodic (see the module doc).
    ``n_side``^2 particles on a square lattice of spacing dx = L / n_side in the periodic
    box [0, L)^2, each displaced by a uniform random vector of +- ``jitter`` dx per axis
    (seeded), v = 0, e = p0 / ((gamma - 1) rho0), rho from the summation. H = h_over_dx dx
    and t_end = n_cross H / c0 when given as 0 (the defaults).

    Metrics (min-image displacement from the particle's own lattice site, by id):
    ``disp_rms_dx``, ``disp_max_dx`` in units of dx (initially about 0.04 and 0.07);
    ``min_pair_dx`` the smallest nearest-neighbour distance / dx (initially >= 0.9);
    ``paired_frac`` the fraction of particles with a neighbour closer than 0.5 dx;
    ``paired`` = min_pair_dx < 0.3; ``v_rms_c0`` the rms speed / c0. Pair distances are
    over the owned particles of each rank (their minimum over ranks misses pairs across a
    slab face: exact on one rank).

    Run: ``python -m psph.run lattice`` (1024 particles, 20 crossings, about 270 Courant
    steps: ~1.5 s on one loaded core)."""
    name = "lattice"
    dim = 2
    summary = "perturbed lattice relaxation (pairing instability), 2D periodic"
    defaults = {"H": 0.0, "t_end": 0.0, "dt": 1e-1, "dt_mode": "courant", "cfl": 0.3}
    params = (
        Param("n_side", 32, "particles per axis", int, minimum=4),
        positive("L", 1.0, "box side"),
        positive("h_over_dx", 4.0, "support radius in lattice spacings (used when H = 0)"),
        Param("jitter", 0.05, "random displacement, +- jitter dx per axis", float, minimum=0.0),
        Param("seed", 1, "random seed of the displacements", int),
        positive("n_cross", 20.0, "run time in sound crossings H / c0 (used when t_end = 0)"),
        positive("gamma", 5.0 / 3.0, "adiabatic index"),
        positive("rho0", 1.0, "density"),
        positive("p0", 1.0, "pressure"),
    )

    @classmethod
    def validate(cls, cfg):
        _check_gamma(cfg)
        if cfg.jitter >= 0.5:
            raise ConfigError(f"jitter={cfg.jitter!r} is out of range; allowed: jitter < 0.5")

    @classmethod
    def derive(cls, values: dict) -> dict:
        """H = h_over_dx dx if H = 0; t_end = n_cross H / c0 if t_end = 0 (the defaults:
        no layer set them); called by psph.config.resolve."""
        v = dict(values)
        if v["H"] <= 0.0:
            v["H"] = v["h_over_dx"] * v["L"] / v["n_side"]
        if v["t_end"] <= 0.0:
            v["t_end"] = float(v["n_cross"] * v["H"] / np.sqrt(v["gamma"] * v["p0"] / v["rho0"]))
        return v

    @property
    def dx(self):
        return self.cfg.L / self.cfg.n_side

    def box(self):
        return np.zeros(2), np.full(2, self.cfg.L), (True, True)

    def sites(self):
        dx = self.dx
        i = (np.arange(self.cfg.n_side) + 0.5) * dx
        return np.stack(np.meshgrid(i, i, indexing="ij"), axis=-1).reshape(-1, 2)

    def initial_particles(self):
        c = self.cfg
        s = self.sites()
        rng = np.random.default_rng(c.seed)
        x = np.mod(s + rng.uniform(-c.jitter, c.jitter, s.shape) * self.dx, c.L)
        n = len(x)
        return ParticleSet(2, x=x, m=np.full(n, c.rho0 * self.dx ** 2),
                           e=np.full(n, c.p0 / ((c.gamma - 1.0) * c.rho0)), rho=np.full(n, c.rho0))

    def metric_terms(self, ps, t):
        n = ps.n_owned
        L = np.full(2, self.cfg.L)
        x = ps.x[:n]
        d = x - self.sites()[ps.id[:n]]
        d -= L * np.round(d / L)
        disp = np.sqrt((d * d).sum(axis=1)) / self.dx
        near = nearest_distance_periodic(x, L) / self.dx if n > 1 else np.full(n, np.inf)
        return {"n": ("sum", int(n)), "disp2": ("sum", float((disp ** 2).sum())),
                "disp_max": ("max", float(disp.max(initial=0.0))),
                "near_min": ("min", float(near.min(initial=np.inf))),
                "n_paired": ("sum", int((near < 0.5).sum())),
                "v2": ("sum", float((ps.v[:n] ** 2).sum()))}

    def finish_metrics(self, terms, t):
        c = self.cfg
        n = max(terms["n"], 1)
        c0 = np.sqrt(c.gamma * c.p0 / c.rho0)
        return {"disp_rms_dx": float(np.sqrt(terms["disp2"] / n)), "disp_max_dx": terms["disp_max"],
                "min_pair_dx": terms["near_min"], "paired_frac": terms["n_paired"] / n,
                "paired": bool(terms["near_min"] < 0.3), "v_rms_c0": float(np.sqrt(terms["v2"] / n)) / c0,
                "n_cross": float(t * c0 / c.H)}
