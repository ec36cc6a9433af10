"""Shared helpers for the tests: configs and one right-hand-side evaluation on a
hand-built particle set."""
import os

import numpy as np

from psph.backends.cpu import CPUBackend
from psph.config import RUN_PARAMS, Config
from psph.kernels import get_kernel
from psph.parallel.comm import SerialComm
from psph.parallel.domain import Domain


def make_cfg(**over):
    values = {p.name: p.default for p in RUN_PARAMS}
    values["gamma"] = 1.4
    values.update(over)
    return Config(values)


def lattice(dim, n_per_axis, dx, jitter=0.0, seed=0):
    axes = [np.arange(n_per_axis) * dx + 0.5 * dx] * dim
    x = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dim)
    if jitter:
        x = x + np.random.default_rng(seed).uniform(-jitter, jitter, x.shape) * dx
    return x


def evaluate(ps, cfg, box=None, periodic=None, density=True):
    """Halos, neighbours, (density), eos, rhs on ``ps``; returns the rhs diagnostics.
    ``box`` = (lo, hi) arrays for periodic axes; open axes need none."""
    dim = ps.dim
    kernel = get_kernel(cfg.kernel, dim)
    backend = CPUBackend(kernel, cfg)
    periodic = periodic or (False,) * dim
    lo, hi = box if box is not None else (np.full(dim, -np.inf), np.full(dim, np.inf))
    dom = Domain(SerialComm(), dim, lo, hi, periodic, cfg.H)
    dom.exchange_halos(ps)
    backend.neighbours(ps)
    if density:
        backend.density(ps)
        backend.eos(ps)
    else:
        n = ps.n_owned
        ps.p[:n] = (cfg.gamma - 1) * ps.rho[:n] * ps.e[:n]
        ps.c[:n] = np.sqrt(cfg.gamma * ps.p[:n] / ps.rho[:n])
    backend.av_switch_factor(ps)  # a no-op without av_switch
    dom.update_halos(ps, ("rho", "p", "c", "av_s"))
    return backend.rhs(ps), backend


def crash_on_rename(monkeypatch, final_name):
    """os.replace raises where the target is ``final_name``: the process 'dies' after
    writing the temporary file and before it takes the final name."""
    real = os.replace

    def replace(src, dst):
        if os.path.basename(dst) == final_name:
            raise OSError("killed")
        real(src, dst)

    monkeypatch.setattr(os, "replace", replace)


def assert_conserves(ps, n):
    """The evaluated dv, de of the first n particles (all of them owned, no walls) conserve
    momentum and total energy to rounding: sum m dv = 0, sum m (v . dv + de) = 0."""
    m, v = ps.m[:n], ps.v[:n]
    scale = np.abs(m[:, None] * ps.dv).sum()
    assert np.abs((m[:, None] * ps.dv).sum(axis=0)).max() < 1e-12 * scale
    dE = (m * ((v * ps.dv).sum(axis=1) + ps.de)).sum()
    assert abs(dE) < 1e-12 * (np.abs(m * (v * ps.dv).sum(axis=1)).sum() + np.abs(m * ps.de).sum())
