"""CI subset of the stability suite (tools/stability_suite.py, docs/stability.md), checked
against the exact solutions (psph/scenes/hard.py; Riemann solver for the tubes).

Every bound comes from the exact solution and the method's resolution, not from psph's
own output; each test says which. Two recurring ones:
  * smeared exact solution: the L1(rho) error of the exact solution convolved with a
    positive kernel (Wendland C2) of support 2H, i.e. each discontinuity smeared over
    4H: a method that resolves the solution to its kernel support does at least as well
    (``smeared_l1``);
  * plateaus: where the exact solution is constant, away from the smoothed waves by 2H
    (3H from the Noh wall), the state must be the exact one to a few percent.
Measured values (CPU, one core, KD, the scenes' defaults) are in the comments.
Known failures (deterministic: they happen in the first step, from the initial data):
    strong_shock KD C4O4 fails in step 1 with e < 0 next to the contact (the AC of a
    sign-changing kernel moves heat from cold to hot); av_kernel = base survives.
    sedov DF C6O6 fails in the initial state with S_a < 0 (80 neighbours are too few
    for an order-6 kernel: m W(0) > rho).
Total about 20 s on one core after the numba compile.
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
from psph.exact.riemann import wave_positions
from psph.particles import FLUID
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
    """(summary, simulation, scene) of one run with the scene's defaults and ``sets``."""
    cls = get_scene(scene)
    cfg = resolve(cls, {}, {"progress": "false", **{k: str(v) for k, v in sets.items()}})
    sc = cls(cfg)
    sim = Simulation(sc, cfg)
    return sim.run(), sim, sc


def fluid(sim):
    """x, rho, v, p, e, volume m / rho of the owned fluid particles in 0 < x < 1."""
    ps = sim.ps.host_copy()
    n = ps.n_owned
    x = ps.x[:n, 0]
    sel = (ps.kind[:n] == FLUID) & (x > 0.0) & (x < 1.0)
    return (x[sel], ps.rho[:n][sel], ps.v[:n, 0][sel], ps.p[:n][sel], ps.e[:n][sel],
            (ps.m[:n] / ps.rho[:n])[sel])


def smeared_l1(scene, t, width, lo=0.0, hi=1.0, mask=None):
    """L1 over (lo, hi) of the exact rho minus the exact rho convolved with the positive
    Wendland C2 kernel (1 - |q|)^3 (1 + 3|q|) of support ``width`` (fine grid); with
    ``mask`` (a function of the exact rho) only where mask is true."""
    dx = width / 400.0  # the jumps' smeared L1 to 1e-3 relative
    g = np.arange(lo - 2 * width, hi + 2 * width + dx, dx)
    r = scene.reference(g, t)["rho"]
    q = np.arange(-int(width / dx), int(width / dx) + 1) * dx / width
    w = (1 - np.abs(q)) ** 3 * (1 + 3 * np.abs(q))
    sm = np.convolve(r, w / w.sum(), mode="same")
    inside = (g > lo) & (g < hi) & (mask(r) if mask else True)
    return float(np.abs(sm - r)[inside].sum() * dx)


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
    """Toro test 3 against the exact Riemann solution (t = 0.012):
    - L1(rho) below that of the exact solution smeared over 2H (0.105; measured 0.067);
    - the star state left of the contact (tail + 2H .. contact - 2H), where the exact
      p = p* and u = u* are constant: within 5 % (measured p 0.97-1.006 p*, u 0.99-1.04 u*);
    - the shocked shell is 2.35 H wide, wider than the kernel's support 2H, so its
      centre is resolved: its peak within 10 % of rho*_R (measured 0.99);
    - the shock's half-height point within H of the exact position (a jump smoothed by
      a kernel of support H keeps its half-height point within H; measured 0.12 H);
    - momentum: the window gains (p_L - p_R) t exactly (the buffers' pressures), to 1e-3;
    - energy: conserved by the exact solution and by KD's pair terms; 1e-4 is 100 times
      the O(dt^2) integration error a second-order step leaves here (measured 9e-7).
    """
    s, sim, sc = run("strong_shock", scheme="KD", kernel="C4O2")
    m = s["metrics"]
    assert s["failed"] is None and s["t"] == pytest.approx(0.012)
    H, t = sim.cfg.H, sim.t
    assert m["L1_rho"] < smeared_l1(sc, t, 2 * H), m["L1_rho"]
    w = wave_positions(sc.left, sc.right, sim.cfg.gamma, t, x0=sim.cfg.x0)
    x, rho, v, p, e, vol = fluid(sim)
    ref = sc.reference(np.array([0.5 * (w["left_tail"] + w["contact"])]), t)
    star = (x > w["left_tail"] + 2 * H) & (x < w["contact"] - 2 * H)
    assert star.sum() > 50
    assert np.abs(p[star] / ref["p_star"] - 1).max() < 0.05
    assert np.abs(v[star] / ref["u_star"] - 1).max() < 0.05
    assert 0.9 < m["shell_rho_max_rel"] < 1.1, m["shell_rho_max_rel"]
    assert abs(m["shock_pos_err_H"]) < 1.0, m["shock_pos_err_H"]
    c = m["conservation"]
    assert c["momentum_change"][0] == pytest.approx(c["momentum_change_expected"][0], rel=1e-3)
    assert abs(c["energy_rel_drift"]) < 1e-4


