"""Spherical Sod blast (3D).

A ball r < r0 = 0.5 at rho = 1, p = 1 in gas at rho = 0.125, p = 0.1, all at rest;
gamma = 1.4, t = 0.2 (Toro, Riemann Solvers and Numerical Methods, 3rd ed., section 17.1;
the spherical companion of the 1D ``sod``). An outgoing shock (at r = 0.825 at t = 0.2),
a contact and an inward rarefaction that is reflected at the centre.

Reference: 1D spherical (radial) MUSCL-Hancock / HLLC finite-volume solution on
[0, 1] made by ``tools/fv_reference.py sod_spherical`` and stored in
``psph/exact/data/sod_spherical_ref.txt`` (:func:`psph.exact.reference.load_reference`);
it exists at t = 0.2 only.

Initial particles: equal masses m = rho_in dx^3, dx = 1 / n_sph (the spacing at unit
density, as ``n_sph`` in ``sod``), on face-centred cubic lattices (see ``sphere`` for why
fcc) with a site at the origin: spacing dx inside r < r0, spacing
dx (rho_in / rho_out)^(1/3) = 2 dx outside, so both sides have the density of their
state. The outer lattice is a sublattice of the inner one (both hold the origin and twice
an fcc lattice vector is one), so no pair across r0 is closer than the nearest-neighbour
distance 1.12 dx (for other density ratios this need not hold). Initial rho from the
summation, e from the table.

Boundary: open axes with a frozen shell. Fluid particles fill r < r_fluid = 1; the
outer lattice continues to r_fluid + buffer H as FROZEN particles at the undisturbed
outer state, so every fluid particle has a full kernel and no boundary code exists.
Why not a periodic cube: the window r < 1 must lie inside the box (half-width >= 1) and
no image's disturbance may enter it by t = 0.2. The image ball at distance L has its
shock at 0.825 from its own centre, smeared over about H, so a window point at r = 1
towards it is undisturbed only if L - 1 > 0.825 + H, i.e. L > 1.825 + H: the half-width
1.0 (L = 2) leaves 0.175 - H, nothing at all for the coarse runs (H = 0.2-0.375), and the
two shock fronts meet the face only 0.35 - 2 H apart. A cube of half-width 1.1 holds
10.6 volume units of particles against 4/3 pi (1 + H)^3 = 6.4 for the ball and shell
(H = 0.15), and frozen particles cost a fraction of a fluid particle (no density or
force loop of their own). The frozen particles carry the outer lattice's summation
density rho_out (1 + delta) (delta the kernel's lattice-sum error: 0.2 % for C4O2, 1 %
for C4O4 at the default H) and p = (gamma - 1) rho e_out, the values the outer fluid
particles have, so the fluid / frozen interface is in equilibrium (tested: forces
vanish to rounding beyond r0 + 2 H).

Support radius: H = h_over_dx dx unless H is set (H = 0, the default, means derive, see
:meth:`SodSpherical.derive`). h_over_dx = 6 puts 3 outer spacings in H: about 113
neighbours in the outer gas and 8 times as many (about 900) in the ball. Fewer are not
enough for the high-order kernels in the sparse gas: the summation density of the fcc
lattice with H = 2 spacings is 4.3 % high for C4O2 but 34 % for C4O4 and 89 % for C6O4
(0.19 %, 1.0 %, 1.1 % with H = 3 spacings), and with fixed H the sparse side sets the count.

Time step: Courant (cfl 0.3) with the force limit; dt at most ``dt`` = 0.01.

Metrics over the window r < r_window = 1 (the reference's range; the shock is at
0.825 + smoothing): volume-weighted L1 of rho, v (the radial velocity v_r), p, e against
the reference interpolated at each particle's radius: ``L1_f`` = sum_i (m_i / rho_i)
|f_i - f_ref(r_i)| (the grid-code convention: the window's volume 4/3 pi is part of the
norm), ``L1_f_per_vol`` = L1_f / window volume (a mean error per unit volume), and the
particle mean. ``profiles``: mass-weighted mean and spread per radial shell (width 0.025
over [0, 1.2]) with the reference at each shell's mean radius; ``L1_profile_f`` = sum over
the shells inside the window of dr |<f>_shell - f_ref| (the L1 over the radius of the
shell-averaged profile, comparable with a 1D radial grid code's L1 over [0, 1]; particle
scatter within a shell averages out of it).

Run: ``python -m psph.run sod_spherical --set scheme=KD --set kernel=C4O4`` (n_sph = 40,
H = 0.15: 80149 particles, 62957 fluid, 41 steps, 2-3 minutes on one loaded core;
L1_rho_per_vol = 0.020). Plot: ``python tools/plot_radial.py out/sod_spherical/snap_0001.h5``.
"""
import numpy as np

from ..config import ConfigError, Param, positive
from ..diagnostics_radial import (bin_index, binned_terms, fcc_lattice, fcc_planes, fcc_slab,
                                  finish_binned, listify, radial)
