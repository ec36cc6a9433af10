"""Sod shock tube (1D).

Sod (1978), J. Comput. Phys. 27, 1. x in [0, 1], left rho = 1, p = 1 (e = 2.5), right
rho = 0.125, p = 0.1 (e = 2), gamma = 1.4, t = 0.2. Equal masses m = 1 / n_sph (spacing
1/2000 left, 8/2000 right), support radius H = 0.02, fixed dt = 1e-4, alpha 0.5, beta 1,
alpha_tc 0.01. The set extends ``buffer`` beyond [0, 1] as frozen particles (no wave
reaches x = 0 or 1 by t = 0.2). Initial density from the summation, e from the table.

Reference: exact Riemann solution, p* = 0.303130, u* = 0.927453, shock at x = 0.850431.
Metrics over 0 < x < 1: volume-weighted L1 of rho, v, p, e; contact pressure overshoot
max p / p* in the star region (rarefaction tail + H to shock - H, clear of
the smoothed corners); velocity oscillation
between contact + H and shock - H.

Run: ``python -m psph.run sod`` (about 1260 particles, 2000 steps, a few seconds on one
core after the numba compile).
"""
import numpy as np

from ..config import Param, positive
from ..exact.riemann import riemann_exact, wave_positions
from ..particles import FLUID, FROZEN, ParticleSet
from .base import Scene, finish_l1, l1_terms_1d, register


def tube_particles(cfg, u_l=0.0, u_r=0.0):
    """Equal-mass particles of a shock tube on [0, 1] with the jump at cfg.x0 (spacing
    m / rho on each side), extended by cfg.buffer H beyond both ends as frozen
    particles; rho, p, e, v of the table (rho of fluid particles is recomputed by the
    density summation)."""
    m = 1.0 / cfg.n_sph
    Hb = cfg.H  # the buffer is `buffer` support radii wide: H, or the sparser state's H_a
    if cfg.get("h_mode") == "adaptive":
        Hb = max(Hb, 0.5 * cfg.n_ngb * m / min(cfg.rho_l, cfg.rho_r))
    lo, hi = -cfg.buffer * Hb, 1.0 + cfg.buffer * Hb
    dxl, dxr = m / cfg.rho_l, m / cfg.rho_r
    xl = cfg.x0 - dxl * (np.arange(int(np.ceil((cfg.x0 - lo) / dxl))) + 0.5)
    xr = cfg.x0 + dxr * (np.arange(int(np.ceil((hi - cfg.x0) / dxr))) + 0.5)
    x = np.concatenate([xl[::-1], xr])
    left = x < cfg.x0
    rho = np.where(left, cfg.rho_l, cfg.rho_r)
    v = np.where(left, u_l, u_r)
    p = np.where(left, cfg.p_l, cfg.p_r)
    e = p / ((cfg.gamma - 1.0) * rho)
    kind = np.where((x < 0.0) | (x > 1.0), FROZEN, FLUID).astype(np.uint8)
    c = np.sqrt(cfg.gamma * p / rho)
    return ParticleSet(1, x=x, v=v, m=np.full(len(x), m), e=e, rho=rho, p=p, c=c, kind=kind)


