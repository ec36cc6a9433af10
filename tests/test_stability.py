"""CI subset of the stability suite (tools/stability_suite.py, docs/stability.md).

Measured values (CPU, one core, the scenes' defaults, `python tools/stability_suite.py`);
each tolerance is about 1.5x the measured error, or a band around the measured value:
    strong_shock KD C4O2       L1(rho) 6.73e-2, shell peak rho / rho*_R 0.99
    double_rarefaction KD C4O4 L1(rho) 6.11e-3, largest gap / exact spacing 1.96
                               (DF: 7.7, the two halves separate)
    noh KD C4O2                L1(rho) 1.37e-1, wall density dip -0.58
    sedov KD C2O2              R_peak / R - 1 = -0.019, energy drift -4e-4
    lattice KD C4O2            min pair distance 0.99 dx, rms displacement 0.022 dx
Known failures (deterministic: they happen in the first step, from the initial data):
    strong_shock KD C4O4 fails in step 1 with e < 0 next to the contact (the AC of a
    sign-changing kernel moves heat from cold to hot); av_kernel = base survives.
    sedov DF C6O6 fails in the initial state with S_a < 0 (80 neighbours are too few
    for an order-6 kernel: m W(0) > rho).
Total about 15 s on one core after the numba compile.
"""
import csv
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from psph.config import resolve
from psph.driver import Simulation
from psph.scenes import get_scene
from psph.scenes.hard import nearest_distance_periodic, noh_exact, sedov_xi0

REPO = Path(__file__).resolve().parents[1]


def _suite():
    name = "psph_tools_stability_suite"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, REPO / "tools" / "stability_suite.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


def run(scene, **sets):
    cls = get_scene(scene)
    cfg = resolve(cls, {}, {"progress": "false", **{k: str(v) for k, v in sets.items()}})
    return Simulation(cls(cfg), cfg).run()


# -- exact solutions and helpers ----------------------------------------------------
def test_noh_exact_satisfies_jump_conditions():
    """Mass, momentum and energy fluxes across the right shock (speed D = 1/3 for gamma
    5/3) balance in the shock frame: cold pre-shock gas at u = -1, post-shock at rest."""
    g, t = 5.0 / 3.0, 0.6
    D = 0.5 * (g - 1.0)
    xs = 0.5 + D * t
    ex = noh_exact(np.array([xs - 1e-6, xs + 1e-6]), t, gamma=g)
    rho, v, p, e = ex["rho"], ex["v"] - D, ex["p"], ex["e"]  # shock frame
    assert rho[0] == pytest.approx(4.0) and rho[1] == 1.0
    assert rho[0] * v[0] == pytest.approx(rho[1] * v[1])
    assert rho[0] * v[0] ** 2 + p[0] == pytest.approx(rho[1] * v[1] ** 2 + p[1])
    h = e + p / rho + 0.5 * v ** 2
    assert h[0] == pytest.approx(h[1])


def test_sedov_constant_and_radius():
    assert sedov_xi0(5.0 / 3.0) == pytest.approx(1.15167)
    cls = get_scene("sedov")
    cfg = resolve(cls, {}, {})
    sc = cls(cfg)
    assert sc.R_exact(cfg.t_end) == pytest.approx(1.15167 * cfg.t_end ** 0.4)
    assert sc.R_exact(cfg.t_end) + cfg.H < 0.5  # the smoothed front stays inside the box
    ps = sc.initial_particles()
    e_blast = (ps.m * ps.e).sum() - ps.m.sum() * cfg.p0 / ((cfg.gamma - 1) * cfg.rho0)
    assert e_blast == pytest.approx(cfg.E, rel=1e-12)


def test_nearest_distance_periodic():
    x = np.array([[0.05, 0.5], [0.95, 0.5], [0.5, 0.1], [0.5, 0.4]])
    d = nearest_distance_periodic(x, np.array([1.0, 1.0]))
    assert d == pytest.approx([0.1, 0.1, 0.3, 0.3])


