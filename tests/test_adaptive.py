"""Adaptive support radii (h_mode = adaptive): the closure, the grad-h KD force, gather
DF, and whole runs. Each equation test would catch a sign or factor error in its term:

- the closure: sigma sum_b m_b w~(r/H_a) = m_a eta^d (numpy reference kernel), a
  lattice gets H_a = eta dx;
- the grad-h force is the exact gradient of the thermal energy when the gas is
  adiabatic (no AV/AC): m_a dv_a/dt = -dU/dx_a with U = sum_b m_b e_b(rho_b) and every
  rho_b recomputed through the closure, checked by central differences; a wrong zeta
  (sign, factor, or the base kernel's gradient left out) misses this by O(zeta);
- momentum and energy conserved to rounding on a random cloud with AV and AC;
- DF exact for linear fields on a lattice whatever the (irregular) H_a;
- runs: Sod, rank independence is in test_mpi.py, restart bit-identical.
"""
import numpy as np
import pytest

from psph.backends.cpu import CPUBackend, eta_d
from psph.config import ConfigError, resolve
from psph.driver import Simulation
from psph.kernels import get_kernel
from psph.parallel.comm import SerialComm
from psph.parallel.domain import Domain
from psph.particles import ParticleSet
from psph.scenes import get_scene

from helpers import lattice, make_cfg


def adaptive_cfg(**over):
    values = dict(h_mode="adaptive", n_ngb=over.pop("n_ngb", 12.0), h_tol=1e-12,
                  h_iter_max=60, h_grow=1.25)
    values.update(over)
    return make_cfg(**values)


def evaluate(ps, cfg, density=True, width=None):
    """Halos, neighbours, (closure + density), eos, rhs on an open or periodic set."""
    dim = ps.dim
    b = CPUBackend(get_kernel(cfg.kernel, dim), cfg)
    dom = Domain(SerialComm(), dim, np.full(dim, -np.inf), np.full(dim, np.inf),
                 (False,) * dim, cfg.H)
    fixed_width = width is not None
    width = width or 1.25 * float(ps.H.max())
    st = None
    while True:  # as the driver does: widen the search until every closure has its root
        dom.exchange_halos(ps, width)
        b.neighbours(ps, width)
        if not density:
            break
        st = b.density(ps)
        if fixed_width or not (st["status"] == 1).any():
            break
        width *= 2.0
        ps.drop_halos()
    if density:
        assert (st["status"] == 0).all(), st
    b.eos(ps)
    dom.update_halos(ps, ("rho", "p", "c", "H", "zeta"))
    return b.rhs(ps), st


def cloud(dim, n_side, seed, jitter=0.3):
    x = lattice(dim, n_side, 1.0 / n_side, jitter=jitter, seed=seed)
    rng = np.random.default_rng(seed)
    m = rng.uniform(0.8, 1.2, len(x)) / len(x)
    return x, m, rng


@pytest.mark.parametrize("dim,n_side,n_ngb", [(1, 60, 9.0), (2, 16, 30.0), (3, 9, 80.0)])
@pytest.mark.parametrize("kernel", ["C4O2", "C4O4", "C6O6"])
def test_closure_holds(dim, n_side, n_ngb, kernel):
    x, m, _ = cloud(dim, n_side, seed=dim)
    cfg = adaptive_cfg(kernel=kernel, n_ngb=n_ngb)
    ps = ParticleSet(dim, x=x, m=m, e=np.ones(len(x)), H=np.full(len(x), 0.5 / n_side))
    evaluate(ps, cfg)
    n = len(x)
    H = ps.H[:n]
    base = get_kernel(kernel[:3] + "2", dim)
    high = get_kernel(kernel, dim)
    rho_b, rho_h = np.empty(n), np.empty(n)
    for i in range(n):
        r = np.sqrt(((x - x[i]) ** 2).sum(axis=1))
        rho_b[i] = (m * base.w(r, H[i])).sum()
        rho_h[i] = (m * high.w(r, H[i])).sum()
    # the closure rho~(H_a) H_a^d = m_a eta^d, to the iteration tolerance
    np.testing.assert_allclose(rho_b * H ** dim, m * eta_d(cfg, dim), rtol=1e-9)
    # the density is the run's kernel at H_a
    np.testing.assert_allclose(ps.rho[:n], rho_h, rtol=1e-12)


