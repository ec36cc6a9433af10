"""Tests of the exact reference solutions in psph.exact (Riemann problem, gas ball)."""

import numpy as np
import pytest
from scipy.integrate import quad

from psph.exact.gasball import GasBall
from psph.exact.riemann import riemann_exact, star_state, wave_positions

GAMMA = 1.4
SOD_L, SOD_R = (1.0, 0.0, 1.0), (0.125, 0.0, 0.1)


def test_sod_star_state_and_shock():
    p_star, u_star = star_state(SOD_L, SOD_R, GAMMA)
    assert p_star == pytest.approx(0.303130, abs=1e-6)
    assert u_star == pytest.approx(0.927453, abs=1e-6)
    w = wave_positions(SOD_L, SOD_R, GAMMA, t=0.2)
    assert set(w) == {"left_head", "left_tail", "contact", "right_shock"}
    assert w["right_shock"] == pytest.approx(0.850431, abs=1e-6)
    assert w["contact"] == pytest.approx(0.5 + 0.2 * u_star, abs=1e-14)
    assert list(w.values()) == sorted(w.values())


def test_toro_table_4_3():
    # Toro Table 4.3, tests 3-5 (both shocks and left shock / right rarefaction)
    cases = [((1.0, 0.0, 1000.0), (1.0, 0.0, 0.01), 460.894, 19.5975),
             ((5.99924, 19.5975, 460.894), (5.99242, -6.19633, 46.0950), 1691.64, 8.68975),
             ((1.0, -2.0, 0.4), (1.0, 2.0, 0.4), 0.00189, 0.0)]
    for left, right, p_ref, u_ref in cases:
        p_star, u_star = star_state(left, right, GAMMA)
        assert p_star == pytest.approx(p_ref, rel=1e-5, abs=1e-5)
        assert u_star == pytest.approx(u_ref, rel=1e-5, abs=1e-5)


def test_t0_returns_initial_step():
    x = np.linspace(0.0, 1.0, 11)
    s = riemann_exact(x, 0.0, SOD_L, SOD_R, GAMMA)
    assert np.all(s["rho"][x < 0.5] == 1.0) and np.all(s["rho"][x >= 0.5] == 0.125)
    assert np.all(s["p"][x < 0.5] == 1.0) and np.all(s["p"][x >= 0.5] == 0.1)
    assert np.all(s["v"] == 0.0)


def test_rankine_hugoniot_across_shock():
    t = 0.2
    xs = wave_positions(SOD_L, SOD_R, GAMMA, t)["right_shock"]
    S = (xs - 0.5) / t
    s = riemann_exact(np.array([xs - 1e-9, xs + 1e-9]), t, SOD_L, SOD_R, GAMMA)
    rho, v, p, e = s["rho"], s["v"], s["p"], s["e"]
    assert rho[0] > rho[1] and p[0] > p[1]          # compressive shock
    w = v - S                                        # velocity in the shock frame
    mass = rho * w
    mom = rho * w**2 + p
    energy = rho * w * (e + p / rho + 0.5 * w**2)
    assert abs(mass[0] - mass[1]) < 1e-8
    assert abs(mom[0] - mom[1]) < 1e-8
    assert abs(energy[0] - energy[1]) < 1e-8


def test_rarefaction_is_isentropic():
    t = 0.2
    w = wave_positions(SOD_L, SOD_R, GAMMA, t)
    x = np.linspace(w["left_head"], w["contact"], 401)[1:-1]   # fan and left star region
    s = riemann_exact(x, t, SOD_L, SOD_R, GAMMA)
    entropy = s["p"] / s["rho"] ** GAMMA
    assert np.max(np.abs(entropy / (SOD_L[2] / SOD_L[0] ** GAMMA) - 1.0)) < 1e-10
    fan = (x > w["left_head"]) & (x < w["left_tail"])
    assert np.all(np.diff(s["rho"][fan]) < 0) and fan.sum() > 100


def test_mirror_symmetry():
    left, right = (1.0, 0.75, 1.0), (0.125, -0.3, 0.1)
    x0, t = 0.4, 0.15
    x = np.linspace(-0.3, 1.1, 1001)
    a = riemann_exact(x, t, left, right, GAMMA, x0=x0)
    mirrored = lambda q: (q[0], -q[1], q[2])
    b = riemann_exact(2 * x0 - x, t, mirrored(right), mirrored(left), GAMMA, x0=x0)
    # keep away from the discontinuities, where the side x == wave is ambiguous
    w = wave_positions(left, right, GAMMA, t, x0=x0)
    ok = np.min(np.abs(x[:, None] - np.array(list(w.values()))[None, :]), axis=1) > 1e-9
    for q, sign in (("rho", 1), ("v", -1), ("p", 1), ("e", 1)):
        np.testing.assert_allclose(a[q][ok], sign * b[q][ok], rtol=1e-12, atol=1e-14)