def test_failure_reasons():
    s = _suite()
    msg = ("step 3 (t = 0.1): particle id 7 at x = (0.5) has S_a = -0.0019 (rho = 0.07, "
           "m W(0) = 0.08) dv = [1.], de = 2; 5 particle(s) bad")
    assert s.short_reason(msg) == "S_a = -0.0019 <= 0 (5 particles)"
    assert s.parse_failure(msg) == (3, 0.1)
    msg = "step 9 (t = 2): particle id 1 at x = (0.1) has rho = 1.4, p = -0.15, e = -0.16; 1 particle(s) bad"
    assert s.short_reason(msg) == "e = -0.16 <= 0"


# -- the CI subset of the suite -----------------------------------------------------
def test_strong_shock_kd_c4o2():
    s = run("strong_shock", scheme="KD", kernel="C4O2")
    m = s["metrics"]
    assert s["failed"] is None and s["t"] == pytest.approx(0.012)
    assert m["L1_rho"] < 0.10, m["L1_rho"]                       # measured 6.73e-2
    assert 0.9 < m["shell_rho_max_rel"] < 1.1, m["shell_rho_max_rel"]  # measured 0.99
    c = m["conservation"]
    assert c["momentum_change"][0] == pytest.approx(c["momentum_change_expected"][0], rel=1e-3)
    assert abs(c["energy_rel_drift"]) < 1e-4


def test_double_rarefaction_kd_c4o4():
    s = run("double_rarefaction", scheme="KD", kernel="C4O4")
    m = s["metrics"]
    assert s["failed"] is None and s["t"] == pytest.approx(0.15)
    assert m["L1_rho"] < 9e-3, m["L1_rho"]                       # measured 6.11e-3
    assert m["gap_rel"] < 3.0, m["gap_rel"]                      # measured 1.96


def test_noh_kd_c4o2_wall_heating():
    s = run("noh", scheme="KD", kernel="C4O2")
    m = s["metrics"]
    assert s["failed"] is None
    assert m["L1_rho"] < 0.2, m["L1_rho"]                        # measured 0.137
    # the wall-heating dip is there (measured -0.58), and the shocks are in place
    assert -0.8 < m["wall_rho_dip"] < -0.3, m["wall_rho_dip"]
    assert abs(m["shock_pos_err_H"]) < 1.0, m["shock_pos_err_H"]


def test_sedov_kd_c2o2_shock_radius():
    s = run("sedov", scheme="KD", kernel="C2O2")
    m = s["metrics"]
    assert s["failed"] is None
    assert abs(m["R_peak_rel_err"]) < 0.05, m["R_peak_rel_err"]  # measured -0.019
    assert abs(m["conservation"]["energy_rel_drift"]) < 2e-3     # measured -4e-4


def test_lattice_kd_c4o2_does_not_pair():
    s = run("lattice", scheme="KD", kernel="C4O2")
    m = s["metrics"]
    assert s["failed"] is None and m["n_cross"] == pytest.approx(20.0)
    assert not m["paired"] and m["min_pair_dx"] > 0.8, m["min_pair_dx"]  # measured 0.99
    assert m["disp_rms_dx"] < 0.06, m["disp_rms_dx"]  # measured 0.022 (0.041 at t = 0)


def test_known_failures_are_reported(tmp_path):
    """Through the suite's own runner and files: a run that fails in its first step, one
    whose initial state is invalid, the fix of the first, and a resumed suite run."""
    s = _suite()
    r = s.run_one("strong_shock", "C4O4", "KD", "default")
    assert r["status"] == "failed" and r["fail_step"] == 1 and r["reason"].startswith("e = -")
    assert "particle id" in r["message"]
    r = s.run_one("sedov", "C6O6", "DF", "default")
    assert r["status"] == "failed" and r["fail_step"] == 0 and r["reason"].startswith("S_a = -")
    r = s.run_one("strong_shock", "C4O4", "KD", "av_base")
    assert r["status"] == "ok" and r["passed"] and r["value"] < 0.1
    csv_path, md = tmp_path / "s.csv", tmp_path / "s.md"
    args = ["--cases", "strong_shock", "--kernels", "C4O4", "--schemes", "KD",
            "--variants", "default", "--csv", str(csv_path), "--md", str(md)]
    s.main(args)
    s.main(args)  # resumed: nothing left to run
    rows = list(csv.DictReader(open(csv_path)))
    assert len(rows) == 1 and rows[0]["status"] == "failed"
    text = md.read_text()
    assert text.startswith("<!-- made by: python tools/stability_suite.py --cases strong_shock")
    assert "**FAIL** step 1" in text
