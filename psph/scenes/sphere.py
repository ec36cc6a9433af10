"""Free expansion of a uniform gas ball into vacuum (3D).

Davydov, Stoyanovskaya, Savvateeva, Snytnikov, Commun. Comput. Phys. 38(2), 439 (2025).
A ball of radius R0, uniform density rho0, at rest, with the parabolic pressure
p0 (1 - r^2/R0^2), expands homologously (exact solution: :class:`psph.exact.gasball.GasBall`):
with xi = r / R(t), v = r Rdot/R, rho = rho0 (R0/R)^3, p = p0 (R0/R)^(3 gamma) (1 - xi^2),
Rdot^2 = U^2 (1 - (R0/R)^(3(gamma-1))), U^2 = 4 p0 / (3 (gamma-1) rho0). R0 = rho0 = p0 = 1,
gamma = 1.4: U = 1.8257, R(1) = 1.782549; gamma = 5/3 (``--set gamma=1.6666666666666667``):
R = sqrt(1 + U^2 t^2), R(1) = sqrt(3).

Initial particles: equal masses m = rho0 dx^3 on a face-centred cubic (fcc) lattice cut
to r < R0, with dx = (4/3 pi R0^3 / n_particles)^(1/3), so the ball holds about
``n_particles`` (the cut lattice of n_particles = 1e5 has 100281). fcc rather than
simple cubic: it is a close packing, 12 equal nearest neighbours at 1.12 dx (cubic: 6
at dx), with a smaller direction dependence of its neighbour sums (over the nearest
shell sum x^4 / sum x^2 y^2 is 2 for fcc, infinite for cubic, 3 when isotropic; these
fourth moments set the leading error of the pressure gradient), and the simple cubic
lattice is no stable arrangement of SPH particles (perturbed, it shears towards close
packing), so the ball starts without a re-arrangement of its particles.
Velocity 0, e = p0 (1 - r^2/R0^2) / ((gamma - 1) rho0); rho from the summation (lower
than rho0 within H of the surface, as the kernel reaches into vacuum). The origin is a lattice site, so the set has the cubic
symmetry and the ball's centre of mass is at the origin exactly.

Boundaries: none. All axes open (vacuum), no frozen particles; the CPU neighbour grid
keeps O(N) memory however far the ball expands (cells are keys, not an array).

Support radius: H = h_over_dx * dx unless H is set (``H = 0``, the default, means
"derive": :meth:`Sphere.derive`). The support radius is fixed (the method), so the
neighbour count falls as (R0/R)^3 while the ball expands, to 1/5.7 of its initial value
at t = 1 (R = 1.78), and the summation density of a kernel with few neighbours is
biased high (self term): on the fcc lattice by 0.5 % with H = 2.7 dx but 51 % with
H = 1.5 dx for C4O2 (2 % and 290 % for C4O4). Measured, KD C4O2, 30k particles, t = 1:
h_over_dx = 2.7 (78 neighbours at t = 0, 13 at t = 1) gives R_sph / R - 1 = -1.6 % and
rho 49 % high; h_over_dx = 4.5 (380 at t = 0, 65 at t = 1) gives -0.09 % and 0.8 %.
Hence the default 4.5: about 65 neighbours at the end rather than at the start.

Time step: Courant (cfl 0.3) with the force limit, dt at most ``dt`` = 0.02; t_end = 1.

Metrics (from owned particles as partial sums, reduced by the driver):
    R_sph = sqrt(5/3 <r^2>_m) (mass-weighted, <r^2>_m = 3/5 R^2 exactly; noise free):
        R_sph_rel_err = R_sph / R(t) - 1, and R_sph0_rel_err of the cut lattice at t = 0
    L1_vr_rel: mass-weighted mean |v_r - r Rdot/R| / U over all particles
    v_err_rel_mean / _max: |v - x Rdot/R| / Rdot per particle (mean, max)
    L1_rho_rel_xi08: volume-weighted mean |rho - rho_exact| / rho_exact over xi < 0.8;
        L1_p_rel_xi08 likewise, relative to the central pressure p(0, t)
    e_err_rel_mean / e_err_rel_max_xi08: |e - e_exact(xi)| / e_exact(0, t)
    anisotropy_vr_over_r: max/min - 1 of the mass-weighted mean v_r / r over 32
        equal-area direction cells (particles with 0.2 < xi < 0.9; exact: 0; it includes
        the cells' sampling noise, about 4 standard errors of a cell mean: ~1 % at 8000
        particles), and vr_over_r_rel_err_dirmean, the mean over the cells against Rdot / R
    xi_max: the outermost particle's r / R(t)
    profiles: mass-weighted mean and spread of rho, v_r, p, e in 24 bins of xi over
        [0, 1.2], with the exact values at each bin's mean xi (summary.json holds them;
        ``tools/plot_radial.py`` plots the snapshot)

Known: DF with C6O4 (30k particles, h_over_dx 4.5) stops at t = 0.16 with S_a < 0 at a
particle of the vacuum edge (few neighbours, the kernel's negative lobe); with
``--set s_floor=0.1`` it reaches t = 1 with R_sph / R - 1 = +3.2 %, rho 18 % off and an
energy drift of +26 %. KD C4O2 at 1e5 particles: -0.19 %, 1.5 %, -3e-5. (That is the
method's fixed H.) With psph's defaults (adaptive H, n_ngb 250, the density guard
rho_guard 0.5) DF C6O4 with 1M particles on the GPU reaches t = 1 with R_sph / R - 1 =
-7.3e-5; without the guard it stopped at t = 0.49, where particles running ahead of the
edge along the lattice's <110> rows had a negative density with the run's kernel
(tools/NOTES.md, session 10).

Run: ``python -m psph.run sphere --set scheme=KD --set kernel=C4O2`` (n_particles 1e5,
89 steps, about 8 minutes on one loaded core). Plot:
``python tools/plot_radial.py out/sphere/snap_0001.h5``.
"""
import numpy as np

