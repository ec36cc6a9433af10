"""Periodic linear sound wave (1D ``sound_wave``, 3D ``sound_wave3d``): the smooth test of
the schemes' order of accuracy.

A travelling acoustic wave of small amplitude A in a uniform gas (rho0, p0, gamma) in the
periodic box [0, L) (along x in 3D), k = 2 pi / L, c0 = sqrt(gamma p0 / rho0):

    rho = rho0 (1 + A s),  v_x = c0 A s,  p = p0 + c0^2 rho0 A s,  s = sin(k (x - c0 t))

the right-moving solution of the Euler equations linearised about the uniform state
(e.g. Landau & Lifshitz, Fluid Mechanics, section 64; the convergence tests of Stone et
al. 2008, ApJS 178, 137, section 8.1, and of AthenaK use the same wave). The linearised
wave is exact up to O(A^2): the nonlinear steepening moves the profile by about
(gamma + 1)/2 A k c0 t relative to its amplitude, 4e-5 of it for A = 1e-5 and one period,
below the discretisation errors the convergence study measures (``tools/convergence.py``
checks that by a run at A / 10).
e = p / ((gamma - 1) rho) of the linear rho and p (the difference is O(A^2) too).

Particles: equal masses m = rho0 L^d / N. 1D: ``n`` particles at the positions where the
cumulative mass int_0^x rho dx' equals (i + 1/2) m (Newton on M(x) = x + A/k (1 - cos kx)).
3D: a cubic lattice of ``n_side``^3 sites, spacing dx = L / n_side, whose x coordinates
are the 1D positions of ``n_side`` particles (every lattice plane x = const carries equal
mass, so the lattice planes are displaced along x by the wave): a perturbed lattice.
Initial rho from the summation, v and e from the formulas.

Numerics: support radius H = h_over_dx dx (H = 0, the default, means "derive"), fixed
dt = dt_courant dx / c0 (dt = 0 means "derive"), t_end = n_periods L / c0 (t_end = 0
means "derive"); artificial viscosity and conductivity off (a smooth flow needs neither,
and both would add their own O(H) damping).

Metrics over all particles: volume-weighted L1 of rho, v_x, p, e against the exact
wave, their particle means, and the relative errors err_rel_f = L1_f / (amplitude_f 2/pi
L^d), the L1 error relative to the L1 norm of the wave's own perturbation of f (amplitudes
rho0 A, c0 A, c0^2 rho0 A, p0/rho0 A). err_rel_v is the clean measure: rho, p and e
also carry the summation's lattice bias of the uniform background (a constant relative
offset that depends on H/dx only, so it does not fall with resolution at fixed H/dx).

Run: ``python -m psph.run sound_wave`` (128 particles, H = 5 dx, 1280 steps: about 1 s on
one core after the numba compile; DF C4O4 err_rel_v 4.7e-3); ``python -m psph.run
sound_wave3d`` (16^3 = 4096 particles, H = 4 dx, 160 steps: about 16 s on one core;
err_rel_v 2.1e-2; at H = 2.5 dx 4 s but 0.44, the lattice error). The order study
(``tools/convergence.py``) uses H = 40 dx in 1D and A = 1e-6: see its docstring.
"""
import numpy as np

from ..config import ConfigError, Param, positive
from ..particles import ParticleSet
from .base import Scene, finish_l1, l1_terms, register

FIELDS = ("rho", "v", "p", "e")


def wave_positions(n, L, A):
    """x in [0, L) of ``n`` equal-mass particles of rho = rho0 (1 + A sin kx): the roots
    of M(x) = x + A/k (1 - cos kx) = (i + 1/2) L / n (M in units of rho0; M' = 1 + A sin kx
    > 0 for |A| < 1, so Newton from the unperturbed site converges)."""
    k = 2.0 * np.pi / L
    target = (np.arange(n) + 0.5) * (L / n)
    x = target.copy()
    for _ in range(50):
        f = x + A / k * (1.0 - np.cos(k * x)) - target
        x -= f / (1.0 + A * np.sin(k * x))
        if np.abs(f).max() < 1e-15 * L:
            break
    return x


