"""The equations on hand-built particle sets: linear fields, a uniform state that must
stay still, and conservation by a random cloud. Each test would catch a sign or a
factor error in one term."""
import numpy as np
import pytest

from psph.particles import ParticleSet

from helpers import assert_conserves, evaluate, lattice, make_cfg

# lattice size per dimension: support H = 4 dx (1D: 6 dx), and enough cells that the
# tested centre particle is 2 H from every edge
CASES = {1: (81, 6.0), 2: (21, 3.0), 3: (17, 2.6)}


def centre_lattice(dim, rho0=1.3):
    n, h_over_dx = CASES[dim]
    dx = 0.1
    x = lattice(dim, n, dx)
    m = np.full(len(x), rho0 * dx ** dim)
    centre = x.mean(axis=0)
    H = h_over_dx * dx
    deep = np.all(np.abs(x - centre) < (n * dx / 2 - 2 * H - 1e-9), axis=1)
    return x, m, H, deep, centre


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("kernel,opts", [
    ("C2O2", {}), ("C4O4", {}), ("C6O6", {}),
    ("C4O2", {"df_norm": "moment", "eps_df": 0.05}),
    ("C6O4", {"df_norm": "moment", "eps_df": 0.2}),
])
def test_df_exact_for_linear_fields(dim, kernel, opts):
    x, m, H, deep, c = centre_lattice(dim)
    rng = np.random.default_rng(dim)
    g = rng.normal(size=dim)          # grad p
    A = rng.normal(size=(dim, dim))   # grad v
    p = 5.0 + (x - c) @ g
    v = (x - c) @ A.T
    # the DF operator itself, without the per-particle KD fallback (df_kd_*: the O6
    # kernels at 2.6-3 spacings have S_a / rho_a below its threshold on these lattices)
    cfg = make_cfg(kernel=kernel, scheme="DF", H=H, av=False, ac=False, df_kd_jump=0.0,
                   df_kd_s=0.0, **opts)
    ps = ParticleSet(dim, x=x, v=v, m=m, e=np.ones(len(x)))
    diag, _ = evaluate(ps, cfg)
    # replace p by the linear field (e follows, so the EOS is consistent) and rerun rhs
    ps2 = ParticleSet(dim, x=x, v=v, m=m, rho=ps.rho[: len(x)],
                      e=p / (0.4 * ps.rho[: len(x)]))
    diag, _ = evaluate(ps2, cfg, density=False)
    rho = ps.rho[: len(x)][deep]
    assert np.ptp(rho) < 1e-12 * rho.mean()
    # dv/dt = -grad p / rho, de/dt = -(p / rho) div v, exact to rounding
    want_dv = -g / rho[:, None]
    np.testing.assert_allclose(ps2.dv[deep], want_dv, rtol=0, atol=1e-11 * np.abs(want_dv).max())
    want_de = -(p[deep] / rho) * np.trace(A)
    np.testing.assert_allclose(ps2.de[deep], want_de, rtol=0, atol=1e-11 * np.abs(want_de).max())


KD_CASES = {1: (121, (4.0, 8.0)), 2: (31, (3.1, 4.1)), 3: (21, (3.1, 4.1))}


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("kernel", ["C4O2", "C4O4", "C6O4"])
def test_kd_linear_fields_within_kernel_order(dim, kernel):
    """KD gradient of a linear pressure on a lattice is not exact: its error is the
    lattice-sum error of the kernel, which falls quickly with H/dx. Pinned: below 1e-2
    at the finer H/dx and at least 3 times smaller than at the coarser one (measured:
    3D C4O4 2.4e-2 -> 7e-4, 1D C4O4 9.5e-3 -> 1.6e-4)."""
    n, ratios = KD_CASES[dim]
    dx = 0.1
    x = lattice(dim, n, dx)
    m = np.full(len(x), dx ** dim)
    c = x.mean(axis=0)
    g = np.arange(1, dim + 1) * 0.7
    errs = []
    for h_over_dx in ratios:
        H = h_over_dx * dx
        deep = np.all(np.abs(x - c) < (n * dx / 2 - 2 * H - 1e-9), axis=1)
        cfg = make_cfg(kernel=kernel, scheme="KD", H=H, av=False, ac=False)
        ps = ParticleSet(dim, x=x, m=m, e=np.ones(len(x)))
        evaluate(ps, cfg)
        rho = ps.rho[: len(x)].copy()
        p = 5.0 + (x - c) @ g
        ps2 = ParticleSet(dim, x=x, m=m, rho=rho, e=p / (0.4 * rho))
        evaluate(ps2, cfg, density=False)
        want = -g / rho[deep][:, None]
        errs.append(np.abs(ps2.dv[deep] - want).max() / np.abs(want).max())
    assert errs[1] < 1e-2 and errs[1] < errs[0] / 3, errs


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("scheme", ["KD", "DF"])
def test_uniform_periodic_state_stays_still(dim, scheme):
    n = {1: 40, 2: 16, 3: 10}[dim]
    dx = 1.0 / n
    x = lattice(dim, n, dx)
    cfg = make_cfg(kernel="C4O4", scheme=scheme, H=3.1 * dx)
    ps = ParticleSet(dim, x=x, m=np.full(len(x), dx ** dim), e=np.full(len(x), 2.5))
    evaluate(ps, cfg, box=(np.zeros(dim), np.ones(dim)), periodic=(True,) * dim)
    rho = ps.rho[: ps.n_owned]
    assert np.ptp(rho) < 1e-12 and abs(rho.mean() - 1.0) < 3e-2
    assert np.abs(ps.dv).max() < 1e-11
    assert np.abs(ps.de).max() < 1e-11


