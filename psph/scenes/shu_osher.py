"""Shu-Osher shock-entropy wave interaction (1D).

Shu & Osher (1989), J. Comput. Phys. 83, 32. x in [-5, 5], gamma = 1.4, t = 1.8;
x < -4: rho = 27/7, u = 4 sqrt(35)/9, p = 31/3; else rho = 1 + 0.2 sin 5x, u = 0, p = 1.
Equal-mass particles placed by inverting the cumulative mass. The jump at x = -4 is a
tanh ramp of half-width ``jump_width`` H (default H/2; ``--set jump_width=0`` for the
sharp jump). KD runs either way. DF with C4O4 at the sharp jump: without the ``mood``
fallback it stops by t = 0.02 (the particle at the jump heats, is pushed into the light
gas and crosses its neighbours); with psph's defaults (mood's a priori marks at the
shock and at close pairs) it reaches t = 1.8 with 1 % of the particle-steps marked, but
with L1(rho) 0.99 against 0.15 for the ramp (shock 4 H ahead; tools/NOTES.md,
"Robustness, session 4"). The left state streams in
at u = 2.63, so it extends to x = -10.2 (its left end, ``buffer`` H wide, is a frozen
piston moving with the inflow); the right end beyond x = 5 is a frozen buffer at rest.

Reference: a high-resolution 1D MUSCL-HLLC finite-volume solution made by
``tools/fv_reference.py`` and stored in ``psph/exact/data``. Metrics over [-5, 5]:
volume-weighted L1 of rho, v, p, e (at t = 1.8 only).

Run: ``python -m psph.run shu_osher`` (about 17k particles).
"""
import numpy as np

from ..config import Param, positive
from ..particles import FLUID, FROZEN, ParticleSet
from .base import Scene, finish_l1, l1_terms_1d, register

RHO_L, U_L, P_L = 27.0 / 7.0, 4.0 * np.sqrt(35.0) / 9.0, 31.0 / 3.0
X_SHOCK, X_LEFT, X_RIGHT = -4.0, -10.2, 5.0
T_REF = 1.8


def left_weight(x, width):
    """1 left of the jump, 0 right of it; a tanh ramp of half-width ``width`` if > 0."""
    if width <= 0:
        return (x < X_SHOCK).astype(float)
    return 0.5 * (1.0 - np.tanh((x - X_SHOCK) / width))


def initial_state(x, width=0.0):
    """rho, u, p of the initial condition (with the jump smoothed over ``width``)."""
    s = left_weight(x, width)
    rho = s * RHO_L + (1 - s) * (1.0 + 0.2 * np.sin(5.0 * x))
    return rho, s * U_L, s * P_L + (1 - s) * 1.0


def density0(x, width=0.0):
    return initial_state(x, width)[0]


def cumulative_mass(x):
    """int_{X_LEFT}^{x} rho0 dx' for the sharp jump."""
    left = RHO_L * (np.minimum(x, X_SHOCK) - X_LEFT)
    xr = np.maximum(x, X_SHOCK)
    right = (xr - X_SHOCK) - 0.04 * (np.cos(5.0 * xr) - np.cos(5.0 * X_SHOCK))
    return left + right


def cumulative_mass_smoothed(x, width):
    """The sharp-jump mass plus the exact integral of the ramp's correction,
    int (s - H(X_SHOCK - x')) (RHO_L - rho_R(x')) dx', done by quadrature on a fine
    grid (the correction lives within a few widths of the jump)."""
    base = cumulative_mass(x)
    if width <= 0:
        return base
    g = np.linspace(X_SHOCK - 12 * width, X_SHOCK + 12 * width, 20001)
    corr = (left_weight(g, width) - left_weight(g, 0.0)) * (RHO_L - (1.0 + 0.2 * np.sin(5.0 * g)))
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (corr[1:] + corr[:-1]) * np.diff(g))])
    return base + np.interp(x, g, cum)


