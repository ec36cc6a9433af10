"""The a posteriori per-particle fallback (``mood``, psph/driver.py ``_mood_step``, DESIGN.md
1c): its neighbourhood bounds, that a marked particle takes exactly the base pass (kernel
CkO2, scheme KD), that nothing changes where nothing is marked, and that it turns a run
that fails into one that reaches its end."""
import numpy as np
import pytest

from psph.backends.cpu import build_grid
from psph.config import METHOD_SETUP, resolve
from psph.driver import Simulation, SimulationFailure
from psph.particles import FLUID, ParticleSet
from psph.robust import neighbourhood_scan, outside_bounds
from psph.scenes import get_scene


def make(scene, **sets):
    cls = get_scene(scene)
    cfg = resolve(cls, {}, {"progress": "false", **{k: str(v) for k, v in sets.items()}})
    return Simulation(cls(cfg), cfg)


def test_method_setup_has_mood_off():
    assert METHOD_SETUP["mood"] == "false"
    cfg = resolve(get_scene("sod"), {}, dict(METHOD_SETUP))
    assert cfg.mood is False


def test_local_minmax_matches_brute_force():
    rng = np.random.default_rng(3)
    n = 300
    x = rng.uniform(0, 1, (n, 2))
    H = rng.uniform(0.05, 0.15, n)
    ps = ParticleSet(2, x=x, v=np.zeros((n, 2)), m=np.ones(n), e=rng.uniform(1, 2, n),
                     rho=rng.uniform(0.5, 3, n), H=H)
    g = build_grid(ps.x, ps.n_owned, H.max())
    vmin, vmax, shock, dmin = neighbourhood_scan(ps, g)
    assert shock is None and dmin is None  # not asked for
    r = np.sqrt(((x[:, None, :] - x[None, :, :]) ** 2).sum(-1))
    within = r < H[:, None]
    for f, col in (("rho", 0), ("e", 1)):
        val = getattr(ps, f)
        ref_min = np.where(within, val[None, :], np.inf).min(axis=1)
        ref_max = np.where(within, val[None, :], -np.inf).max(axis=1)
        assert np.array_equal(vmin[:, col], ref_min)
        assert np.array_equal(vmax[:, col], ref_max)
    out = outside_bounds(np.array([[1.0, 1.0], [1.3, 1.0], [0.7, 1.0]]),
                         np.ones((3, 2)), np.ones((3, 2)), 0.2)
    assert out.tolist() == [False, True, True]


@pytest.mark.parametrize("scheme,h_mode", [("KD", "fixed"), ("DF", "fixed"), ("DF", "adaptive")])
def test_marked_particles_take_the_base_pass(scheme, h_mode):
    """With every particle marked, one evaluation of a C4O4 run gives the density and
    right-hand side of a C4O2 KD run on the same state."""
    sets = dict(n_sph=400, dt=4e-4, h_mode=h_mode, mood="true")
    sim = make("sod", kernel="C4O4", scheme=scheme, **sets)
    ref = make("sod", kernel="C4O2", scheme="KD", **sets)
    for _ in range(5):  # a state with structure (both runs step alike: only sim's state counts)
        sim.step(sim.dt_next)
    ps, n = sim.ps, sim.ps.n_owned
    for k in ("x", "v", "e", "H"):
        getattr(ref.ps, k)[:n] = getattr(ps, k)[:n]
    sim._mood_mask = ps.id[:n].copy()
    sim.evaluate(migrate=True)
    sim._mood_mask = sim._mood_cur = None
    ref.evaluate(migrate=True)
    fl = ps.kind[:n] == FLUID
    tol = 0.0 if h_mode == "fixed" else 1e-9
    for k in ("rho", "de"):
        a, b = getattr(ps, k)[:n][fl], getattr(ref.ps, k)[:n][fl]
        assert np.allclose(a, b, rtol=tol, atol=tol * np.abs(b).max()), k
    assert np.allclose(ps.dv[:n][fl], ref.ps.dv[:n][fl], rtol=tol,
                       atol=tol * np.abs(ref.ps.dv[:n]).max())
    # and unmarked, the run's own kernel: the C4O4 density differs
    sim.evaluate(migrate=True)
    assert not np.allclose(ps.rho[:n][fl], ref.ps.rho[:n][fl], rtol=1e-6)