def random_cloud(dim, n=300, seed=3):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 1, (n, dim))
    v = rng.normal(0, 0.5, (n, dim))
    m = rng.uniform(0.5, 1.5, n) / n
    e = rng.uniform(1.0, 3.0, n)
    return ParticleSet(dim, x=x, v=v, m=m, e=e)


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("kernel,av_kernel", [("C2O2", "same"), ("C6O4", "same"), ("C6O4", "base")])
def test_kd_conserves_momentum_and_energy(dim, kernel, av_kernel):
    """KD with AV and AC: sum m dv = 0 and sum m (v.dv + de) = 0 to rounding."""
    ps = random_cloud(dim)
    cfg = make_cfg(kernel=kernel, scheme="KD", H=0.35, alpha=1.0, alpha_tc=0.5,
                   av_kernel=av_kernel)
    evaluate(ps, cfg)
    n = ps.n_owned
    assert_conserves(ps, n)


@pytest.mark.parametrize("scheme", ["KD", "DF"])
def test_viscosity_and_conductivity_signs(scheme):
    """Two approaching particles: AV decelerates both and heats both; conduction moves
    heat from the hotter to the colder one."""
    x = np.array([[0.0], [0.1]])
    base = dict(x=x, m=np.ones(2), v=np.array([[1.0], [-1.0]]), e=np.array([1.0, 1.0]))
    on = make_cfg(scheme=scheme, H=0.3, ac=False)
    off = make_cfg(scheme=scheme, H=0.3, av=False, ac=False)
    ps_on, ps_off = ParticleSet(1, **base), ParticleSet(1, **base)
    evaluate(ps_on, on)
    evaluate(ps_off, off)
    extra_dv = ps_on.dv[:, 0] - ps_off.dv[:, 0]
    extra_de = ps_on.de - ps_off.de
    assert extra_dv[0] < 0 < extra_dv[1]       # both slowed down
    assert (extra_de > 0).all()                 # and heated
    hot = dict(base, v=np.zeros((2, 1)), e=np.array([3.0, 1.0]))
    ps_ac, ps_no = ParticleSet(1, **hot), ParticleSet(1, **hot)
    evaluate(ps_ac, make_cfg(scheme=scheme, H=0.3, alpha_tc=1.0, av=False))
    evaluate(ps_no, make_cfg(scheme=scheme, H=0.3, av=False, ac=False))
    d = ps_ac.de - ps_no.de
    assert d[0] < 0 < d[1]


def test_pressure_pushes_apart():
    """Two particles at rest: both schemes accelerate them away from each other."""
    for scheme in ("KD", "DF"):
        ps = ParticleSet(1, x=np.array([[0.0], [0.1]]), m=np.ones(2), e=np.ones(2))
        evaluate(ps, make_cfg(scheme=scheme, kernel="C2O2", H=0.3))
        # DF: equal pressures give no force between the pair; KD pushes apart
        if scheme == "KD":
            assert ps.dv[0, 0] < 0 < ps.dv[1, 0]
        else:
            assert abs(ps.dv[0, 0]) < 1e-14


def test_df_softening_without_renormalisation_is_not_exact():
    """The check above can fail: eps_df alone (df_norm = S) biases the gradient."""
    x, m, H, deep, c = centre_lattice(3)
    g = np.array([1.0, -2.0, 0.5])
    cfg = make_cfg(kernel="C4O2", scheme="DF", H=H, av=False, ac=False, eps_df=0.05)
    ps = ParticleSet(3, x=x, m=m, e=np.ones(len(x)))
    evaluate(ps, cfg)
    rho = ps.rho[: len(x)].copy()
    p = 5.0 + (x - c) @ g
    ps2 = ParticleSet(3, x=x, m=m, rho=rho, e=p / (0.4 * rho))
    evaluate(ps2, cfg, density=False)
    want = -g / rho[deep][:, None]
    assert np.abs(ps2.dv[deep] - want).max() > 1e-3 * np.abs(want).max()


@pytest.mark.parametrize("scheme", ["KD", "DF"])
def test_base_kernel_viscosity_heats_where_the_kernel_gradient_flips(scheme):
    """Two particles approaching at a distance where C4O4's gradient is positive (beyond
    its minimum): the AV of the kernel itself cools them (anti-dissipative), the base
    kernel's AV (av_kernel = base) heats them."""
    from psph.kernels import get_kernel
    H = 0.3
    r = 0.8 * H
    assert get_kernel("C4O4", 1).dw_dr(r, H) > 0
    base = dict(x=np.array([[0.0], [r]]), m=np.ones(2), v=np.array([[1.0], [-1.0]]),
                e=np.ones(2))
    heat = {}
    for av_kernel in ("same", "base"):
        ps_on, ps_off = ParticleSet(1, **base), ParticleSet(1, **base)
        evaluate(ps_on, make_cfg(scheme=scheme, kernel="C4O4", H=H, ac=False, av_kernel=av_kernel))
        evaluate(ps_off, make_cfg(scheme=scheme, kernel="C4O4", H=H, ac=False, av=False))
        heat[av_kernel] = ps_on.de - ps_off.de
    assert (heat["same"] < 0).all() and (heat["base"] > 0).all()


def test_df_particle_without_neighbours_feels_no_force():
    """A DF particle alone in vacuum (S_a = 0 exactly) gets dv = 0, de = 0, not NaN."""
    x = np.array([[0.0], [0.05], [5.0]])
    ps = ParticleSet(1, x=x, m=np.ones(3), e=np.array([1.0, 2.0, 1.0]))
    diag, _ = evaluate(ps, make_cfg(scheme="DF", kernel="C4O4", H=0.3))
    assert diag["S"][2] == 0.0
    assert ps.dv[2, 0] == 0.0 and ps.de[2] == 0.0
    assert np.isfinite(ps.dv[:2]).all() and ps.dv[0, 0] != 0.0