@pytest.mark.parametrize("dim,n_side", [(1, 80), (3, 16)])
def test_lattice_gets_eta_spacings(dim, n_side):
    """On a uniform lattice H_a = eta dx up to the discreteness of the neighbour sum;
    deep particles all get the same H_a."""
    dx = 1.0 / n_side
    x = lattice(dim, n_side, dx)
    n_ngb = {1: 10.0, 3: 100.0}[dim]
    cfg = adaptive_cfg(kernel="C4O4", n_ngb=n_ngb)
    ps = ParticleSet(dim, x=x, m=np.full(len(x), dx ** dim), e=np.ones(len(x)),
                     H=np.full(len(x), dx))
    evaluate(ps, cfg)
    eta = eta_d(cfg, dim) ** (1.0 / dim)
    c = x.mean(axis=0)
    deep = np.all(np.abs(x - c) < 0.5 - 1.1 * eta * dx, axis=1)
    H = ps.H[: len(x)][deep]
    assert deep.sum() > 0
    assert np.ptp(H) < 1e-9 * H.mean()
    assert abs(H.mean() / (eta * dx) - 1) < 0.05


def adiabatic_energy(x, m, cfg, K, gamma, H0):
    """U = sum m_b e_b(rho_b), e = K rho^(gamma-1) / (gamma-1), rho from the closure."""
    dim = x.shape[1]
    ps = ParticleSet(dim, x=x.copy(), m=m, e=np.ones(len(x)), H=H0.copy())
    evaluate(ps, cfg)
    rho = ps.rho[: len(x)]
    return (m * K * rho ** (gamma - 1) / (gamma - 1)).sum(), ps


@pytest.mark.parametrize("dim,n_side,n_ngb", [(1, 40, 8.0), (2, 12, 25.0)])
@pytest.mark.parametrize("kernel", ["C2O2", "C4O4", "C6O6"])
def test_grad_h_force_is_energy_gradient(dim, n_side, n_ngb, kernel):
    x, m, rng = cloud(dim, n_side, seed=7 + dim)
    gamma, K = 1.4, 1.3
    cfg = adaptive_cfg(kernel=kernel, scheme="KD", n_ngb=n_ngb, av=False, ac=False, gamma=gamma)
    H0 = np.full(len(x), 0.6 / n_side)
    U0, ps = adiabatic_energy(x, m, cfg, K, gamma, H0)
    n = len(x)
    rho = ps.rho[:n].copy()
    H1 = ps.H[:n].copy()
    ps2 = ParticleSet(dim, x=x, m=m, rho=rho, H=H1, zeta=ps.zeta[:n].copy(),
                      e=K * rho ** (gamma - 1) / (gamma - 1))
    evaluate(ps2, cfg, density=False, width=2.0 * H1.max())
    force = m[:, None] * ps2.dv[:n]
    # central differences of U for a few particles, each coordinate
    delta = 1e-6 / n_side
    picks = rng.choice(n, 6, replace=False)
    for a in picks:
        for k in range(dim):
            xp, xm = x.copy(), x.copy()
            xp[a, k] += delta
            xm[a, k] -= delta
            Up, _ = adiabatic_energy(xp, m, cfg, K, gamma, H1)
            Um, _ = adiabatic_energy(xm, m, cfg, K, gamma, H1)
            want = -(Up - Um) / (2 * delta)
            assert force[a, k] == pytest.approx(want, rel=2e-5, abs=2e-6 * np.abs(force).max())


@pytest.mark.parametrize("dim", [1, 3])
@pytest.mark.parametrize("kernel,av_kernel", [("C4O2", "same"), ("C6O4", "same"),
                                              ("C4O4", "base")])
def test_kd_conserves_momentum_and_energy(dim, kernel, av_kernel):
    n_side = {1: 50, 3: 8}[dim]
    x, m, rng = cloud(dim, n_side, seed=3)
    v = rng.normal(size=x.shape)
    e = rng.uniform(1.0, 2.0, len(x))
    cfg = adaptive_cfg(kernel=kernel, scheme="KD", n_ngb={1: 10.0, 3: 90.0}[dim],
                       av_kernel=av_kernel, alpha=1.0, alpha_tc=0.5, gamma=1.4)
    ps = ParticleSet(dim, x=x, v=v, m=m, e=e, H=np.full(len(x), 0.5 / n_side))
    evaluate(ps, cfg)
    n = len(x)
    H = ps.H[:n]
    assert np.ptp(H) > 0.05 * H.mean()  # really irregular support radii
    mom = (m[:, None] * ps.dv[:n]).sum(axis=0)
    scale = (m[:, None] * np.abs(ps.dv[:n])).sum(axis=0)
    np.testing.assert_array_less(np.abs(mom), 1e-13 * scale)
    dE = (m * ((v * ps.dv[:n]).sum(axis=1) + ps.de[:n])).sum()
    Escale = (m * (np.abs(v * ps.dv[:n]).sum(axis=1) + np.abs(ps.de[:n]))).sum()
    assert abs(dE) < 1e-13 * Escale


