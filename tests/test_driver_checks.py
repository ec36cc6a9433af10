"""The driver's state checks, each on a hand-made state that the old checks let through:
a small positive S_a (DF would divide its sums by rounding noise), an e <= 0 left by the
corrector (the evaluation checks the predicted state only), a retried step and the
energy step limit."""
import numpy as np
import pytest

from psph.config import resolve
from psph.driver import S_MIN_REL, Simulation, SimulationFailure
from psph.scenes import get_scene


def sod(**sets):
    cls = get_scene("sod")
    cfg = resolve(cls, {}, {"progress": "false", "n_sph": "400", "dt": "4e-4",
                            **{k: str(v) for k, v in sets.items()}})
    return Simulation(cls(cfg), cfg)


def test_small_positive_S_is_refused():
    sim = sod(scheme="DF")
    n = sim.ps.n_owned
    i = int(np.flatnonzero(sim.ps.kind[:n] == 0)[0])
    S = sim.ps.rho[:n] * 0.5
    S[i] = 1e-3 * S_MIN_REL * sim.ps.rho[i]   # positive, but at rounding level of rho
    fb = np.zeros(n, np.uint8)
    with pytest.raises(SimulationFailure, match="S_a = "):
        sim._check_rhs({"vsig": np.ones(n), "S": S, "fallback": fb})
    S[i] = 0.0  # exactly 0: an isolated particle, no DF force: allowed
    sim._check_rhs({"vsig": np.ones(n), "S": S, "fallback": fb})
    S[i] = -1.0  # negative but in the KD fallback form (no division by S_a): allowed
    fb[i] = 1
    sim._check_rhs({"vsig": np.ones(n), "S": S, "fallback": fb})


def test_kept_state_is_checked():
    sim = sod(scheme="KD")
    n = sim.ps.n_owned
    i = int(np.flatnonzero(sim.ps.kind[:n] == 0)[0])
    sim.ps.e[i] = -1e-3
    with pytest.raises(SimulationFailure, match="after the step's corrector"):
        sim._check_kept()


def test_step_retry_restores_and_halves(monkeypatch):
    """A step that fails once is redone from the saved state with dt / 4 and logged."""
    sim = sod(scheme="KD", t_end=0.004)
    real = Simulation.step
    calls = []

    def flaky(self, dt):
        calls.append(dt)
        if len(calls) == 2:
            real(self, dt)  # advance, then report a bad state: the retry must undo it
            raise SimulationFailure("step 2: made up")
        real(self, dt)

    monkeypatch.setattr(Simulation, "step", flaky)
    s = sim.run()
    assert s["failed"] is None and len(s["retries"]) == 1
    assert calls[2] == pytest.approx(calls[1] / 4)
    assert s["t"] == pytest.approx(0.004)


def test_energy_step_limit():
    """dt <= c_e e / |de/dt| where e falls: a particle made to cool fast shortens dt."""
    sim = sod(scheme="KD")
    n = sim.ps.n_owned
    i = int(np.flatnonzero(sim.ps.kind[:n] == 0)[0])
    sim.ps.de[:n] = 0.0
    sim.ps.de[i] = -sim.ps.e[i] / 1e-5   # e would vanish in 1e-5
    dt = sim._dt({"vsig": np.ones(n)})
    assert dt == pytest.approx(sim.cfg.c_e * 1e-5)
