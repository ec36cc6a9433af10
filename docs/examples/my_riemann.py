"""A Riemann problem of your own, as a psph scene (the worked example of docs/API.md).

Run it:
    .venv/bin/python -m psph.run docs/examples/my_riemann.py -o out/mine
    .venv/bin/python -m psph.run docs/examples/my_riemann.py --set p_l=5 -o out/mine5
or from Python:
    import psph
    psph.load_scene_file("docs/examples/my_riemann.py")
    summary = psph.simulate("my_riemann", outdir="out/mine")
"""
import numpy as np

from psph.config import Param, positive
from psph.exact.riemann import riemann_exact, wave_positions
from psph.particles import FLUID, FROZEN, ParticleSet
from psph.scenes import Scene, register
from psph.scenes.base import finish_l1, l1_terms_1d


@register
class MyRiemann(Scene):
    name = "my_riemann"
    dim = 1
    summary = "a blast-wave Riemann problem on [0, 1] (docs/examples/my_riemann.py)"
    # run keys this scene sets its own defaults for (see `--list my_riemann.py`)
    defaults = {"H": 0.03, "dt": 2e-4, "t_end": 0.05, "scheme": "KD", "h_mode": "fixed"}
    # the scene's own keys: --set p_l=5 works like any other key
    params = (
        Param("n_sph", 400, "particles per unit length at unit density", int,
              minimum=1, strict_min=True),
        positive("p_l", 10.0, "left pressure"), positive("p_r", 0.1, "right pressure"),
        positive("rho_l", 1.0, "left density"), positive("rho_r", 0.5, "right density"),
        positive("gamma", 1.4, "adiabatic index"),
        positive("buffer", 2.0, "frozen particles beyond [0, 1], in units of H"),
    )
    x0 = 0.5

    def box(self):  # open in x: no walls, no periodicity
        return np.array([-np.inf]), np.array([np.inf]), (False,)

    @classmethod
    def valid_until(cls, cfg):
        """The frozen buffers hold the initial states: valid until the fastest wave
        reaches x = 0 or 1 (psph.run refuses a t_end past this)."""
        w = wave_positions((cfg.rho_l, 0.0, cfg.p_l), (cfg.rho_r, 0.0, cfg.p_r), cfg.gamma,
                           1.0, x0=0.0)  # positions at t = 1 from x0 = 0: the speeds
        fastest = max(abs(v) for v in w.values())
        return 0.5 / fastest

    def initial_particles(self):
        c = self.cfg
        m = 1.0 / c.n_sph  # equal masses: spacing m / rho on each side
        lo, hi = -c.buffer * c.H, 1.0 + c.buffer * c.H
        xl = self.x0 - m / c.rho_l * (np.arange(int((self.x0 - lo) * c.n_sph * c.rho_l)) + 0.5)
        xr = self.x0 + m / c.rho_r * (np.arange(int((hi - self.x0) * c.n_sph * c.rho_r)) + 0.5)
        x = np.concatenate([xl[::-1], xr])
        left = x < self.x0
        rho = np.where(left, c.rho_l, c.rho_r)
        p = np.where(left, c.p_l, c.p_r)
        e = p / ((c.gamma - 1.0) * rho)
        kind = np.where((x < 0.0) | (x > 1.0), FROZEN, FLUID).astype(np.uint8)
        return ParticleSet(1, x=x, v=np.zeros(len(x)), m=np.full(len(x), m), e=e, rho=rho,
                           p=p, c=np.sqrt(c.gamma * p / rho), kind=kind)

    def reference(self, x, t):
        c = self.cfg
        return riemann_exact(np.asarray(x), t, (c.rho_l, 0.0, c.p_l), (c.rho_r, 0.0, c.p_r),
                             c.gamma, x0=self.x0)

    # errors: per-rank partial sums, reduced by the driver, then finished
    def metric_terms(self, ps, t):
        n = ps.n_owned
        x = ps.x[:n, 0]
        window = (ps.kind[:n] == FLUID) & (x > 0.0) & (x < 1.0)
        return l1_terms_1d(ps, window, self.reference(x, t))

    def finish_metrics(self, terms, t):
        return finish_l1("", terms, ("rho", "v", "p", "e"))