def test_double_rarefaction_kd_c4o4():
    """Toro test 2 (123) against the exact solution (t = 0.15): two rarefaction fans
    with a linear velocity -2 .. 0 .. 2 (slope 5.56) and a near vacuum at x0.
    - velocity where rho_exact > 0.1 (the fans and outer states, clear of the near
      vacuum): |v - v_exact| < s H / 2 = 0.056, twice the largest error a positive kernel
      of support H makes at a kink of slope change s (s times its first absolute moment,
      which is below H / 4); the exact v is linear elsewhere (measured max 0.024);
    - no artificial vacuum: the largest gap between particles is below 3 exact spacings
      m / rho* at x0 (a larger gap means a density below rho*/3 where the exact one is
      rho*; measured 1.96; DF: 7.7, the two halves separate).
    """
    s, sim, sc = run("double_rarefaction", scheme="KD", kernel="C4O4")
    m = s["metrics"]
    assert s["failed"] is None and s["t"] == pytest.approx(0.15)
    x, rho, v, p, e, vol = fluid(sim)
    ref = sc.reference(x, sim.t)
    w = wave_positions(sc.left, sc.right, sim.cfg.gamma, sim.t, x0=sim.cfg.x0)
    slope = 2.0 / (w["left_tail"] - w["left_head"])
    away = ref["rho"] > 0.1
    assert np.abs(v - ref["v"])[away].max() < 0.5 * slope * sim.cfg.H
    assert m["gap_rel"] < 3.0, m["gap_rel"]


def test_noh_kd_c4o2_post_shock_state():
    """Planar Noh against the exact solution (t = 0.6, gamma 5/3): between the shocks at
    x0 +- t/3 the gas is at rest with rho = 4 and e = 1/2 (Rankine-Hugoniot).
    - the plateau from 3H off the wall (x0) to 2H before each shock: rho within 2 % of 4,
      e within 2 % of 1/2, |v| < 0.02 u0 (measured 0.5 %, 0.6 %, 0.004). Wall heating
      (an error of the method's viscosity, not of the exact solution) is neither required
      nor measured: it is allowed only within 3H of the wall;
    - L1(rho) below the smeared exact solution (two shocks, 0.06 at 2H) plus the full
      post-shock density missing over +-H at the wall (4 x 2H = 0.16): 0.22 (measured
      0.137);
    - the shocks' half-height points within H of x0 +- t/3 (measured 0.49 H).
    """
    s, sim, sc = run("noh", scheme="KD", kernel="C4O2")
    m = s["metrics"]
    assert s["failed"] is None
    H, t, g = sim.cfg.H, sim.t, sim.cfg.gamma
    rho_post = (g + 1.0) / (g - 1.0)
    assert rho_post == pytest.approx(4.0)
    x, rho, v, p, e, vol = fluid(sim)
    d = np.abs(x - 0.5)
    plateau = (d > 3 * H) & (d < (g - 1.0) / 2.0 * t - 2 * H)
    assert plateau.sum() > 100
    assert np.abs(rho[plateau] / rho_post - 1).max() < 0.02
    assert np.abs(e[plateau] / 0.5 - 1).max() < 0.02
    assert np.abs(v[plateau]).max() < 0.02
    bound = smeared_l1(sc, t, 2 * H) + rho_post * 2 * H
    assert m["L1_rho"] < bound, (m["L1_rho"], bound)
    assert abs(m["shock_pos_err_H"]) < 1.0, m["shock_pos_err_H"]


def test_sedov_kd_c2o2_shock_radius():
    """Sedov-Taylor against R = xi0 (E t^2 / rho0)^(1/5) (t = 0.044, R = 0.330 = 2.3 H):
    - the binned density peak and the front's half-height radius within H of R (a
      positive kernel of support H, C2O2, moves neither by more than H; measured
      -0.019 R = -0.04 H and +0.145 R = 0.34 H);
    - energy (conserved exactly): |drift| < 2e-3, which would move R = (E ...)^(1/5) by
      4e-4 R, far inside the radius bound (measured -4e-4).
    """
    s, sim, sc = run("sedov", scheme="KD", kernel="C2O2")
    m = s["metrics"]
    assert s["failed"] is None
    H, R = sim.cfg.H, m["R_exact"]
    assert abs(m["R_peak"] - R) < H, (m["R_peak"], R, H)
    assert abs(m["R_front"] - R) < H, (m["R_front"], R, H)
    assert abs(m["conservation"]["energy_rel_drift"]) < 2e-3


def test_lattice_kd_c4o2_does_not_pair():
    """The exact solution of a uniform gas at rest is static: the jittered lattice
    (+-0.05 dx per axis, so every pair starts >= 0.9 dx apart, rms displacement 0.041
    dx) may relax by about its jitter, no more: min pair distance > 0.8 dx (measured
    0.99), rms displacement from the sites < 1.5 x the initial (0.06 dx; measured 0.022),
    after 20 sound crossings of H."""
    s, sim, sc = run("lattice", scheme="KD", kernel="C4O2")
    m = s["metrics"]
    assert s["failed"] is None and m["n_cross"] == pytest.approx(20.0)
    assert not m["paired"] and m["min_pair_dx"] > 0.8, m["min_pair_dx"]
    assert m["disp_rms_dx"] < 0.06, m["disp_rms_dx"]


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