class SoundWave(Scene):
    """The wave in ``dim`` dimensions (see the module doc); subclasses fix ``dim``."""
    summary = ""
    # run-key defaults: H, dt, t_end derived from the resolution (0 = derive); no AV/AC
    defaults = {"H": 0.0, "dt": 0.0, "t_end": 0.0, "dt_mode": "fixed", "av": False, "ac": False}
    common_params = (
        positive("L", 1.0, "box side (one wavelength)"),
        positive("amplitude", 1e-5, "relative density amplitude A of the wave"),
        positive("gamma", 5.0 / 3.0, "adiabatic index"),
        positive("rho0", 1.0, "background density"),
        positive("c0", 1.0, "background sound speed (p0 = rho0 c0^2 / gamma)"),
        positive("dt_courant", 0.1, "dt = dt_courant dx / c0 (used when dt = 0)"),
        positive("n_periods", 1.0, "t_end = n_periods L / c0 (used when t_end = 0)"),
    )

    @classmethod
    def spacing(cls, values) -> float:
        raise NotImplementedError

    @classmethod
    def derive(cls, values: dict) -> dict:
        """H = h_over_dx dx, dt = dt_courant dx / c0, t_end = n_periods L / c0 where the
        value is 0 (no layer set it); called by psph.config.resolve."""
        v = dict(values)
        dx = cls.spacing(v)
        if v["H"] <= 0.0:
            v["H"] = v["h_over_dx"] * dx
        if v["dt"] <= 0.0:
            v["dt"] = v["dt_courant"] * dx / v["c0"]
        if v["t_end"] <= 0.0:
            v["t_end"] = v["n_periods"] * v["L"] / v["c0"]
        return v

    @classmethod
    def validate(cls, cfg):
        if cfg.gamma <= 1.0:
            raise ConfigError(f"gamma={cfg.gamma!r} is out of range; allowed: gamma > 1")
        if not cfg.amplitude < 0.5:
            raise ConfigError(f"amplitude={cfg.amplitude!r} is out of range; allowed: "
                              "amplitude < 0.5 (a linear wave)")
        if not cfg.H < 0.5 * cfg.L:
            raise ConfigError(f"H={cfg.H!r} is out of range; allowed: H < L / 2 "
                              "(the support must fit the periodic box)")

    @property
    def p0(self) -> float:
        c = self.cfg
        return c.rho0 * c.c0 ** 2 / c.gamma

    @property
    def k(self) -> float:
        return 2.0 * np.pi / self.cfg.L

    def box(self):
        d = self.dim
        return np.zeros(d), np.full(d, self.cfg.L), (True,) * d

    def amplitudes(self) -> dict:
        c = self.cfg
        A = c.amplitude
        return {"rho": c.rho0 * A, "v": c.c0 * A, "p": c.c0 ** 2 * c.rho0 * A,
                "e": self.p0 / c.rho0 * A}

    def reference(self, x, t):
        """The linear travelling wave at positions x (array (n, d) or (n,)) and time t."""
        c = self.cfg
        x = np.asarray(x, float)
        x1 = x[:, 0] if x.ndim == 2 else x
        s = np.sin(self.k * (x1 - c.c0 * t))
        rho = c.rho0 * (1.0 + c.amplitude * s)
        p = self.p0 + c.c0 ** 2 * c.rho0 * c.amplitude * s
        return {"rho": rho, "v": c.c0 * c.amplitude * s, "p": p,
                "e": p / ((c.gamma - 1.0) * rho)}

    def _particles(self, x):
        c = self.cfg
        n = len(x)
        ref = self.reference(x, 0.0)
        v = np.zeros((n, self.dim))
        v[:, 0] = ref["v"]
        m = c.rho0 * c.L ** self.dim / n
        cs = np.sqrt(c.gamma * ref["p"] / ref["rho"])
        return ParticleSet(self.dim, x=x, v=v, m=np.full(n, m), e=ref["e"], rho=ref["rho"],
                           p=ref["p"], c=cs)

    def metric_terms(self, ps, t):
        n = ps.n_owned
        ref = self.reference(ps.x[:n], t)
        vals = {"rho": ps.rho[:n], "v": ps.v[:n, 0], "p": ps.p[:n], "e": ps.e[:n]}
        terms = l1_terms("", ps.m[:n] / ps.rho[:n], np.ones(n, bool), vals, ref)
        if self.dim > 1:  # the transverse velocity, exactly 0
            vt = np.sqrt((ps.v[:n, 1:] ** 2).sum(axis=1))
            terms["L1_vt"] = ("sum", float((ps.m[:n] / ps.rho[:n] * vt).sum()))
        return terms

    def finish_metrics(self, terms, t):
        out = finish_l1("", terms, FIELDS)
        norm = 2.0 / np.pi * self.cfg.L ** self.dim  # int |sin| over the box
        for f, a in self.amplitudes().items():
            out[f"err_rel_{f}"] = out[f"L1_{f}"] / (a * norm)
        if "L1_vt" in terms:
            out["err_rel_vt"] = terms["L1_vt"] / (self.amplitudes()["v"] * norm)
        return out


@register
class SoundWave1D(SoundWave):
    """1D: ``n`` equal-mass particles in [0, L) (see the module doc).

    Run: ``python -m psph.run sound_wave`` (128 particles, 1280 steps, ~1 s on one core)."""
    name = "sound_wave"
    dim = 1
    summary = "periodic linear sound wave, 1D, exact (linearised) travelling wave"
    params = SoundWave.common_params + (
        Param("n", 128, "particles in the box (one wavelength)", int, minimum=8),
        positive("h_over_dx", 5.0, "support radius in particle spacings (used when H = 0)"),
    )

    @classmethod
    def spacing(cls, values) -> float:
        return values["L"] / values["n"]

    def initial_particles(self):
        c = self.cfg
        return self._particles(wave_positions(c.n, c.L, c.amplitude))


@register
class SoundWave3D(SoundWave):
    """3D: a cubic lattice of ``n_side``^3 sites in the periodic cube [0, L)^3, planes
    displaced along x by the wave (see the module doc).

    Run: ``python -m psph.run sound_wave3d`` (4096 particles, 160 steps, ~16 s on one
    core)."""
    name = "sound_wave3d"
    dim = 3
    summary = "periodic linear sound wave along x, 3D periodic cube, exact (linearised)"
    params = SoundWave.common_params + (
        Param("n_side", 16, "lattice sites per axis (n_side^3 particles)", int, minimum=4),
        positive("h_over_dx", 4.0, "support radius in lattice spacings (used when H = 0)"),
    )

    @classmethod
    def spacing(cls, values) -> float:
        return values["L"] / values["n_side"]

    def initial_particles(self):
        c = self.cfg
        n = c.n_side
        x1 = wave_positions(n, c.L, c.amplitude)
        yz = (np.arange(n) + 0.5) * (c.L / n)
        X, Y, Z = np.meshgrid(x1, yz, yz, indexing="ij")
        return self._particles(np.stack([X, Y, Z], axis=-1).reshape(-1, 3))
