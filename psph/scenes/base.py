"""What every scene provides, and the registry.

A scene is everything a run needs to know about one problem: dimension, box and
boundaries per axis, initial particles, default numerics, a reference solution and its
error metrics. Its module docstring gives the reference, the run command and its cost.

Metrics are computed from each rank's owned particles as partial sums or maxima
(``metric_terms``), reduced over ranks by the driver, then turned into the reported
numbers (``finish_metrics``): no scene gathers particles or knows about MPI.
"""
from __future__ import annotations

import difflib

import numpy as np

from ..config import ConfigError

SCENES: dict[str, type["Scene"]] = {}


def register(cls):
    SCENES[cls.name] = cls
    return cls


def get_scene(name: str) -> type["Scene"]:
    if name not in SCENES:
        close = difflib.get_close_matches(name, SCENES, 1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ConfigError(f"unknown scene {name!r}{hint}; allowed: {', '.join(sorted(SCENES))}")
    return SCENES[name]


class Scene:
    name = ""
    dim = 1
    summary = ""
    #: overrides of run-key defaults (psph.config.RUN_PARAMS)
    defaults: dict = {}
    #: the scene's own keys (psph.config.Param)
    params: tuple = ()

    def __init__(self, cfg):
        self.cfg = cfg

    @classmethod
    def derive(cls, values: dict) -> dict:
        """Fill derived values after the config layers (e.g. H = h_over_dx * dx when the
        scene's H default is 0 and no layer set H); returns the (new) dict."""
        return values

    @classmethod
    def validate(cls, cfg) -> None:
        """Raise ConfigError for combinations of values the scene cannot run."""

    @classmethod
    def valid_until(cls, cfg) -> float:
        """The latest time up to which the scene's setup models its problem (e.g. until
        the fastest wave reaches a frozen buffer); ``t_end`` past it is refused by
        ``python -m psph.run`` on a fresh run and on a restart. ``cfg`` is the config the
        particles were built from (on a restart: the snapshot's). Default: no limit."""
        return float("inf")

    @classmethod
    def valid_until_reason(cls, cfg) -> str:
        """A few words saying what sets :meth:`valid_until` (for the error message)."""
        return "the scene's setup stops modelling the problem"

    # geometry ---------------------------------------------------------------------
    def box(self):
        """(lo, hi, periodic) per axis; lo/hi may be +-inf on open axes."""
        raise NotImplementedError

    # particles --------------------------------------------------------------------
    def initial_particles(self):
        """A ParticleSet of all particles (every rank calls this and keeps its slab).
        Frozen particles carry their final rho, p, e, v; fluid particles carry m, x, v,
        e (rho and p follow from the density summation and the EOS).

        A scene that can build one slab alone also defines :meth:`initial_x_weights`
        and accepts ``initial_particles(x_range=(lo, hi))``: the particles with lo <= x
        < hi only, with their global ids (then each rank builds its own slab: start-up
        memory per rank O(N / ranks))."""
        raise NotImplementedError

    def initial_x_weights(self):
        """(x, weight) arrays whose weighted quantiles are those of the initial
        particles' x (e.g. lattice planes and their counts), so that the slab cuts can
        be placed before any particle exists; None (the default) if the scene builds
        all particles on every rank."""
        return None

    # reference and errors --------------------------------------------------------
    def metric_terms(self, ps, t) -> dict:
        """{name: (op, value)} over the owned particles, op in 'sum', 'min', 'max'."""
        return {}

    def finish_metrics(self, terms: dict, t) -> dict:
        """Reported metrics from the reduced terms."""
        return {}

    def reference(self, x, t):
        """Reference fields (rho, v, p, e) at positions x, or None."""
        return None


def l1_terms(prefix, vol, mask, values: dict, ref: dict) -> dict:
    """Volume-weighted L1 partial sums sum_i (m_i / rho_i) |f_i - f_ref(x_i)| and the
    matching volume and particle counts, for the particles selected by ``mask``."""
    out = {f"{prefix}vol": ("sum", float(vol[mask].sum())),
           f"{prefix}count": ("sum", int(mask.sum()))}
    for name, f in values.items():
        diff = np.abs(f[mask] - ref[name][mask])
        out[f"{prefix}L1_{name}"] = ("sum", float((vol[mask] * diff).sum()))
        out[f"{prefix}mean_{name}"] = ("sum", float(diff.sum()))
    return out


def l1_terms_1d(ps, window, ref) -> dict:
    """``l1_terms`` of rho, v (its x component), p, e of a 1D scene's owned particles
    selected by ``window``, against ``ref``."""
    n = ps.n_owned
    vals = {"rho": ps.rho[:n], "v": ps.v[:n, 0], "p": ps.p[:n], "e": ps.e[:n]}
    return l1_terms("", ps.m[:n] / ps.rho[:n], window, vals, ref)


def finish_l1(prefix, terms, names) -> dict:
    """L1 norms: the volume-weighted sums as they are (the grid-code convention: the
    window's length/volume is part of the norm), and the particle mean."""
    out = {}
    count = max(terms[f"{prefix}count"], 1)
    for name in names:
        out[f"L1_{name}"] = terms[f"{prefix}L1_{name}"]
        out[f"mean_abs_err_{name}"] = terms[f"{prefix}mean_{name}"] / count
    out["window_volume"] = terms[f"{prefix}vol"]
    return out
