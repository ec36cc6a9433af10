"""Convergence of the time integrators and of the kernels on the smooth sound wave
(psph/scenes/wave.py: a periodic linear travelling wave, exact up to O(A^2)).

Time: one particle set and one H, a sequence of fixed dt; the error of each run is
measured against a run at a much smaller dt of the same spatial discretisation, so only
the time error remains. Both integrators are second order (DESIGN.md section 1: KDK
leapfrog with predicted velocities, Heun RK2), so the measured order must be 2 +- 0.2:
the band is the size of the pre-asymptotic drift of the order over one halving at
these dt (the global error is C dt^2 (1 + O(dt^2)); a first-order integrator gives 1).

Space: resolution n doubled with H/dx fixed (= 40; at smaller H/dx the lattice error of
the sums, which does not fall with n at fixed H/dx, hides the order: see
tools/convergence.py and docs/convergence.md). The smoothing error of a kernel of order
p is O((kH)^p) (its second moment vanishes for p = 4: Dehnen & Aly 2012, section 2), so
theory says: O2 order 2, O4 order 4 while the error is above the lattice and
nonlinearity floors (~1e-5 of the wave here), and at the same resolution the O4 kernel
has the smaller error once kH < 1. Measured values are in the comments, not the bounds.

Cost: about 15 s on one loaded core after the numba compile.
"""
import numpy as np
import pytest

from psph.config import resolve
from psph.driver import Simulation
from psph.scenes import get_scene


def simulate(scene="sound_wave", **sets):
    cls = get_scene(scene)
    cfg = resolve(cls, {}, {"progress": "false", **{k: str(v) for k, v in sets.items()}})
    sim = Simulation(cls(cfg), cfg)
    summary = sim.run()
    return sim, summary


def final_state(sim):
    """(x, v, e) of the particles ordered by id."""
    ps = sim.ps.host_copy()
    n = ps.n_owned
    o = np.argsort(ps.id[:n])
    return ps.x[:n][o], ps.v[:n][o], ps.e[:n][o]


# -- time --------------------------------------------------------------------------
T_END = 0.25          # a quarter period of the wave (L = c0 = 1)
STEPS = (16, 32, 64, 128)
REF_STEPS = 2048      # its time error is 1/256 of the finest run's: raises the last order by < 0.01
TIME_SETUP = dict(scheme="KD", kernel="C4O2", n=64, h_over_dx=4, amplitude=1e-3,
                  t_end=T_END)


def time_errors(integrator):
    """Max |v - v_ref| / (c0 A) at t_end for each number of steps, and the orders."""
    def state(steps):
        sim, _ = simulate(integrator=integrator, dt=repr(T_END / steps), **TIME_SETUP)
        assert sim.step_no == steps
        return final_state(sim)
    ref = state(REF_STEPS)
    errs = []
    for s in STEPS:
        x, v, e = state(s)
        errs.append(float(np.abs(v - ref[1]).max() / TIME_SETUP["amplitude"]))
    orders = [np.log2(a / b) for a, b in zip(errs, errs[1:])]
    return errs, orders


@pytest.mark.parametrize("integrator", ["leapfrog", "rk2"])
def test_time_order_is_two(integrator):
    errs, orders = time_errors(integrator)
    # the errors are far above rounding (v ~ 1e-3, rounding of v ~ 1e-16 per step)
    assert errs[-1] > 1e-9, errs
    for o in orders:
        assert abs(o - 2.0) < 0.2, (integrator, errs, orders)