def linear_case(dim, n, h_over_dx, irregular):
    dx = 0.1
    x = lattice(dim, n, dx)
    c = x.mean(axis=0)
    rng = np.random.default_rng(dim)
    H = h_over_dx * dx * (rng.uniform(0.8, 1.2, len(x)) if irregular else np.full(len(x), 1.1))
    deep = np.all(np.abs(x - c) < (n * dx / 2 - 2.5 * H.max() - 1e-9), axis=1)
    assert deep.sum() > 0
    g = rng.normal(size=dim)
    A = rng.normal(size=(dim, dim))
    return x, c, H, deep, g, A, 5.0 + (x - c) @ g, (x - c) @ A.T, dx


def check_linear(ps, x, deep, g, A, p, rho):
    want_dv = -g / rho[deep, None]
    np.testing.assert_allclose(ps.dv[: len(x)][deep], want_dv, rtol=0,
                               atol=1e-11 * np.abs(want_dv).max())
    want_de = -(p[deep] / rho[deep]) * np.trace(A)
    np.testing.assert_allclose(ps.de[: len(x)][deep], want_de, rtol=0,
                               atol=1e-11 * np.abs(want_de).max())


LINEAR = [(1, 81, 6.0), (2, 25, 3.0), (3, 19, 2.6)]
#: the DF operator itself, without the per-particle KD fallback (with the O6 kernels at
#: 2.6-3 spacings S_a / rho_a is below df_kd_s = 0.1 on these lattices)
PURE_DF = {"df_kd_jump": 0.0, "df_kd_s": 0.0}


@pytest.mark.parametrize("dim,n,h_over_dx", LINEAR)
@pytest.mark.parametrize("kernel", ["C2O2", "C4O4", "C6O6"])
@pytest.mark.parametrize("eps_df", [0.0, 0.05])
def test_df_exact_for_linear_fields_irregular_H(dim, n, h_over_dx, kernel, eps_df):
    """Gather form on a lattice with random H_a (+-20 %) and a uniform density: each
    particle's sums use only its own H_a, so the lattice symmetry around it makes the
    estimate exact. With irregular H_a the summation density itself varies (lattice-sum
    error), so the density is given uniform and S_a is the consistent moment sum
    (df_norm = moment)."""
    x, c, H, deep, g, A, p, v, dx = linear_case(dim, n, h_over_dx, irregular=True)
    rho = np.full(len(x), 1.3)
    cfg = adaptive_cfg(kernel=kernel, scheme="DF", av=False, ac=False, gamma=1.4,
                       df_norm="moment", eps_df=eps_df, **PURE_DF)
    ps = ParticleSet(dim, x=x, v=v, m=rho * dx ** dim, rho=rho, e=p / (0.4 * rho), H=H)
    evaluate(ps, cfg, density=False, width=H.max() * 1.01)
    check_linear(ps, x, deep, g, A, p, rho)


@pytest.mark.parametrize("dim,n,h_over_dx", LINEAR)
@pytest.mark.parametrize("kernel", ["C2O2", "C4O4", "C6O6"])
def test_df_S_form_uses_own_H(dim, n, h_over_dx, kernel):
    """S_a = rho_a - m_a W_aa(H_a) with the summation density at H_a = 1.1 x cfg.H:
    exact, so the sums and S_a use H_a, not cfg.H."""
    x, c, H, deep, g, A, p, v, dx = linear_case(dim, n, h_over_dx, irregular=False)
    kern = get_kernel(kernel, dim)
    m = np.full(len(x), 1.3 * dx ** dim)
    rho = np.array([(m * kern.w(np.sqrt(((x - xi) ** 2).sum(axis=1)), Hi)).sum()
                    for xi, Hi in zip(x, H)])
    cfg = adaptive_cfg(kernel=kernel, scheme="DF", av=False, ac=False, gamma=1.4,
                       H=h_over_dx * dx, **PURE_DF)
    ps = ParticleSet(dim, x=x, v=v, m=m, rho=rho, e=p / (0.4 * rho), H=H)
    evaluate(ps, cfg, density=False, width=H.max() * 1.01)
    check_linear(ps, x, deep, g, A, p, rho)