from ..config import ConfigError, Param, positive
from ..diagnostics_radial import (bin_index, binned_terms, direction_bins, fcc_planes, fcc_slab,
                                  finish_binned, listify, radial)
from ..exact.gasball import GasBall
from ..particles import ParticleSet
from .base import Scene, register

XI_EDGES = np.linspace(0.0, 1.2, 25)
XI_WINDOW = 0.8            # L1 of rho and p over xi < 0.8 (clear of the smoothed surface)
XI_DIR = (0.2, 0.9)        # direction cells: clear of the centre (v_r / r noisy) and surface
N_BANDS, N_PHI = 4, 8


@register
class Sphere(Scene):
    name = "sphere"
    dim = 3
    summary = "gas ball expanding into vacuum, 3D, exact homologous solution"
    defaults = {"H": 0.0, "t_end": 1.0, "dt": 0.02, "dt_mode": "courant", "cfl": 0.3,
                "h_mode": "adaptive", "n_ngb": 250.0}
    params = (
        Param("n_particles", 100_000, "target particle count in the ball (sets the fcc "
              "lattice spacing dx = (4/3 pi R0^3 / n_particles)^(1/3))", int, minimum=1,
              strict_min=True),
        positive("h_over_dx", 4.5, "support radius in lattice spacings, H = h_over_dx dx "
                 "(4.5: 380 neighbours at t = 0, about 65 at t = 1); used when H = 0"),
        positive("gamma", 1.4, "adiabatic index"),
        positive("R0", 1.0, "initial ball radius"),
        positive("rho0", 1.0, "initial density"),
        positive("p0", 1.0, "initial central pressure, p = p0 (1 - r^2/R0^2)"),
    )

    def __init__(self, cfg):
        super().__init__(cfg)
        c = self.cfg
        self.exact = GasBall(R0=c.R0, rho0=c.rho0, p0=c.p0, gamma=c.gamma)
        self._R_sph0 = None   # of the initial lattice, set by initial_particles
        self._plane_table = None  # fcc_planes of the ball (slab cuts, <r^2>)

    # config -------------------------------------------------------------------------
    @classmethod
    def validate(cls, cfg):
        if cfg.gamma <= 1.0:
            raise ConfigError(f"gamma={cfg.gamma!r} is out of range; allowed: gamma > 1")

    @staticmethod
    def spacing(cfg) -> float:
        """Mean fcc lattice spacing dx (volume per particle dx^3) of a config (mapping)."""
        return (4.0 / 3.0 * np.pi * cfg["R0"] ** 3 / cfg["n_particles"]) ** (1.0 / 3.0)

    @classmethod
    def derive(cls, values: dict) -> dict:
        """H = h_over_dx dx when H = 0 (the default: no layer set it); a positive H is
        kept. Called by psph.config.resolve after the layers."""
        if values["H"] > 0.0:
            return values
        return {**values, "H": values["h_over_dx"] * cls.spacing(values)}

    def support_radius(self) -> float:
        return self.cfg.H

    # geometry and particles ----------------------------------------------------------
    def box(self):
        return np.full(3, -np.inf), np.full(3, np.inf), (False, False, False)

    def _planes(self):
        if self._plane_table is None:
            self._plane_table = fcc_planes(self.spacing(self.cfg), 0.0, self.cfg.R0)
        return self._plane_table

    def initial_x_weights(self):
        xs, counts, _ = self._planes()
        return xs, counts.astype(np.float64)

    def initial_particles(self, x_range=None):
        """The fcc ball, plane by plane in x (psph.diagnostics_radial.fcc_slab); with
        ``x_range`` only the planes of that slab, ids global."""
        c = self.cfg
        dx = self.spacing(c)
        lo, hi = x_range if x_range is not None else (-np.inf, np.inf)
        x, first = fcc_slab(dx, 0.0, c.R0, lo, hi)
        n = len(x)
        r2 = (x * x).sum(axis=1)
        e = c.p0 * (1.0 - r2 / c.R0 ** 2) / ((c.gamma - 1.0) * c.rho0)
        m = np.full(n, c.rho0 * dx ** 3)
        _, counts, r2s = self._planes()  # the whole ball's <r^2>, not the slab's
        self._R_sph0 = float(np.sqrt(5.0 / 3.0 * r2s.sum() / counts.sum()))
        return ParticleSet(3, x=x, m=m, e=e, rho=np.full(n, c.rho0),
                           id=first + np.arange(n, dtype=np.int64))

    # reference -------------------------------------------------------------------------
    def reference(self, x, t):
        r = np.sqrt((np.asarray(x) ** 2).sum(axis=1))
        return self.exact.profiles(r, t)

    def metric_terms(self, ps, t):
        n = ps.n_owned
        x, v, m = ps.x[:n], ps.v[:n], ps.m[:n]
        rho, p, e = ps.rho[:n], ps.p[:n], ps.e[:n]
        vol = m / rho
        R = float(self.exact.R(t))
        Rdot = float(self.exact.Rdot(t))
        H_t = Rdot / R  # the homologous expansion rate v / r
        r, vr = radial(x, v)
        xi = r / R
        ex = self.exact.profiles(r, t)
        rho_ex = self.cfg.rho0 * (self.cfg.R0 / R) ** 3
        e_ex = self.exact.e_exact(xi, t)
        dv_vec = np.sqrt(((v - H_t * x) ** 2).sum(axis=1))
        win = xi < XI_WINDOW
        terms = {
            "m": ("sum", float(m.sum())),
            "mr2": ("sum", float((m * r * r).sum())),
            "m_dvr": ("sum", float((m * np.abs(vr - H_t * r)).sum())),
            "m_dv": ("sum", float((m * dv_vec).sum())),
            "dv_max": ("max", float(dv_vec.max(initial=0.0))),
            "m_de": ("sum", float((m * np.abs(e - e_ex)).sum())),
            "de_max_win": ("max", float(np.abs(e - e_ex)[win].max(initial=0.0))),
            "win_vol": ("sum", float(vol[win].sum())),
            "win_drho": ("sum", float((vol * np.abs(rho - rho_ex))[win].sum())),
            "win_dp": ("sum", float((vol * np.abs(p - ex["p"]))[win].sum())),
            "xi_max": ("max", float(xi.max(initial=0.0))),
            "n": ("sum", int(n)),
        }
        prof = binned_terms("prof_", bin_index(xi, XI_EDGES), len(XI_EDGES) - 1, m,
                            {"xi": xi, "rho": rho, "v_r": vr, "p": p, "e": e})
        terms.update(prof)
        sel = (xi > XI_DIR[0]) & (xi < XI_DIR[1])
        k = np.where(sel, direction_bins(x, N_BANDS, N_PHI), -1)
        with np.errstate(invalid="ignore", divide="ignore"):
            rate = np.where(r > 0, vr / np.where(r > 0, r, 1.0), 0.0)
        terms.update(binned_terms("dir_", k, N_BANDS * N_PHI, m, {"rate": rate}))
        return terms

    def finish_metrics(self, terms, t):
        c = self.cfg
        R = float(self.exact.R(t))
        Rdot = float(self.exact.Rdot(t))
        U = float(self.exact.U)
        M = terms["m"]
        R_sph = float(np.sqrt(5.0 / 3.0 * terms["mr2"] / M))
        p_c = c.p0 * (c.R0 / R) ** (3.0 * c.gamma)
        e_c = float(self.exact.e_exact(0.0, t))
        out = {
            "R_exact": R, "Rdot_exact": Rdot, "U": U,
            "R_sph": R_sph, "R_sph_rel_err": R_sph / R - 1.0,
            "L1_vr_rel": terms["m_dvr"] / (M * U),
            "v_err_rel_mean": terms["m_dv"] / (M * Rdot) if Rdot > 0 else 0.0,
            "v_err_rel_max": terms["dv_max"] / Rdot if Rdot > 0 else 0.0,
            "L1_rho_rel_xi08": terms["win_drho"] / (terms["win_vol"] * c.rho0 * (c.R0 / R) ** 3),
            "L1_p_rel_xi08": terms["win_dp"] / (terms["win_vol"] * p_c),
            "e_err_rel_mean": terms["m_de"] / (M * e_c),
            "e_err_rel_max_xi08": terms["de_max_win"] / e_c,
            "xi_max": terms["xi_max"],
        }
        if self._R_sph0 is not None:
            out["R_sph0_rel_err"] = self._R_sph0 / c.R0 - 1.0
        d = finish_binned("dir_", terms, ("rate",))
        if Rdot > 0 and np.all(d["count"] > 0):
            rate = d["rate"]
            out["anisotropy_vr_over_r"] = float(rate.max() / rate.min() - 1.0)
            out["vr_over_r_rel_err_dirmean"] = float(rate.mean() / (Rdot / R) - 1.0)
        prof = finish_binned("prof_", terms, ("xi", "rho", "v_r", "p", "e"))
        xi_mid = np.where(np.isfinite(prof["xi"]), prof["xi"], 0.5 * (XI_EDGES[1:] + XI_EDGES[:-1]))
        ex = self.exact.profiles(xi_mid * R, t)
        out["profiles"] = listify({
            "xi_edges": XI_EDGES, "count": prof["count"], "xi": prof["xi"],
            **{f: prof[f] for f in ("rho", "v_r", "p", "e")},
            **{f + "_std": prof[f + "_std"] for f in ("rho", "v_r", "p", "e")},
            "exact": {f: ex[f] for f in ("rho", "v_r", "p", "e")},
        })
        return out
