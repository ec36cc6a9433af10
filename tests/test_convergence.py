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

Cost: about 25 s on one loaded core after the numba compile (40 s with it).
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


# -- the scene ------------------------------------------------------------------------
def test_wave_particles_invert_the_cumulative_mass():
    """1D: M(x_i) = x_i + A/k (1 - cos k x_i) = (i + 1/2) L / n to rounding; 3D: the
    lattice planes carry the 1D positions; v, e at t = 0 are the exact wave's."""
    from psph.scenes.wave import wave_positions
    n, L, A = 50, 2.0, 0.1
    x = wave_positions(n, L, A)
    k = 2 * np.pi / L
    np.testing.assert_allclose(x + A / k * (1 - np.cos(k * x)), (np.arange(n) + 0.5) * L / n,
                               rtol=0, atol=1e-14)
    for scene, res in (("sound_wave", {"n": 64}), ("sound_wave3d", {"n_side": 8, "h_over_dx": 2})):
        cls = get_scene(scene)
        cfg = resolve(cls, {}, {"amplitude": "0.01", **{a: str(b) for a, b in res.items()}})
        sc = cls(cfg)
        ps = sc.initial_particles()
        ref = sc.reference(ps.x, 0.0)
        np.testing.assert_allclose(ps.v[:, 0], ref["v"], rtol=0, atol=1e-15)
        np.testing.assert_allclose(ps.e, ref["e"], rtol=1e-15)
        assert np.allclose(ps.m, cfg.rho0 * cfg.L ** cls.dim / len(ps.m))
        assert (ps.x >= 0).all() and (ps.x < cfg.L).all()
        # t_end one period, dt = 0.1 dx / c0, AV and AC off by default
        assert cfg.t_end == pytest.approx(cfg.L / cfg.c0) and not cfg.av and not cfg.ac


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


# -- space -------------------------------------------------------------------------
SPACE = dict(h_over_dx=40, amplitude=1e-6, dt_courant=0.25)  # as tools/convergence.py
_errs = {}


def space_error(scheme, kernel, n, **over):
    """err_rel_v of the wave after one period (cached: tests share runs)."""
    key = (scheme, kernel, n, tuple(sorted(over.items())))
    if key not in _errs:
        _, s = simulate(scheme=scheme, kernel=kernel, n=n, **{**SPACE, **over})
        assert s["failed"] is None
        _errs[key] = s["metrics"]["err_rel_v"]
    return _errs[key]


@pytest.mark.parametrize("scheme", ["KD", "DF"])
@pytest.mark.parametrize("base", ["C4", "C6"])
def test_order4_kernel_beats_order2(scheme, base):
    """n = 256, H = 40 dx (kH = 0.98 < 1): the O4 kernel's error is the smaller one.
    Measured: KD C4 8.1e-2 / 9.2e-4, KD C6 6.2e-2 / 5.5e-4, DF C4 0.107 / 1.0e-3."""
    assert space_error(scheme, f"{base}O4", 256) < space_error(scheme, f"{base}O2", 256)


@pytest.mark.parametrize("scheme", ["KD", "DF"])
@pytest.mark.parametrize("base", ["C4", "C6"])
def test_space_orders(scheme, base):
    """Orders between n = 128 and 256 (errors 1e-1..1e-3, far above the ~1e-5 floors):
    O2 within 2 +- 0.3 (theory 2; the band allows the pre-asymptotic drift at kH ~ 1-2);
    O4 above 3 and above the O2 order (theory 4). Measured: KD C4 1.98 / 3.94, KD C6
    1.99 / 4.03, DF C4 1.89 / 3.98, DF C6 1.92."""
    def order(kernel):
        return np.log2(space_error(scheme, kernel, 128) / space_error(scheme, kernel, 256))
    o2, o4 = order(f"{base}O2"), order(f"{base}O4")
    assert abs(o2 - 2.0) < 0.3, (o2, o4)
    assert o4 > 3.0 and o4 > o2, (o2, o4)


def test_measured_error_is_not_the_nonlinearity():
    """The linearised wave is exact to O(A): at A = 1e-5 instead of 1e-6 the error of a
    run must change by far less than itself (nonlinear part ~4e-5 of the wave at
    A = 1e-5, the KD C4O4 n = 256 error ~1e-3): within 10 %."""
    e6 = space_error("KD", "C4O4", 256)
    e5 = space_error("KD", "C4O4", 256, amplitude=1e-5)
    assert abs(e5 / e6 - 1.0) < 0.1, (e5, e6)


def test_3d_wave_order_two_and_planar():
    """sound_wave3d, KD C4O2, H = 4 dx, half a period, n_side 12 and 16: order 2 +- 0.3
    (theory 2; measured 2.03, and 2.04 from 16 to 24); the transverse velocity stays
    at rounding (the lattice is mirror-symmetric in y and z, so the transverse sums
    cancel pairwise): below 1e-6 of the wave's speed (measured ~1e-9)."""
    errs = []
    for n_side in (12, 16):
        _, s = simulate("sound_wave3d", scheme="KD", kernel="C4O2", n_side=n_side,
                        h_over_dx=4, amplitude=1e-6, dt_courant=0.25, n_periods=0.5)
        m = s["metrics"]
        assert s["failed"] is None and m["err_rel_vt"] < 1e-6, m["err_rel_vt"]
        errs.append(m["err_rel_v"])
    order = np.log(errs[0] / errs[1]) / np.log(16 / 12)
    assert abs(order - 2.0) < 0.3, (errs, order)