@register
class Sod(Scene):
    name = "sod"
    dim = 1
    summary = "Sod shock tube, 1D, exact Riemann solution"
    defaults = {"H": 0.02, "dt": 1e-4, "t_end": 0.2, "h_mode": "adaptive"}
    params = (
        Param("n_sph", 2000, "particles per unit length at unit density (m = 1 / n_sph)", int,
              minimum=1, strict_min=True),
        positive("gamma", 1.4, "adiabatic index"),
        Param("x0", 0.5, "position of the initial discontinuity"),
        positive("rho_l", 1.0, "left density"), positive("p_l", 1.0, "left pressure"),
        positive("rho_r", 0.125, "right density"), positive("p_r", 0.1, "right pressure"),
        positive("buffer", 2.0, "frozen buffer width beyond [0, 1], in units of H"),
    )

    @classmethod
    def validate(cls, cfg):
        from ..config import ConfigError
        if not 0.0 < cfg.x0 < 1.0:
            raise ConfigError(f"x0={cfg.x0!r} is out of range; allowed: 0 < x0 < 1")
        if cfg.gamma <= 1.0:
            raise ConfigError(f"gamma={cfg.gamma!r} is out of range; allowed: gamma > 1")

    def box(self):
        return np.array([-np.inf]), np.array([np.inf]), (False,)

    @staticmethod
    def tube_valid_until(cfg, u_l=0.0, u_r=0.0) -> float:
        """When the outermost wave of the exact Riemann solution (Toro's wave speeds,
        psph.exact.riemann.wave_positions) reaches the end of the fluid region: the frozen
        buffers (``buffer`` H wide beyond [0, 1]) start at x = 0 and x = 1 and drift with
        u_l and u_r; they hold the initial states, which are right only while no wave has
        reached them."""
        w = wave_positions((cfg.rho_l, u_l, cfg.p_l), (cfg.rho_r, u_r, cfg.p_r), cfg.gamma,
                           1.0, x0=0.0)  # t = 1, x0 = 0: positions are speeds
        s_left = min(v for k, v in w.items() if k.startswith("left"))
        s_right = max(v for k, v in w.items() if k.startswith("right"))
        t_l = cfg.x0 / (u_l - s_left) if u_l > s_left else np.inf
        t_r = (1.0 - cfg.x0) / (s_right - u_r) if s_right > u_r else np.inf
        return float(min(t_l, t_r))

    @classmethod
    def valid_until(cls, cfg) -> float:
        return cls.tube_valid_until(cfg)

    @classmethod
    def valid_until_reason(cls, cfg) -> str:
        return ("the fastest wave of the exact Riemann solution reaches the frozen buffer "
                f"at x = 0 or 1 (buffer = {cfg.buffer:g} H beyond [0, 1])")

    @property
    def left(self):
        return (self.cfg.rho_l, 0.0, self.cfg.p_l)

    @property
    def right(self):
        return (self.cfg.rho_r, 0.0, self.cfg.p_r)

    def initial_particles(self):
        return tube_particles(self.cfg)

    def reference(self, x, t):
        return riemann_exact(np.asarray(x), t, self.left, self.right, self.cfg.gamma, x0=self.cfg.x0)

    def expected_momentum_change(self, t):
        # The window [0, 1] is pushed by p_l at x = 0 and p_r at x = 1 while no wave
        # has reached either end.
        return np.array([(self.cfg.p_l - self.cfg.p_r) * t])

    def metric_terms(self, ps, t):
        n = ps.n_owned
        x = ps.x[:n, 0]
        fluid = (ps.kind[:n] == FLUID) & (x > 0.0) & (x < 1.0)
        ref = self.reference(x, t)
        terms = l1_terms_1d(ps, fluid, ref)
        if t > 0:
            w = wave_positions(self.left, self.right, self.cfg.gamma, t, x0=self.cfg.x0)
            H = self.cfg.H
            x_tail = w.get("left_tail", w.get("left_shock"))
            x_contact, x_shock = w["contact"], w.get("right_shock", w.get("right_tail"))
            star = fluid & (x > x_tail + H) & (x < x_shock - H)
            post = fluid & (x > x_contact + H) & (x < x_shock - H)
            terms["p_max_star"] = ("max", float(ps.p[:n][star].max(initial=0.0)))
            dv = ps.v[:n, 0][post] - ref["u_star"] if "u_star" in ref else ps.v[:n, 0][post]
            terms["dv_max_post"] = ("max", float(np.abs(dv).max(initial=0.0)))
            terms["dv2_post"] = ("sum", float((dv ** 2).sum()))
            terms["n_post"] = ("sum", int(post.sum()))
        return terms

    def finish_metrics(self, terms, t):
        out = finish_l1("", terms, ("rho", "v", "p", "e"))
        if "p_max_star" in terms:
            ref = self.reference(np.array([self.cfg.x0]), t)
            p_star, u_star = ref["p_star"], ref["u_star"]
            out["p_star"] = float(p_star)
            out["contact_p_overshoot"] = terms["p_max_star"] / p_star
            out["post_shock_dv_max_rel"] = terms["dv_max_post"] / u_star
            out["post_shock_dv_rms_rel"] = float(np.sqrt(terms["dv2_post"] / max(terms["n_post"], 1))) / u_star
        return out