@pytest.mark.parametrize("scheme", ["KD", "DF"])
def test_uniform_state_stays_still(scheme):
    """A periodic uniform lattice: every H_a equal, no force, no heating."""
    dim, n_side = 2, 20
    dx = 1.0 / n_side
    x = lattice(dim, n_side, dx)
    cfg = adaptive_cfg(kernel="C4O4", scheme=scheme, n_ngb=30.0, gamma=1.4)
    ps = ParticleSet(dim, x=x, m=np.full(len(x), dx ** 2), e=np.full(len(x), 2.0),
                     H=np.full(len(x), 2 * dx))
    b = CPUBackend(get_kernel(cfg.kernel, dim), cfg)
    dom = Domain(SerialComm(), dim, np.zeros(2), np.ones(2), (True, True), cfg.H)
    dom.exchange_halos(ps, 0.45)
    b.neighbours(ps, 0.45)
    b.density(ps)
    b.eos(ps)
    dom.update_halos(ps, ("rho", "p", "c", "H", "zeta"))
    b.rhs(ps)
    n = len(x)
    assert np.ptp(ps.H[:n]) < 1e-12
    assert np.abs(ps.dv[:n]).max() < 1e-10 and np.abs(ps.de[:n]).max() < 1e-10


def run(scene, **sets):
    cls = get_scene(scene)
    cfg = resolve(cls, {}, {"progress": "false", **{k: str(v) for k, v in sets.items()}})
    return Simulation(cls(cfg), cfg)


def test_sod_default_is_adaptive_and_follows_resolution():
    """Changing only n_sph keeps n_ngb neighbours (H follows the spacing) and runs."""
    sim = run("sod", n_sph=1000, t_end=0.01, dt=2e-4)
    assert sim.cfg.h_mode == "adaptive"
    s = sim.run()
    assert s["failed"] is None
    fl = sim.ps.kind[: sim.ps.n_owned] == 0
    H = sim.ps.H[: sim.ps.n_owned][fl]
    x = sim.ps.x[: sim.ps.n_owned, 0][fl]
    m = 1.0 / 1000
    eta = sim.cfg.n_ngb / 2
    left, right = H[x < 0.3], H[(x > 0.7)]
    assert left.mean() == pytest.approx(eta * m / 1.0, rel=0.05)
    assert right.mean() == pytest.approx(eta * m / 0.125, rel=0.05)


def test_closure_failure_names_the_particle():
    """A particle far from all others cannot reach n_ngb neighbours: one clear error."""
    x = np.concatenate([np.linspace(0, 1, 50), [40.0]])[:, None]
    cfg = adaptive_cfg(kernel="C4O2", n_ngb=8.0)
    ps = ParticleSet(1, x=x, m=np.full(51, 0.02), e=np.ones(51), H=np.full(51, 0.1))
    b = CPUBackend(get_kernel("C4O2", 1), cfg)
    b.neighbours(ps, 0.2)
    st = b.density(ps)
    assert st["status"][50] == 1 and (st["status"][:50] == 0).all()


def test_n_ngb_below_the_self_term_is_refused():
    with pytest.raises(ConfigError, match="n_ngb=2.0"):
        resolve(get_scene("sod"), {}, {"n_ngb": "2"})


def test_restart_bit_identical(tmp_path):
    from psph.io.parallel import load_for_restart  # noqa: F401  (io available)
    full = run("sod", t_end=0.004, kernel="C4O4", scheme="KD")
    full.outdir = tmp_path / "full"
    full.outdir.mkdir()
    full.run()
    half = run("sod", t_end=0.002, kernel="C4O4", scheme="KD")
    half.outdir = tmp_path / "half"
    half.outdir.mkdir()
    half.run()
    snap = sorted((tmp_path / "half").glob("snap_*.h5"))[-1]
    cls = get_scene("sod")
    cfg = resolve(cls, {}, {"progress": "false", "t_end": "0.004", "kernel": "C4O4",
                            "scheme": "KD"})
    cont = Simulation(cls(cfg), cfg, restart=snap)
    cont.run()
    a, b = full.ps, cont.ps
    oa, ob = np.argsort(a.id[: a.n_owned]), np.argsort(b.id[: b.n_owned])
    for k in ("x", "v", "e", "rho", "H"):
        assert np.array_equal(getattr(a, k)[: a.n_owned][oa], getattr(b, k)[: b.n_owned][ob]), k