def test_nothing_marked_is_bit_identical():
    """mood on with no criterion that can fire (no bounds, no S_a test, no a priori
    marks) takes the same steps as mood off, to the bit: the hooks do nothing where
    nothing is marked."""
    sets = dict(n_sph=400, dt=4e-4, t_end=0.02)
    a = make("sod", mood="false", **sets)
    b = make("sod", mood="true", mood_tol=0, mood_s=0, mood_shock=0, mood_pair=0, **sets)
    sa, sb = a.run(), b.run()
    assert sb["mood_fraction"] == 0.0 and sa["mood_fraction"] is None
    n = a.ps.n_owned
    for k in ("x", "v", "e", "rho", "dv", "de", "H"):
        assert np.array_equal(getattr(a.ps, k)[:n], getattr(b.ps, k)[:n]), k


def test_sod_default_rarely_falls_back():
    s = make("sod", n_sph=1000, t_end=0.1).run()
    assert s["mood_fraction"] is not None and s["mood_fraction"] < 0.01


def test_mood_rescues_the_strong_shock_c4o6():
    """KD C4O6 on Toro's test 3 with psph's other defaults: the time step collapses at
    t = 0.0035 without the fallback (a particle next to the 1e5 pressure jump expands to
    rho ~ 1e-5 with the sign-changing kernel); with it the run goes on, and the fallback
    is counted."""
    sets = dict(kernel="C4O6", scheme="KD", t_end=0.006)
    with pytest.raises(SimulationFailure, match="time step fell"):
        make("strong_shock", mood="false", **sets).run()
    s = make("strong_shock", mood="true", **sets).run()
    assert s["failed"] is None and s["t"] == pytest.approx(0.006)
    assert 0 < s["mood_fraction"] < 0.05 and s["mood_steps_redone"] > 0
    # the a priori marks are DF's (with KD they took 15 % of the particle-steps here,
    # the whole shocked shell, and made L1(rho) 2.6x worse)
    assert s["mood_marks"]["shock"] == 0 and s["mood_marks"]["pair"] == 0


def test_shock_marks_and_nearest_distance_match_brute_force():
    """The a priori criteria (``_mood_apriori``): a neighbour within H_a approaching
    faster than mach min(c_a, c_b), and the distance to the nearest other particle
    (capped at H_a), against an all-pairs loop."""
    rng = np.random.default_rng(5)
    n = 300
    x = rng.uniform(0, 1, (n, 2))
    H = rng.uniform(0.05, 0.15, n)
    v = rng.normal(0, 1, (n, 2))
    c = rng.uniform(0.5, 2, n)
    ps = ParticleSet(2, x=x, v=v, m=np.ones(n), e=np.ones(n), rho=np.ones(n), c=c, H=H)
    g = build_grid(ps.x, ps.n_owned, H.max())
    d = x[:, None, :] - x[None, :, :]
    r = np.sqrt((d ** 2).sum(-1))
    vr = ((v[:, None, :] - v[None, :, :]) * d).sum(-1)
    within = (r < H[:, None]) & (r > 0)
    cm = np.minimum(c[:, None], c[None, :])
    for mach in (0.5, 1.0, 2.0):
        ref = (within & (vr < 0) & (-vr > mach * cm * r)).any(axis=1)
        vmin, vmax, shock, dmin = neighbourhood_scan(ps, g, True, mach, nearest=True)
        assert np.array_equal(shock, ref)
        assert 0 < ref.sum() < n  # both outcomes occur
        # the one walk gives the bounds too (rho and e constant here: 1)
        assert np.array_equal(vmin, np.ones((n, 2))) and np.array_equal(vmax, vmin)
    ref = np.minimum(np.where(r > 0, r, np.inf).min(axis=1), H)
    assert np.allclose(dmin, ref, rtol=1e-14, atol=0)
    assert np.array_equal(neighbourhood_scan(ps, g, False, 0.0, nearest=True)[3], dmin)


