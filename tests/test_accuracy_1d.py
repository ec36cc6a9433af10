"""Accuracy of the 1D scenes pinned as numbers (Sod, t = 0.2, 0 < x < 1).

The method's setup (h_mode = fixed, H = 0.02): tolerances are the foundation issue's
acceptance bounds; the measured values (CPU, `python tools/sod_table.py`) are KD C4O2
5.9e-3, KD C4O4 4.2e-3, DF C4O4 5.1e-3 and a DF C4O4 contact overshoot of 1.012 (KD
C4O4: about 1.10). The default setup (h_mode = adaptive, n_ngb = 10): the adaptive
issue's bound 2.5e-3 for KD and DF C4O4 (measured 2.22e-3 and 2.29e-3)."""
import pytest

from psph.config import METHOD_SETUP, resolve
from psph.driver import Simulation
from psph.scenes import get_scene


METHOD = METHOD_SETUP  # the method's setup (psph.config)


def run(scene, **sets):
    cls = get_scene(scene)
    cfg = resolve(cls, {}, {"progress": "false", **{k: str(v) for k, v in sets.items()}})
    return Simulation(cls(cfg), cfg).run()


@pytest.mark.parametrize("scheme,kernel,l1_max", [
    ("KD", "C4O2", 7e-3),
    ("KD", "C4O4", 5e-3),
    ("DF", "C4O4", 6e-3),
])
def test_sod_l1_rho(scheme, kernel, l1_max):
    s = run("sod", scheme=scheme, kernel=kernel, **METHOD)
    m = s["metrics"]
    assert s["failed"] is None and abs(s["t"] - 0.2) < 1e-12
    assert m["L1_rho"] <= l1_max, m["L1_rho"]
    # the other fields must be of the same quality (2-4x rho's error in these units)
    assert m["L1_p"] <= 2 * l1_max and m["L1_v"] <= 4 * l1_max
    if (scheme, kernel) == ("DF", "C4O4"):
        assert m["contact_p_overshoot"] <= 1.03
    if (scheme, kernel) == ("KD", "C4O4"):
        # the KD blip at the contact, reported by the method near 10 %
        assert 1.03 < m["contact_p_overshoot"] < 1.2
    if scheme == "KD":  # exact conservation up to the known boundary push
        c = m["conservation"]
        assert abs(c["energy_rel_drift"]) < 1e-3
        assert c["momentum_change"][0] == pytest.approx(c["momentum_change_expected"][0], rel=0.02)


def test_sod_converges_with_resolution():
    """Halving H and the spacing together reduces L1(rho) (KD C4O4)."""
    coarse = run("sod", scheme="KD", kernel="C4O4", n_sph=1000, H=0.04, dt=2e-4, **METHOD)
    fine = run("sod", scheme="KD", kernel="C4O4", **METHOD)
    assert fine["metrics"]["L1_rho"] < 0.75 * coarse["metrics"]["L1_rho"]


@pytest.mark.parametrize("scheme", ["KD", "DF"])
def test_sod_adaptive_default(scheme):
    """The default (adaptive) Sod with C4O4: L1(rho) <= 2.5e-3, the other fields of the
    same quality, conservation as in fixed mode (KD: exact up to the boundary push)."""
    s = run("sod", scheme=scheme, kernel="C4O4")
    assert s["config"]["h_mode"] == "adaptive"
    m = s["metrics"]
    assert s["failed"] is None and abs(s["t"] - 0.2) < 1e-12
    assert m["L1_rho"] <= 2.5e-3, m["L1_rho"]
    # v: measured 1.00e-2 (KD) and 9.3e-3 (DF) with av_kernel = base, 8.7e-3 (KD) with
    # the method's av_kernel = same; 1.25e-2 catches a doubling, not the AV choice
    assert m["L1_p"] <= 5e-3 and m["L1_v"] <= 1.25e-2
    if scheme == "DF":
        assert m["contact_p_overshoot"] <= 1.03
    else:
        c = m["conservation"]
        assert abs(c["energy_rel_drift"]) < 1e-3
        assert c["momentum_change"][0] == pytest.approx(c["momentum_change_expected"][0], rel=0.02)


def test_sod_adaptive_converges_with_resolution():
    """Only n_sph changes (H follows the spacing): doubling it reduces L1(rho)."""
    coarse = run("sod", scheme="KD", kernel="C4O4", n_sph=1000, dt=2e-4)
    fine = run("sod", scheme="KD", kernel="C4O4")
    assert fine["metrics"]["L1_rho"] < 0.75 * coarse["metrics"]["L1_rho"]
