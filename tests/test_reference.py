"""Tests for the stored finite-volume reference solutions and their generator.

* psph.exact.reference loads both stored solutions and interpolates them;
* the stored solutions agree with the independent references in
  ``<repo>/../shared/reference`` (skipped when that folder is absent);
* tools/fv_reference.py itself: low-resolution runs are close to the stored
  solutions, the scheme is conservative, well balanced and second order in
  spherical geometry, stable at r = 0, keeps rho, p > 0, and reproduces the
  exact planar Sod star state; limiter unit checks.

Tolerances (L1 = mean |difference| over the compared points; measured values
and reasoning in brackets):

* stored shu_osher vs shared MUSCL-HLLC 8000-cell file: rho 1.2e-3
  [stored file is 16000 cells; self-convergence |16000 - 32000| = 2.4e-4, so
  the difference is mostly the shared file's own resolution error].  The
  tolerance 2.5e-3 is ~2x the measured value; a 2000-cell solution
  (3.3e-3) or the stored solution shifted by 3 cells (3.7e-3) fails it.
* stored sod_spherical (16000 cells) vs shared 4000-cell file: rho 1.26e-4,
  u 1.75e-4, p 6.5e-5 [|16000 - 32000| = 2e-5; my own 4000-cell run differs
  from the shared file by 5.8e-5, a 1000-cell run by 3.7e-4]; tolerances
  2x the measured values (the stored solution shifted by 3 cells fails u, p).
* 400-cell shu_osher vs stored: rho 4.2e-2 (first order: 8.6e-2);
  tolerance 6e-2.  200-cell spherical Sod vs stored: SPH_LOWRES_TOL below.
"""

import dataclasses
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from psph.exact.reference import KNOWN_REFERENCES, interp_reference, load_reference

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(__file__).resolve().parents[2] / "shared" / "reference"
SHARED_FILES = {
    "shu_osher": SHARED / "shuosher_ref_8000.txt",
    "sod_spherical": SHARED / "sphsod_ref_4000.txt",
}

# L1(rho/u/p) tolerances vs the independent shared references (measured
# values in the comments), see module docstring.
SHARED_TOL = {
    "shu_osher": {"rho": 2.5e-3, "v": 8e-4, "p": 2.5e-3},  # measured 1.22e-3, 2.8e-4, 1.17e-3
    "sod_spherical": {"rho": 2.5e-4, "v": 3.5e-4, "p": 1.5e-4},  # measured 1.26e-4, 1.75e-4, 6.5e-5
}

# 200-cell spherical Sod (hancock / rk2) vs the stored 16000-cell solution:
# measured rho 2.3e-3 / 2.8e-3, u 4.2e-3 / 5.5e-3, p 1.9e-3 / 2.3e-3;
# the first-order scheme gives 9.9e-3, 1.7e-2, 9.4e-3 and fails.
SPH_LOWRES_TOL = {"rho": 4e-3, "v": 8e-3, "p": 3.5e-3}