def test_particle_alone_in_vacuum_is_capped_not_fatal():
    """A particle 1e3 R0 from the ball cannot reach n_ngb neighbours: its H_a stops at
    h_cap x the mean H_a, the run goes on and counts it (h_capped); with h_cap = 0 the
    run stops with a message naming the particle."""
    from psph.driver import SimulationFailure
    from psph.scenes.sphere import Sphere

    class FarSphere(Sphere):
        def initial_particles(self):
            ps = super().initial_particles()
            n = ps.n + 1
            return ParticleSet(3, x=np.concatenate([ps.x, np.full((1, 3), 1e3)]),
                               m=np.append(ps.m, ps.m[0]), e=np.append(ps.e, 1e-3),
                               rho=np.append(ps.rho, 1.0), id=np.arange(n))

    sets = {"n_particles": "2000", "t_end": "0.02", "kernel": "C4O2", "scheme": "KD",
            "progress": "false", "n_ngb": "60"}
    cfg = resolve(Sphere, {}, sets)
    s = Simulation(FarSphere(cfg), cfg).run()
    assert s["failed"] is None and s["h_capped"] > 0
    cfg0 = resolve(Sphere, {}, {**sets, "h_cap": "0"})
    with pytest.raises(SimulationFailure, match="fewer than n_ngb = 60 neighbours"):
        Simulation(FarSphere(cfg0), cfg0).run()


@pytest.mark.parametrize("h_mode", ["fixed", "adaptive"])
def test_df_fallback_is_the_kd_force_at_a_jump(h_mode):
    """1D lattice with a pressure jump of 100: DF particles whose neighbourhood spans it
    take the KD form (their dv equals KD's pressure force with the same mean kernel
    gradient), the others keep DF's; far from the jump nothing falls back."""
    dx, n = 0.01, 200
    x = lattice(1, n, dx)
    p = np.where(x[:, 0] < 1.0, 100.0, 1.0)
    rho = np.ones(n)
    over = dict(kernel="C4O2", av=False, ac=False, gamma=1.4, H=0.05, df_kd_jump=20.0,
                df_kd_s=0.0, h_mode=h_mode)
    out = {}
    for scheme in ("DF", "KD"):
        cfg = adaptive_cfg(scheme=scheme, **over)
        ps = ParticleSet(1, x=x, m=rho * dx, rho=rho, e=p / (0.4 * rho), H=np.full(n, 0.05))
        diag, _ = evaluate(ps, cfg, density=False, width=0.0501)
        out[scheme] = (ps.dv[:n, 0].copy(), diag)
    fb = out["DF"][1]["fallback"].astype(bool)
    near = np.abs(x[:, 0] - 1.0) < 0.05
    assert fb[near].all() and not fb[np.abs(x[:, 0] - 1.0) > 0.06].any()
    kd = out["KD"][0][fb]
    np.testing.assert_allclose(out["DF"][0][fb], kd, rtol=1e-12, atol=1e-12 * np.abs(kd).max())


def test_h_prediction_lets_the_first_pass_accept():
    """The expanding sphere with steps small enough for the first-order prediction H_a
    (1 + dt hdot) to fall within h_tol: the closure's mean iterations per particle fall
    from about 2 (start from the last H_a) to about 1; the physics is the same within
    the closure's tolerance. Measured: 1.557 where the closure accepted h (its H_a off
    the root by up to h_tol, so the secant's prediction was too), below 1.1 with h + s."""
    out = {}
    for predict in (True, False):
        sim = run("sphere", n_particles=4000, n_ngb=60, t_end=0.02, cfl=0.03, scheme="KD",
                  h_predict=str(predict).lower())
        sim.run()
        out[predict] = sim
    its = {k: s.h_iters[0] / s.h_iters[1] for k, s in out.items()}
    assert its[True] < 1.1 and its[False] > 1.5, its
    a, b = out[True].ps, out[False].ps
    assert out[True].step_no == out[False].step_no
    rel = np.abs(a.H[: a.n_owned] / b.H[: b.n_owned] - 1).max()
    assert rel < 1e-4, rel
    assert np.abs(b.hdot).max() == 0.0  # (without the prediction no rate is kept)