@pytest.mark.parametrize("scene,scheme,sets", [
    ("sod", "KD", {"n_sph": "200", "t_end": "0.03"}),
    ("sod", "DF", {"n_sph": "200", "t_end": "0.03"}),
    # converging at t = 0: a priori marks of the initial state, whose re-evaluation
    # before step 1 changes the state the first bounds were taken on
    ("noh", "DF", {"n_sph": "200", "t_end": "0.03"})])
def test_bounds_from_the_last_walk_are_the_step_start_bounds(scene, scheme, sets):
    """The local bounds a step reads come from the walk at the end of the step before
    (``_mood_apriori``): through a whole run with snapshots, retries allowed, they equal
    bounds computed afresh on the state and grid the step starts from."""
    hits = []

    class Checked(Simulation):
        def _mood_bounds(self):
            at, cached = self._mood_bounds_next
            got = super()._mood_bounds()
            if at == self.step_no and cached is not None and got is cached:
                fresh = neighbourhood_scan(self.ps, self.backend.grid)
                assert np.array_equal(got[0], self.ps.id[:self.ps.n_owned])
                assert np.array_equal(got[1], fresh[0]) and np.array_equal(got[2], fresh[1])
                hits.append(self.step_no)
            return got

    cls = get_scene(scene)
    cfg = resolve(cls, {}, {"progress": "false", "snap_dt": "0.01", "scheme": scheme, **sets})
    s = Checked(cls(cfg), cfg).run()
    assert s["failed"] is None
    assert len(hits) >= s["steps"] - 1  # every step but possibly the first


@pytest.mark.parametrize("rho_from", ["run", "base"])
def test_apriori_marks_take_the_base_force(rho_from):
    """A particle marked a priori (``_mood_mask`` without ``_mood_dens``) takes the base
    pass's force (KD, C4O2) on its density: with mood_apriori_rho = run the run's C4O4
    density, with base the base pass's (as a particle marked by the check)."""
    sim = make("sod", kernel="C4O4", scheme="DF", n_sph=400, dt=4e-4, h_mode="fixed",
               mood_apriori_rho=rho_from)
    for _ in range(5):
        sim.step(sim.dt_next)
    ps, n = sim.ps, sim.ps.n_owned
    fl = ps.kind[:n] == FLUID
    sim.evaluate(migrate=True)
    rho_ho, dv_ho = ps.rho[:n].copy(), ps.dv[:n].copy()
    sim._mood_mask, sim._mood_dens = ps.id[:n].copy(), np.zeros(0, np.int64)
    sim.evaluate(migrate=True)
    sim._mood_mask = sim._mood_cur = sim._mood_dens = None
    rho_mood = ps.rho[:n].copy()
    dv, de = ps.dv[:n].copy(), ps.de[:n].copy()
    sim.base_backend.density(ps)  # the base pass on the same state and grid
    rho_base = ps.rho[:n].copy()
    assert not np.allclose(rho_base[fl], rho_ho[fl], rtol=1e-6, atol=0)
    assert np.array_equal(rho_mood, rho_ho if rho_from == "run" else rho_base)
    ps.rho[:n] = rho_mood
    sim.backend.eos(ps)
    sim.base_backend.rhs(ps)
    assert np.array_equal(dv[fl], ps.dv[:n][fl]) and np.array_equal(de[fl], ps.de[:n][fl])
    assert not np.allclose(dv[fl], dv_ho[fl], rtol=1e-6, atol=0)


def test_shu_osher_sharp_jump_df_c4o4_runs_without_redos():
    """DF C4O4 at Shu-Osher's sharp Mach-3 jump: without the fallback the particle at the
    jump heats, is pushed through the light gas and the run stops (e < 0) at t = 0.015;
    with psph's defaults the shock (supersonic convergence) and the crossing particles
    take the base pass a priori, no step is redone."""
    sets = dict(scheme="DF", kernel="C4O4", jump_width=0, t_end=0.03)
    with pytest.raises(SimulationFailure):
        make("shu_osher", mood="false", max_retries=0, **sets).run()
    s = make("shu_osher", **sets).run()
    assert s["failed"] is None and s["t"] == pytest.approx(0.03)
    assert s["mood_steps_redone"] == 0 and 0 < s["mood_fraction"] < 0.02
    assert s["mood_marks"]["shock"] > 0