from ..kernels import get_kernel
from ..particles import FLUID, FROZEN, ParticleSet
from .base import Scene, finish_l1, l1_terms, register

R_EDGES = np.linspace(0.0, 1.2, 49)
T_REF = 0.2


@register
class SodSpherical(Scene):
    name = "sod_spherical"
    dim = 3
    summary = "spherical Sod blast, 3D, 1D radial finite-volume reference"
    defaults = {"H": 0.0, "t_end": T_REF, "dt": 0.01, "dt_mode": "courant", "cfl": 0.3}
    params = (
        Param("n_sph", 40, "particles per unit length at unit density: inner lattice "
              "spacing dx = 1 / n_sph, m = rho_in dx^3", int, minimum=1, strict_min=True),
        positive("h_over_dx", 6.0, "support radius in inner lattice spacings, H = h_over_dx "
                 "dx (6: 3 outer spacings, about 113 / 900 neighbours outside / inside); "
                 "used when H = 0"),
        positive("gamma", 1.4, "adiabatic index (the reference is for 1.4)"),
        positive("r0", 0.5, "radius of the high-pressure ball (the reference has 0.5)"),
        positive("rho_in", 1.0, "density inside r0"), positive("p_in", 1.0, "pressure inside r0"),
        positive("rho_out", 0.125, "density outside r0"), positive("p_out", 0.1, "pressure outside r0"),
        positive("r_fluid", 1.0, "fluid particles fill r < r_fluid; frozen beyond"),
        positive("r_window", 1.0, "metrics over r < r_window (at most r_fluid)"),
        positive("buffer", 1.0, "frozen shell width beyond r_fluid, in units of H (>= 1: "
                 "a full kernel for every fluid particle)"),
    )

    def __init__(self, cfg):
        super().__init__(cfg)
        self._ref_cache = None
        self._plane_tables = None  # fcc_planes of the two lattices (slab cuts)

    # config -------------------------------------------------------------------------
    @classmethod
    def validate(cls, cfg):
        if cfg.gamma <= 1.0:
            raise ConfigError(f"gamma={cfg.gamma!r} is out of range; allowed: gamma > 1")
        if not cfg.r0 < cfg.r_fluid:
            raise ConfigError(f"r0={cfg.r0!r} is out of range; allowed: r0 < r_fluid = {cfg.r_fluid!r}")
        if cfg.r_window > cfg.r_fluid:
            raise ConfigError(f"r_window={cfg.r_window!r} is out of range; allowed: "
                              f"r_window <= r_fluid = {cfg.r_fluid!r}")
        if cfg.buffer < 1.0:
            raise ConfigError(f"buffer={cfg.buffer!r} is out of range; allowed: buffer >= 1")

    @classmethod
    def derive(cls, values: dict) -> dict:
        """H = h_over_dx / n_sph when H = 0 (the default: no layer set it); a positive H
        is kept. Called by psph.config.resolve after the layers."""
        if values["H"] > 0.0:
            return values
        return {**values, "H": values["h_over_dx"] / values["n_sph"]}

    def support_radius(self) -> float:
        return self.cfg.H

    @classmethod
    def valid_until(cls, cfg) -> float:
        """The outgoing shock reaching the frozen shell at r_fluid, bounded by the planar
        shock speed of the same states (a diverging shock is slower: the bound is safe)."""
        from ..exact.riemann import wave_positions
        w = wave_positions((cfg.rho_in, 0.0, cfg.p_in), (cfg.rho_out, 0.0, cfg.p_out),
                           cfg.gamma, 1.0, x0=0.0)
        s = max(v for k, v in w.items() if k.startswith("right"))
        return float((cfg.r_fluid - cfg.r0) / s) if s > 0 else float("inf")

    @classmethod
    def valid_until_reason(cls, cfg) -> str:
        return (f"the outgoing shock (at most the planar shock speed) reaches the frozen "
                f"shell at r_fluid = {cfg.r_fluid:g}")

    @property
    def spacings(self):
        """(dx_in, dx_out): equal masses rho_in dx_in^3 = rho_out dx_out^3."""
        dx = 1.0 / self.cfg.n_sph
        return dx, dx * (self.cfg.rho_in / self.cfg.rho_out) ** (1.0 / 3.0)

    # geometry and particles ----------------------------------------------------------
    def box(self):
        return np.full(3, -np.inf), np.full(3, np.inf), (False, False, False)

    def lattice_density(self, dx) -> float:
        """Summation density m sum_b W(|x_b|) at a site of the infinite fcc lattice of
        spacing dx with this run's kernel and H (the self term included)."""
        c = self.cfg
        kern = get_kernel(c.kernel, 3)
        pts = fcc_lattice(dx, 0.0, c.H * 1.0000001)
        r = np.sqrt((pts * pts).sum(axis=1))
        m = c.rho_in * self.spacings[0] ** 3
        return float(m * kern.w(r, c.H).sum())

    def _lattices(self):
        """(dx, r_lo, r_hi) of the inner and the outer fcc lattice."""
        c = self.cfg
        dx_in, dx_out = self.spacings
        return (dx_in, 0.0, c.r0), (dx_out, c.r0, c.r_fluid + c.buffer * c.H)

    def _planes(self):
        if self._plane_tables is None:
            self._plane_tables = [fcc_planes(*lat) for lat in self._lattices()]
        return self._plane_tables

    def initial_x_weights(self):
        (x_in, n_in, _), (x_out, n_out, _) = self._planes()
        return np.concatenate([x_in, x_out]), np.concatenate([n_in, n_out]).astype(np.float64)

    def initial_particles(self, x_range=None):
        """Both lattices plane by plane in x (fcc_slab); with ``x_range`` only that slab
        of each, ids global (inner lattice first)."""
        c = self.cfg
        dx_in, dx_out = self.spacings
        m = c.rho_in * dx_in ** 3
        lo, hi = x_range if x_range is not None else (-np.inf, np.inf)
        lat_in, lat_out = self._lattices()
        x_in, f_in = fcc_slab(*lat_in, lo, hi)
        x_out, f_out = fcc_slab(*lat_out, lo, hi)
        n_in_all = int(self._planes()[0][1].sum())
        ids = np.concatenate([f_in + np.arange(len(x_in)),
                              n_in_all + f_out + np.arange(len(x_out))]).astype(np.int64)
        x = np.concatenate([x_in, x_out])
        n = len(x)
        inside = np.arange(n) < len(x_in)
        r = np.sqrt((x * x).sum(axis=1))
        frozen = r >= c.r_fluid
        e_in = c.p_in / ((c.gamma - 1.0) * c.rho_in)
        e_out = c.p_out / ((c.gamma - 1.0) * c.rho_out)
        e = np.where(inside, e_in, e_out)
        rho = np.where(inside, c.rho_in, c.rho_out)
        rho[frozen] = self.lattice_density(dx_out)
        p = (c.gamma - 1.0) * rho * e
        cs = np.sqrt(c.gamma * p / rho)
        kind = np.where(frozen, FROZEN, FLUID).astype(np.uint8)
        return ParticleSet(3, x=x, m=np.full(n, m), e=e, rho=rho, p=p, c=cs, kind=kind, id=ids)

    # reference and metrics -------------------------------------------------------------
    def _ref(self):
        if self._ref_cache is None:
            from ..exact.reference import load_reference
            self._ref_cache = load_reference("sod_spherical")
        return self._ref_cache

    def reference(self, x, t):
        """Reference rho, v (radial), p, e at the radii of positions x (t = 0.2 only)."""
        if abs(t - T_REF) > 1e-9:
            return None
        from ..exact.reference import interp_reference
        r = np.sqrt((np.asarray(x) ** 2).sum(axis=1))
        return interp_reference(self._ref(), r)

    def metric_terms(self, ps, t):
        n = ps.n_owned
        x, v, m = ps.x[:n], ps.v[:n], ps.m[:n]
        r, vr = radial(x, v)
        fluid = ps.kind[:n] == FLUID
        vals = {"rho": ps.rho[:n], "v": vr, "p": ps.p[:n], "e": ps.e[:n]}
        prof = binned_terms("prof_", np.where(fluid, bin_index(r, R_EDGES), -1),
                            len(R_EDGES) - 1, m, {"r": r, **vals})
        ref = self.reference(x, t)
        if ref is None:
            return prof
        vol = m / ps.rho[:n]
        window = fluid & (r < self.cfg.r_window)
        terms = l1_terms("", vol, window, vals, ref)
        terms.update(prof)
        return terms

    def finish_metrics(self, terms, t):
        out = {}
        names = ("rho", "v", "p", "e")
        prof = finish_binned("prof_", terms, ("r",) + names)
        profiles = {"r_edges": R_EDGES, "count": prof["count"], "r": prof["r"],
                    **{f: prof[f] for f in names}, **{f + "_std": prof[f + "_std"] for f in names}}
        if "vol" in terms:
            out = finish_l1("", terms, names)
            from ..exact.reference import interp_reference
            mid = np.where(np.isfinite(prof["r"]), prof["r"], 0.5 * (R_EDGES[1:] + R_EDGES[:-1]))
            ref = interp_reference(self._ref(), mid)
            profiles["reference"] = {f: ref[f] for f in names}
            # shells inside the window; the L1 of the shell-mean profile over the radius
            inwin = (R_EDGES[1:] <= self.cfg.r_window + 1e-12) & (prof["count"] > 0)
            dr = np.diff(R_EDGES)
            for name in names:
                out[f"L1_{name}_per_vol"] = out[f"L1_{name}"] / out["window_volume"]
                out[f"L1_profile_{name}"] = float(
                    (dr * np.abs(prof[name] - ref[name]))[inwin].sum())
        else:
            out["note"] = f"reference exists at t = {T_REF} only"
        out["profiles"] = listify(profiles)
        return out