@register
class ShuOsher(Scene):
    name = "shu_osher"
    dim = 1
    summary = "Shu-Osher shock / entropy-wave interaction, 1D, finite-volume reference"
    # dt = 2e-4 fails within 5 steps at the initial Mach-3 jump (particles interpenetrate
    # before the AV builds the shock); 1e-4 runs.
    defaults = {"H": 0.02, "t_end": T_REF, "dt": 1e-4}
    params = (
        Param("n_sph", 500, "particles per unit length at unit density (m = 1 / n_sph)", int,
              minimum=1, strict_min=True),
        positive("gamma", 1.4, "adiabatic index (the reference is for 1.4)"),
        positive("buffer", 2.0, "frozen buffer width at both ends, in units of H"),
        Param("jump_width", 0.5, "half-width of a tanh ramp replacing the initial jump at "
              "x = -4, in units of H (0: sharp)", float, minimum=0.0),
    )

    def box(self):
        return np.array([-np.inf]), np.array([np.inf]), (False,)

    @classmethod
    def valid_until(cls, cfg) -> float:
        """The earlier of: the frozen piston at the left end (inner edge at
        X_LEFT + buffer H, moving with the inflow U_L) entering the window [-5, 5]; the
        Mach-3 shock (speed rho_L U_L / (rho_L - 1) from mass conservation, 3.55) reaching
        the frozen buffer at x = 5."""
        t_piston = (-5.0 - (X_LEFT + cfg.buffer * cfg.H)) / U_L
        t_shock = (X_RIGHT - X_SHOCK) / (RHO_L * U_L / (RHO_L - 1.0))
        return float(min(t_piston, t_shock))

    @classmethod
    def valid_until_reason(cls, cfg) -> str:
        return ("the frozen inflow piston at the left end enters the window [-5, 5] "
                "(or the shock reaches the frozen buffer at x = 5)")

    def initial_particles(self):
        cfg = self.cfg
        m = 1.0 / cfg.n_sph
        x_end = X_RIGHT + cfg.buffer * cfg.H
        w = cfg.jump_width * cfg.H
        mass = lambda y: cumulative_mass_smoothed(y, w)  # noqa: E731
        n = int(mass(np.array([x_end]))[0] / m)
        target = (np.arange(n) + 0.5) * m
        grid = np.linspace(X_LEFT, x_end, 200_001)
        x = np.interp(target, mass(grid), grid)
        for _ in range(3):  # Newton on M(x) = target; M' = rho0 > 0
            x -= (mass(x) - target) / density0(x, w)
        rho, v, p = initial_state(x, w)
        e = p / ((cfg.gamma - 1.0) * rho)
        frozen = (x < X_LEFT + cfg.buffer * cfg.H) | (x > X_RIGHT)
        kind = np.where(frozen, FROZEN, FLUID).astype(np.uint8)
        c = np.sqrt(cfg.gamma * p / rho)
        return ParticleSet(1, x=x, v=v, m=np.full(n, m), e=e, rho=rho, p=p, c=c, kind=kind)

    def _ref(self):
        if not hasattr(self, "_ref_cache"):
            from ..exact.reference import load_reference
            self._ref_cache = load_reference("shu_osher")
        return self._ref_cache

    def reference(self, x, t):
        if abs(t - T_REF) > 1e-9:
            return None
        from ..exact.reference import interp_reference
        return interp_reference(self._ref(), np.asarray(x))

    def metric_terms(self, ps, t):
        n = ps.n_owned
        x = ps.x[:n, 0]
        ref = self.reference(x, t)
        if ref is None:
            return {}
        window = (ps.kind[:n] == FLUID) & (x >= -5.0) & (x <= 5.0)
        return l1_terms_1d(ps, window, ref)

    def finish_metrics(self, terms, t):
        if not terms:
            return {"note": f"reference exists at t = {T_REF} only"}
        return finish_l1("", terms, ("rho", "v", "p", "e"))