def test_vacuum_generation():
    left, right = (1.0, -5.0, 0.4), (1.0, 5.0, 0.4)
    p_star, u_star = star_state(left, right, GAMMA)
    assert p_star == 0.0 and np.isnan(u_star)
    t = 0.1
    w = wave_positions(left, right, GAMMA, t)
    assert "contact" not in w
    a = np.sqrt(GAMMA * 0.4)
    assert w["left_tail"] == pytest.approx(0.5 + t * (-5.0 + 2 * a / (GAMMA - 1)), abs=1e-14)
    x = np.linspace(0.0, 1.0, 2001)
    s = riemann_exact(x, t, left, right, GAMMA)
    vac = (x > w["left_tail"]) & (x < w["right_tail"])
    assert vac.sum() > 100
    for q in ("rho", "p", "e"):
        assert np.all(s[q][vac] == 0.0)
        assert np.all(np.isfinite(s[q]))
    assert np.all(s["rho"][~vac] > 0.0)


@pytest.mark.parametrize("left, right, gamma", [
    ((0.0, 0.0, 1.0), SOD_R, GAMMA),
    (SOD_L, (0.125, 0.0, -0.1), GAMMA),
    (SOD_L, SOD_R, 1.0),
])
def test_riemann_bad_input(left, right, gamma):
    with pytest.raises(ValueError):
        star_state(left, right, gamma)
    with pytest.raises(ValueError):
        riemann_exact(np.linspace(0, 1, 5), 0.1, left, right, gamma)


def test_gasball_radius():
    ball = GasBall(R0=1.0, rho0=1.0, p0=1.0, gamma=1.4)
    assert ball.R(0.0) == 1.0
    assert ball.R(1.0) == pytest.approx(1.782549, abs=1e-6)
    assert ball.R(2.0) == pytest.approx(3.255085, abs=1e-6)
    np.testing.assert_allclose(ball.R(np.array([1.0, 2.0])), [ball.R(1.0), ball.R(2.0)], rtol=0, atol=0)


def test_gasball_five_thirds_explicit_vs_quadrature():
    kw = dict(R0=0.7, rho0=2.0, p0=0.5, gamma=5.0 / 3.0)
    t = np.array([1e-3, 0.1, 0.5, 1.0, 3.0, 20.0])
    R_exp = GasBall(**kw).R(t)
    R_quad = GasBall(force_quadrature=True, **kw).R(t)
    np.testing.assert_allclose(R_exp, np.sqrt(0.7**2 + GasBall(**kw).U ** 2 * t**2), rtol=1e-15)
    np.testing.assert_allclose(R_quad, R_exp, rtol=0, atol=1e-9)


def test_gasball_rdot_finite_difference():
    ball = GasBall(gamma=1.4)
    h = 1e-4
    for t in (0.05, 0.5, 2.0):
        fd = (ball.R(t + h) - ball.R(t - h)) / (2 * h)
        assert fd == pytest.approx(ball.Rdot(t), rel=1e-7)
    assert ball.Rdot(0.0) == 0.0
    assert ball.Rdot(1e6) == pytest.approx(ball.U, rel=1e-6)


@pytest.mark.parametrize("gamma", [1.4, 5.0 / 3.0, 1.2])
def test_gasball_energy_conservation(gamma):
    ball = GasBall(R0=1.0, rho0=1.3, p0=0.8, gamma=gamma)

    def energy(t):
        R = ball.R(t)

        def density(r):  # kinetic + thermal energy per unit radius
            q = ball.profiles(r, t)
            return 4 * np.pi * r**2 * q["rho"] * (0.5 * q["v_r"] ** 2 + q["e"])

        return quad(density, 0.0, R, epsabs=0.0, epsrel=1e-12)[0]

    E0 = energy(0.0)
    # at t = 0 all energy is thermal: 4 pi p0 R0^3 / (gamma - 1) * int_0^1 (1 - xi^2) xi^2 dxi
    assert E0 == pytest.approx(8 * np.pi / 15 * 0.8 / (gamma - 1), rel=1e-12)
    for t in (0.3, 1.0, 4.0):
        assert energy(t) == pytest.approx(E0, rel=1e-6)


def test_gasball_profiles():
    ball = GasBall(gamma=1.4)
    t = 1.0
    R = ball.R(t)
    r = np.array([0.0, 0.5 * R, 0.999999 * R, R, 1.5 * R])
    q = ball.profiles(r, t)
    assert np.all(q["rho"][:3] == pytest.approx(1.0 / R**3))
    assert np.all([q[k][3:] == 0.0 for k in q])
    np.testing.assert_allclose(q["e"], q["p"] / np.where(q["rho"] > 0, 0.4 * q["rho"], 1.0), rtol=1e-13)
    np.testing.assert_allclose(q["e"], ball.e_exact(r / R, t), rtol=1e-14)
    assert q["v_r"][2] == pytest.approx(0.999999 * ball.Rdot(t), rel=1e-14)


@pytest.mark.parametrize("kw", [dict(R0=0.0), dict(rho0=-1.0), dict(p0=0.0), dict(gamma=1.0)])
def test_gasball_bad_input(kw):
    with pytest.raises(ValueError):
        GasBall(**kw)


def test_gasball_negative_time():
    with pytest.raises(ValueError):
        GasBall().R(-1.0)