def test_noh_df_c4o2_reaches_the_end():
    """Planar Noh, DF C4O2: without the a priori marks the gas at the wall pairs up
    (four particles at x0 exactly, others crossing: DF's force, a difference of p,
    does not separate them) and the step collapses at t = 0.37; with them it runs to
    t = 0.6 within the suite's bound."""
    sets = dict(scheme="DF", kernel="C4O2")
    with pytest.raises(SimulationFailure, match="time step fell"):
        make("noh", mood_shock=0, mood_pair=0, **sets).run()
    s = make("noh", **sets).run()
    assert s["failed"] is None and s["metrics"]["L1_rho"] < 0.25
    assert s["mood_marks"]["pair"] > 0


def test_double_rarefaction_df_keeps_the_near_vacuum():
    """Toro's 123 problem, DF C4O4: with the fixed H the innermost particles lose
    their neighbours and coast on (a gap of more than 4 exact spacings); the scene's
    default h_mode = adaptive keeps them (DF's near-vacuum gap below 2 spacings)."""
    s = make("double_rarefaction", scheme="DF", kernel="C4O4", h_mode="fixed").run()
    assert s["metrics"]["gap_rel"] > 4
    s = make("double_rarefaction", scheme="DF", kernel="C4O4").run()
    assert s["failed"] is None and s["metrics"]["gap_rel"] < 2


def test_most_particles_thin_is_said_once():
    """3D C4O4 with 80 neighbours: m_a W_aa is ~0.7 rho_a, so the S_a test marks most
    particles and the run is in effect a C4O2 KD run: one log line says so and names
    n_ngb; with enough neighbours (120) nothing is marked and nothing is said."""
    for ngb, expect in ((80, True), (120, False)):
        cls = get_scene("sphere")
        cfg = resolve(cls, {}, {"progress": "false", "n_particles": "3000", "n_ngb": str(ngb),
                                "scheme": "KD", "kernel": "C4O4", "t_end": "0.006"})
        lines = []
        sim = Simulation(cls(cfg), cfg, log=lines.append)
        sim.run()
        said = [m for m in lines if "mostly a C4O2 KD run" in m]
        assert len(said) == (1 if expect else 0), lines
        if expect:
            assert "raise n_ngb (from 80 to about" in said[0]
            assert sim.mood_count > 0.5 * sim.mood_evals
        else:
            assert sim.mood_count == 0


def test_pair_marks_spacing_of_the_densest_neighbour():
    """Sod DF: at the start the dense side of the density jump has a smoothed rho_a
    between the two sides, so its own spacing (m_a / rho_a) is too wide and a regular
    neighbour reads as a close pair (mood_pair_rho = own); the spacing of the densest
    gas within the support (max) marks none."""
    sets = dict(scheme="DF", t_end=0.003)
    assert make("sod", mood_pair_rho="own", **sets).run()["mood_marks"]["pair"] > 0
    assert make("sod", mood_pair_rho="max", **sets).run()["mood_marks"]["pair"] == 0


def test_noh_df_pair_marks_grown():
    """Planar Noh, DF C6O4: with the close-pair marks alone (mood_pair_grow = 0) the
    hot particles at the wall, DF, push their cold neighbours into pairs (no
    repulsion at equal p), the wall overheats and L1(rho) is about 0.47; with the pair
    marks grown by a support the wall takes the KD form as a whole (about 0.20, as KD
    C6O2) and momentum is kept to rounding."""
    sets = dict(scheme="DF", kernel="C6O4")
    s0 = make("noh", mood_pair_grow=0, mood_pair_rho="own", **sets).run()
    s1 = make("noh", **sets).run()
    assert s0["metrics"]["L1_rho"] > 0.3
    assert s1["failed"] is None and s1["metrics"]["L1_rho"] < 0.22
    assert abs(s1["metrics"]["conservation"]["momentum_change"][0]) < 1e-10