@pytest.mark.parametrize("integrator", ["leapfrog", "rk2"])
def test_h_rate_follows_the_homologous_expansion(integrator):
    """hdot (the secant of ln H_a between evaluations, psph.driver.Simulation._h_rate)
    in the sphere's interior, where rho = rho0 (R0/R)^3 is uniform and so H_a ~ R(t):
    d ln H_a / dt = Rdot / R of the exact solution at the secant's midpoint t - dt/2
    (measured within 2.2 % (leapfrog) and 0.6 % (rk2) with these 10 steps of dt =
    0.015, over which Rdot / R itself changes by 5 %). A sign or a factor of 2 in tau
    (rk2's second evaluation counted as an interval) fails; H_a's noise of size h_tol
    (h accepted in place of h + s) fails the test above."""
    sim = run("sphere", n_particles=4000, n_ngb=60, t_end=0.15, scheme="KD",
              integrator=integrator)
    dts = []
    step = sim.step
    sim.step = lambda dt: (dts.append(dt), step(dt))[1]
    sim.run()
    ps, n = sim.ps, sim.ps.n_owned
    tm = sim.t - 0.5 * dts[-1]
    R = float(sim.scene.exact.R(sim.t))
    want = float(sim.scene.exact.Rdot(tm) / sim.scene.exact.R(tm))
    inner = np.linalg.norm(ps.x[:n], axis=1) < 0.5 * R
    got = ps.hdot[:n][inner]
    assert inner.sum() > 200 and want > 0.1, (inner.sum(), want)
    assert abs(got.mean() / want - 1) < 0.04, (got.mean(), want)
    assert np.abs(got / want - 1).max() < 0.06, (got.min(), got.max(), want)


def test_widenings_are_counted():
    """A closure whose root lies beyond h_grow x its start doubles the search radius
    and repeats the evaluation (summary h_widenings): the sphere's first steps with
    h_grow = 1.0001 (every H_a that grows more than 1e-4 in a step) widen, the same
    run at h_grow 1.1 only at its set-up (from the scene's first guess of H_a), and
    both give the same H_a within the closure's tolerance."""
    out = {}
    for g in (1.0001, 1.1):
        sim = run("sphere", n_particles=2000, n_ngb=60, t_end=0.02, scheme="KD", h_grow=g)
        out[g] = (sim.run(), sim.ps)
    w = {g: o[0]["h_widenings"] for g, o in out.items()}
    assert w[1.0001] > w[1.1] and w[1.1] <= 1, w
    a, b = out[1.0001][1], out[1.1][1]
    assert np.abs(a.H[: a.n_owned] / b.H[: b.n_owned] - 1).max() < 1e-4


def test_a_failed_evaluation_leaves_a_rate_in_hdot(tmp_path):
    """During an evaluation ps.hdot holds the H_a before the prediction; a failure there
    (here injected into the rhs of the third step, max_retries 0) leaves hdot = 0 (no
    rate known) in snap_failed.h5, not those H_a, so a restart from it predicts
    nothing wrong."""
    from psph.driver import SimulationFailure
    from psph.io.snapshot import read_snapshot
    cls = get_scene("sphere")
    cfg = resolve(cls, {}, {"progress": "false", "n_particles": "2000", "n_ngb": "60",
                            "t_end": "0.05", "scheme": "KD", "max_retries": "0"})
    sim = Simulation(cls(cfg), cfg, outdir=tmp_path)
    calls, rhs = [], sim.backend.rhs

    def failing(ps):
        calls.append(sim.step_no)
        if sim.step_no == 2:  # (the step's evaluation: its closure started predicted)
            n = ps.n_owned
            np.testing.assert_allclose(ps.hdot[:n], ps.H[:n], rtol=0.05)
            raise SimulationFailure("injected")
        return rhs(ps)

    sim.backend.rhs = failing
    with pytest.raises(SimulationFailure, match="injected"):
        sim.run()
    snap = read_snapshot(tmp_path / "snap_failed.h5")
    assert (snap["hdot"] == 0.0).all() and snap["H"].min() > 0