def _load_tool():
    path = REPO / "tools" / "fv_reference.py"
    spec = importlib.util.spec_from_file_location("psph_tools_fv_reference", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def fv():
    return _load_tool()


def _l1(x, f, xr, fr):
    return float(np.mean(np.abs(np.interp(xr, x, f) - fr)))


# --------------------------------------------------------------------------
# loader
# --------------------------------------------------------------------------
@pytest.mark.parametrize("name,t_end,xlim", [("shu_osher", 1.8, (-5, 5)), ("sod_spherical", 0.2, (0, 1))])
def test_load_reference(name, t_end, xlim):
    ref = load_reference(name)
    for k in ("x", "rho", "v", "p", "e"):
        assert isinstance(ref[k], np.ndarray) and ref[k].shape == ref["x"].shape
        assert np.all(np.isfinite(ref[k]))
    assert isinstance(ref["meta"], str) and "HLLC" in ref["meta"] and "command:" in ref["meta"]
    assert ref["gamma"] == pytest.approx(1.4)
    assert ref["t"] == pytest.approx(t_end)
    n = ref["x"].size
    assert n > 500
    assert np.all(np.diff(ref["x"]) > 0)
    assert xlim[0] <= ref["x"][0] < xlim[0] + 0.01 and xlim[1] - 0.01 < ref["x"][-1] <= xlim[1]
    assert np.all(ref["rho"] > 0) and np.all(ref["p"] > 0)
    np.testing.assert_allclose(ref["e"], ref["p"] / (0.4 * ref["rho"]), rtol=1e-14)
    # small enough to live in the repository
    f = REPO / "psph" / "exact" / "data" / f"{name}_ref.txt"
    assert f.stat().st_size < 200_000


def test_unknown_reference_name():
    with pytest.raises(ValueError) as exc:
        load_reference("sod_cylindrical")
    msg = str(exc.value)
    assert "sod_cylindrical" in msg
    for known in ("shu_osher", "sod_spherical"):
        assert known in msg
    assert set(KNOWN_REFERENCES) == {"shu_osher", "sod_spherical"}


def test_interp_reference():
    ref = load_reference("shu_osher")
    at = interp_reference(ref, ref["x"])
    for k in ("rho", "v", "p", "e"):
        np.testing.assert_allclose(at[k], ref[k], rtol=1e-14)
    xm = 0.5 * (ref["x"][1:] + ref["x"][:-1])
    mid = interp_reference(ref, xm)
    np.testing.assert_allclose(mid["rho"], 0.5 * (ref["rho"][1:] + ref["rho"][:-1]), rtol=1e-12)
    # e from interpolated rho, p (not interpolated e)
    np.testing.assert_allclose(mid["e"], mid["p"] / (0.4 * mid["rho"]), rtol=1e-14)
    # accepts a scalar-like list
    out = interp_reference(ref, [-4.5, 4.9])
    assert out["rho"].shape == (2,)


def test_reference_physics():
    """Undisturbed states where no wave can have arrived by t_end."""
    so = load_reference("shu_osher")
    q = interp_reference(so, [-4.9, -4.5])
    np.testing.assert_allclose(q["rho"], 27 / 7, rtol=1e-6)
    np.testing.assert_allclose(q["v"], 4 * np.sqrt(35) / 9, rtol=1e-6)
    np.testing.assert_allclose(q["p"], 31 / 3, rtol=1e-6)
    xr = np.linspace(2.6, 4.99, 50)  # ahead of the shock (at x ~ 2.4)
    q = interp_reference(so, xr)
    # stored rows are thinned to 1e-5 x range(rho) ~ 5e-5 interpolation error
    np.testing.assert_allclose(q["rho"], 1 + 0.2 * np.sin(5 * xr), atol=6e-5)
    np.testing.assert_allclose(q["p"], 1.0, rtol=1e-7)
    # shock position
    x, p = so["x"], so["p"]
    xs = x[np.argmax(p < 5.0)]
    assert 2.35 < xs < 2.45

    sph = load_reference("sod_spherical")
    q = interp_reference(sph, [0.0, 0.1, 0.2])  # rarefaction head at r ~ 0.26
    np.testing.assert_allclose(q["rho"], 1.0, rtol=1e-7)
    np.testing.assert_allclose(q["p"], 1.0, rtol=1e-7)
    np.testing.assert_allclose(q["v"], 0.0, atol=1e-7)
    q = interp_reference(sph, [0.95, 1.0])  # shock at r ~ 0.83
    np.testing.assert_allclose(q["rho"], 0.125, rtol=1e-9)
    assert np.all(sph["v"] > -1e-9)


# --------------------------------------------------------------------------
# agreement with the independent references
# --------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["shu_osher", "sod_spherical"])
def test_agrees_with_shared_reference(name):
    f = SHARED_FILES[name]
    if not f.exists():
        pytest.skip(f"independent reference {f} not available")
    ind = np.loadtxt(f)
    xr, fields = ind[:, 0], {"rho": ind[:, 1], "v": ind[:, 2], "p": ind[:, 3]}
    ref = load_reference(name)
    for k, tol in SHARED_TOL[name].items():
        l1 = _l1(ref["x"], ref[k], xr, fields[k])
        assert l1 < tol, f"{name}: L1({k}) = {l1:.3e} vs independent reference exceeds {tol:.1e}"


# --------------------------------------------------------------------------
# the solver itself
# --------------------------------------------------------------------------
def test_solver_low_resolution_shu_osher(fv):
    ref = load_reference("shu_osher")
    sol = fv.solve("shu_osher", 400)
    assert sol.t == pytest.approx(1.8, abs=1e-12)
    assert np.all(sol.rho > 0) and np.all(sol.p > 0)
    l1 = _l1(ref["x"], ref["rho"], sol.x, sol.rho)
    assert l1 < 6e-2, f"400-cell L1(rho) = {l1:.3e}"
    # second order matters: the first-order scheme is clearly worse
    sol1 = fv.solve("shu_osher", 400, limiter="none")
    assert _l1(ref["x"], ref["rho"], sol1.x, sol1.rho) > 1.5 * l1


def test_solver_low_resolution_sod_spherical(fv):
    ref = load_reference("sod_spherical")
    for scheme in ("hancock", "rk2"):
        sol = fv.solve("sod_spherical", 200, scheme=scheme)
        assert np.all(sol.rho > 0) and np.all(sol.p > 0)
        assert not sol.info["boundary_disturbed"]["right"]
        for k, key in (("rho", "rho"), ("v", "u"), ("p", "p")):
            l1 = _l1(ref["x"], ref[k], sol.x, getattr(sol, key))
            tol = SPH_LOWRES_TOL[k]
            assert l1 < tol, f"{scheme}: 200-cell L1({k}) = {l1:.3e}"


def _cell_volumes(x, dx, spherical):
    if spherical:
        return ((x + 0.5 * dx) ** 3 - (x - 0.5 * dx) ** 3) / 3.0
    return np.full(x.shape, dx)


def _totals(sol, gamma, spherical):
    dx = sol.x[1] - sol.x[0]
    V = _cell_volumes(sol.x, dx, spherical)
    E = sol.p / (gamma - 1) + 0.5 * sol.rho * sol.u**2
    return np.array([np.sum(sol.rho * V), np.sum(sol.rho * sol.u * V), np.sum(E * V)])


@pytest.mark.parametrize("scheme", ["hancock", "rk2"])
def test_conservation_periodic(fv, scheme):
    """Planar periodic box with shocks: mass, momentum, energy to round-off."""
    def init(x):
        rho = 1.0 + 0.2 * np.sin(2 * np.pi * x) + np.where(np.abs(x) < 0.2, 2.0, 0.0)
        u = 0.5 + 0.0 * x
        p = np.where(np.abs(x) < 0.2, 10.0, 1.0)
        return rho, u, p

    pb = dataclasses.replace(fv.PROBLEMS["shu_osher"], name="periodic", xmin=-1.0, xmax=1.0,
                             left_bc="periodic", right_bc="periodic", init=init)
    s0 = fv.solve(pb, 200, t_end=0.0, scheme=scheme)
    s1 = fv.solve(pb, 200, t_end=0.3, scheme=scheme)
    assert s1.steps > 20
    assert np.all(s1.rho > 0) and np.all(s1.p > 0)
    assert np.max(np.abs(s1.rho - s0.rho)) > 0.1  # something happened
    tot0, tot1 = _totals(s0, 1.4, False), _totals(s1, 1.4, False)
    np.testing.assert_allclose(tot1, tot0, rtol=1e-12, atol=1e-12)


def test_conservation_and_balance_spherical(fv):
    """Spherical Sod: mass and energy conserved (nothing reaches r = 1, no
    flux through r = 0); a uniform gas at rest stays exactly at rest."""
    pb = fv.PROBLEMS["sod_spherical"]
    s0 = fv.solve(pb, 200, t_end=0.0)
    s1 = fv.solve(pb, 200)
    t0, t1 = _totals(s0, 1.4, True), _totals(s1, 1.4, True)
    np.testing.assert_allclose(t1[[0, 2]], t0[[0, 2]], rtol=1e-12)

    still = dataclasses.replace(pb, init=lambda r: (1.0 + 0 * r, 0 * r, 1.0 + 0 * r))
    s = fv.solve(still, 100, t_end=0.2)
    assert np.max(np.abs(s.u)) < 1e-13
    np.testing.assert_allclose(s.p, 1.0, rtol=1e-13)


def test_planar_sod_star_state(fv):
    """Independent check of the Riemann solver / scheme: exact Sod star
    state p* = 0.30313, u* = 0.92745 on the plateau between rarefaction tail
    (x = 0.486) and contact (x = 0.685) at t = 0.2."""
    def init(x):
        left = x < 0.5
        return np.where(left, 1.0, 0.125), 0.0 * x, np.where(left, 1.0, 0.1)

    pb = dataclasses.replace(fv.PROBLEMS["shu_osher"], name="sod", xmin=0.0, xmax=1.0, init=init)
    # measured max relative deviations on these windows: hancock 5e-4,
    # rk2 9e-4 (p, u, rho*_L) and 3.5e-3 (rho*_R: overshoot next to the contact)
    for scheme, rtol in (("hancock", 2e-3), ("rk2", 6e-3)):
        s = fv.solve(pb, 400, t_end=0.2, scheme=scheme)
        m = (s.x > 0.53) & (s.x < 0.65)
        np.testing.assert_allclose(s.p[m], 0.303130, rtol=rtol)
        np.testing.assert_allclose(s.u[m], 0.927453, rtol=rtol)
        np.testing.assert_allclose(s.rho[m], 0.426319, rtol=rtol)
        m = (s.x > 0.71) & (s.x < 0.83)  # between contact and shock (x = 0.850)
        np.testing.assert_allclose(s.rho[m], 0.265574, rtol=rtol)
        np.testing.assert_allclose(s.p[m], 0.303130, rtol=rtol)


def test_cli_writes_and_checks(fv, tmp_path, capsys):
    out = tmp_path / "so.txt"
    assert fv.main(["shu_osher", "--cells", "200", "-o", str(out), "--check",
                    str(REPO / "psph" / "exact" / "data" / "shu_osher_ref.txt")]) == 0
    text = out.read_text()
    assert "# x rho u p" in text and "# gamma = 1.4" in text and "# cells = 200" in text
    assert "# command: python tools/fv_reference.py shu_osher --cells 200" in text
    tab = fv.read_table(out)
    assert 50 < tab["x"].size <= 200
    assert "L1" in capsys.readouterr().out


@pytest.mark.parametrize("limiter", ["minmod", "vanleer", "mc"])
def test_limiters(fv, limiter):
    dm = np.array([1.0, -1.0, 1.0, -0.3, 0.0, 2.0, 1.0, -0.5])
    dp = np.array([-1.0, 1.0, -0.5, 0.9, 1.0, 2.0, 3.0, -1.5])
    s = fv._limited_slope(dm, dp, limiter)
    np.testing.assert_array_equal(s[:5], 0.0)  # extrema and flat sides: no slope
    assert s[5] == pytest.approx(2.0)  # linear data reproduced
    expected = {"minmod": (1.0, -0.5), "vanleer": (1.5, -0.75), "mc": (2.0, -1.0)}[limiter]
    np.testing.assert_allclose(s[6:], expected)


def _smooth_spherical_pulse(r):
    rho = 1.0 + 0.2 * np.exp(-(((r - 0.5) / 0.1) ** 2))
    return rho, 0.0 * r, rho**1.4


@pytest.mark.parametrize("scheme", ["hancock", "rk2"])
def test_spherical_second_order(fv, scheme):
    """Smooth isentropic pulse in spherical geometry (origin included):
    second-order convergence of u and p (measured orders 2.1 hancock, 2.05
    rk2; e.g. leaving out the geometric source in the Hancock predictor gives
    order ~1)."""
    pb = dataclasses.replace(fv.PROBLEMS["sod_spherical"], init=_smooth_spherical_pulse)
    fine = fv.solve(pb, 800, t_end=0.15, scheme=scheme)
    err = []
    for n in (100, 200):
        s = fv.solve(pb, n, t_end=0.15, scheme=scheme)
        err.append(np.mean(np.abs(np.interp(s.x, fine.x, fine.u) - s.u))
                   + np.mean(np.abs(np.interp(s.x, fine.x, fine.p) - s.p)))
    order = np.log2(err[0] / err[1])
    assert order > 1.7, f"observed order {order:.2f}, errors {err}"


def test_spherical_origin_stable(fv):
    """Round-off pressure noise in a gas at rest must not grow at r = 0
    (it did, to |u| ~ 0.2, with the plain dr time-step limit at CFL 0.8)."""
    rng = np.random.default_rng(1)
    pb = dataclasses.replace(
        fv.PROBLEMS["sod_spherical"],
        init=lambda r: (1.0 + 0 * r, 0 * r, 1.0 + 1e-10 * rng.standard_normal(r.size)))
    for scheme in ("hancock", "rk2"):
        s = fv.solve(pb, 100, t_end=2.0, scheme=scheme, cfl=0.9)
        assert np.max(np.abs(s.u)) < 1e-9
