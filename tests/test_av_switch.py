"""The per-particle AV switch (av_switch = balsara, psph.schemes.common.balsara_switch).

    f_a = |div v_a| / (|div v_a| + |curl v_a| + eps c_a / H_a),  s_a = max(f_a, alpha_min / alpha)
    Pi_ab -> Pi_ab (s_a + s_b) / 2

with div v and curl v the SPH estimates of the density pass with the base kernel's
gradient. Each test would catch one error:
- a uniform state gives f = 0, a pure rotation f -> 0 (curl only), a pure compression
  f -> 1 (div only): a swapped or dropped term of the factor;
- div v, |curl v| and f equal a direct numpy evaluation (reference kernels of
  psph.kernels) on small random sets, fixed and adaptive H, 1D to 3D: a sign, a
  normalisation, the wrong kernel or support radius;
- av_switch = none is today's code (METHOD_SETUP pins it), and the switched path with
  s = 1 equals it bit for bit: the switch changes only Pi_ab;
- the floor alpha_min: s_a in [alpha_min / alpha, 1];
- KD with the switch conserves momentum and energy (s_ab is symmetric);
- the AV stays dissipative: every particle's AV heating >= 0 on a shock, and a Sod run
  raises the entropy p / rho^gamma across the shock to the exact jump.
"""
import copy

import numpy as np
import pytest

from psph.backends.cpu import CPUBackend
from psph.config import METHOD_SETUP, ConfigError, av_floor, resolve
from psph.driver import Simulation
from psph.kernels import get_kernel
from psph.parallel.comm import SerialComm
from psph.parallel.domain import Domain
from psph.particles import FROZEN, ParticleSet
from psph.scenes import get_scene

from helpers import assert_conserves, evaluate, lattice, make_cfg


def switch_cfg(**over):
    return make_cfg(**{"av_switch": "balsara", "alpha": 1.0, "alpha_min": 0.0,
                       "av_switch_eps": 1e-4, **over})


def open_lattice(dim, n_side, v_of_x, e=1.0):
    dx = 1.0 / n_side
    x = lattice(dim, n_side, dx)
    m = np.full(len(x), dx ** dim)
    return ParticleSet(dim, x=x, v=v_of_x(x), m=m, e=np.full(len(x), e)), dx


def interior(ps, H, dim):
    """Owned particles at least H from the open lattice's faces."""
    x = ps.x[: ps.n_owned]
    return np.all((x > H) & (x < 1.0 - H), axis=1)


# -- the factor on flows with a known answer ---------------------------------------------
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_uniform_state_gives_zero(dim):
    """Uniform velocity on a periodic lattice: v_ab = 0 for every pair, so div = curl =
    0 and f = 0 exactly (s = the floor)."""
    n_side = {1: 40, 2: 16, 3: 8}[dim]
    ps, dx = open_lattice(dim, n_side, lambda x: np.tile([0.3, -0.2, 0.1][:dim], (len(x), 1)))
    cfg = switch_cfg(kernel="C4O4", scheme="KD", H=3.1 * dx, alpha_min=0.1)
    box = (np.zeros(dim), np.ones(dim))
    _, b = evaluate(ps, cfg, box=box, periodic=(True,) * dim)
    n = ps.n_owned
    assert np.array_equal(b.div[:n], np.zeros(n)) and np.array_equal(b.curl[:n], np.zeros(n))
    assert np.all(ps.av_s[:n] == 0.1)


@pytest.mark.parametrize("dim", [2, 3])
def test_pure_rotation_gives_f_near_zero(dim):
    """Rigid rotation about z, v = Omega (-y, x, 0): div v = 0, |curl v| = 2 Omega; the
    SPH estimates on a lattice: |div| at rounding level, |curl| within 2 % of 2 Omega;
    f < 1e-10 in the interior."""
    om = 3.0
    n_side = {2: 24, 3: 12}[dim]

    def rot(x):
        v = np.zeros_like(x)
        v[:, 0] = -om * (x[:, 1] - 0.5)
        v[:, 1] = om * (x[:, 0] - 0.5)
        return v

    ps, dx = open_lattice(dim, n_side, rot)
    H = 3.1 * dx
    _, b = evaluate(ps, switch_cfg(kernel="C4O4", scheme="KD", H=H))
    inner = interior(ps, H, dim)
    assert inner.sum() > 10
    assert np.abs(b.div[: ps.n_owned][inner]).max() < 1e-12 * om
    np.testing.assert_allclose(b.curl[: ps.n_owned][inner], 2.0 * om, rtol=2e-2)
    assert ps.av_s[: ps.n_owned][inner].max() < 1e-10


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_pure_compression_gives_f_near_one(dim):
    """Homologous compression v = -k (x - 1/2): div v = -d k, curl v = 0; f = |div| /
    (|div| + eps c / H) -> 1 (here 1 - 7e-4 in 1D to 1 - 1e-4 in 3D), and f follows
    that formula."""
    k = 2.0
    n_side = {1: 60, 2: 24, 3: 12}[dim]
    ps, dx = open_lattice(dim, n_side, lambda x: -k * (x - 0.5))
    H = 3.1 * dx
    cfg = switch_cfg(kernel="C6O4", scheme="DF", H=H)
    _, b = evaluate(ps, cfg)
    n = ps.n_owned
    inner = interior(ps, H, dim)
    np.testing.assert_allclose(b.div[:n][inner], -dim * k, rtol=2e-2)
    assert np.abs(b.curl[:n][inner]).max() < 1e-12 * k
    f = ps.av_s[:n][inner]
    a = np.abs(b.div[:n][inner])
    np.testing.assert_allclose(f, a / (a + b.curl[:n][inner] + 1e-4 * ps.c[:n][inner] / H),
                               rtol=1e-14)
    assert f.min() > 1.0 - 1.1e-4 * ps.c[:n].max() / (H * dim * k)


# -- numba against a direct numpy evaluation -------------------------------------------
def numpy_switch(ps, H_a, kernel_name, eps, s_min):
    """div v, |curl v|, s of every owned fluid particle by brute force over all pairs
    (halos included) with the numpy reference kernel, base kernel CkO2, support H_a."""
    dim, n = ps.dim, ps.n_owned
    base = get_kernel(kernel_name[:3] + "2", dim)
    div, curl = np.zeros(n), np.zeros(n)
    for i in range(n):
        d = ps.x[i] - ps.x
        r = np.sqrt((d * d).sum(axis=1))
        w = (r < H_a[i]) & (r > 0)
        F = base.dw_dr(r[w], H_a[i]) / r[w]
        dv = ps.v[i] - ps.v[w]
        mF = ps.m[w] * F
        div[i] = -(mF * (dv * d[w]).sum(axis=1)).sum() / ps.rho[i]
        if dim == 2:
            curl[i] = abs((mF * (dv[:, 0] * d[w][:, 1] - dv[:, 1] * d[w][:, 0])).sum()) / ps.rho[i]
        elif dim == 3:
            c = (mF[:, None] * np.cross(dv, d[w])).sum(axis=0)
            curl[i] = np.sqrt((c * c).sum()) / ps.rho[i]
    a = np.abs(div)
    s = np.maximum(a / (a + curl + eps * ps.c[:n] / H_a[:n]), s_min)
    s[ps.kind[:n] == FROZEN] = 1.0
    return div, curl, s


def random_periodic(dim, n, seed):
    rng = np.random.default_rng(seed)
    ps = ParticleSet(dim, x=rng.uniform(0, 1, (n, dim)), v=rng.normal(0, 0.5, (n, dim)),
                     m=rng.uniform(0.5, 1.5, n) / n, e=rng.uniform(1.0, 3.0, n))
    ps.kind[rng.uniform(size=n) < 0.05] = FROZEN
    ps.rho[:] = 1.0
    return ps


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("h_mode", ["fixed", "adaptive"])
def test_numba_matches_numpy(dim, h_mode):
    n, H = {1: (120, 0.08), 2: (300, 0.16), 3: (800, 0.3)}[dim]
    ps = random_periodic(dim, n, seed=dim)
    over = dict(kernel="C4O6", scheme="DF", H=H, alpha=0.8, alpha_min=0.05,
                av_switch_eps=0.05)
    if h_mode == "adaptive":
        over.update(h_mode="adaptive", n_ngb={1: 8.0, 2: 14.0, 3: 40.0}[dim], h_tol=1e-12,
                    h_iter_max=60)
        ps.H[:] = 0.5 * H
        H = {1: 0.08, 2: 0.3, 3: 0.45}[dim]  # the search radius: above every H_a
    cfg = switch_cfg(**over)
    b = CPUBackend(get_kernel(cfg.kernel, dim), cfg)
    dom = Domain(SerialComm(), dim, np.zeros(dim), np.ones(dim), (True,) * dim, H)
    dom.exchange_halos(ps)
    if h_mode == "adaptive":
        b.neighbours(ps, H, 0.0)
        st = b.density(ps)
        assert (st["status"] == 0).all()
        dom.update_halos(ps, ("H",))
        H_a = ps.H.copy()
    else:
        b.neighbours(ps)
        b.density(ps)
        H_a = np.full(ps.n, H)
    b.eos(ps)
    b.av_switch_factor(ps)
    div, curl, s = numpy_switch(ps, H_a, cfg.kernel, cfg.av_switch_eps, 0.05 / 0.8)
    fl = ps.kind[: ps.n_owned] != FROZEN
    scale = np.abs(div[fl]).max()
    assert np.abs(b.div[: ps.n_owned][fl] - div[fl]).max() < 1e-12 * scale
    assert np.abs(b.curl[: ps.n_owned][fl] - curl[fl]).max() < 1e-12 * max(scale, 1e-300)
    # (adaptive: div v, curl v are formed at the closure's last h, within h_tol = 1e-12
    # of the H_a = h + s the reference uses; s = |div| / (|div| + |curl| + ...) moves
    # them by up to 2e-11 where div and curl nearly cancel)
    np.testing.assert_allclose(ps.av_s[: ps.n_owned], s, rtol=1e-10, atol=1e-14)
    assert 0.05 / 0.8 <= ps.av_s[: ps.n_owned].min() and ps.av_s[: ps.n_owned].max() <= 1.0
    assert (ps.av_s[: ps.n_owned][~fl] == 1.0).all()


# -- none is today's code; the switch changes only Pi_ab -------------------------------
def test_method_setup_and_default_are_none():
    assert METHOD_SETUP["av_switch"] == "none"
    cfg = resolve(get_scene("sod"), {}, dict(METHOD_SETUP))
    assert cfg.av_switch == "none"
    assert resolve(get_scene("sod"), {}, {}).av_switch == "none"
    with pytest.raises(ConfigError, match="alpha_min"):
        resolve(get_scene("sod"), {}, {"av_switch": "balsara", "alpha": "0.5",
                                       "alpha_min": "0.6"})


@pytest.mark.parametrize("scheme", ["KD", "DF"])
@pytest.mark.parametrize("h_mode", ["fixed", "adaptive"])
def test_switch_with_s_one_equals_none(scheme, h_mode, monkeypatch):
    """The switched pair loop with every s_a = 1 gives the rhs of av_switch = none bit
    for bit ((1 + 1) / 2 = 1 exactly): the switch touches Pi_ab and nothing else."""
    dim = 2
    ps0 = random_periodic(dim, 300, seed=5)
    over = dict(kernel="C4O4", scheme=scheme, H=0.16, alpha=1.0, alpha_tc=0.5)
    if h_mode == "adaptive":
        over.update(h_mode="adaptive", n_ngb=20.0, h_tol=1e-12, h_iter_max=60)
        ps0.H[:] = 0.08
    out = {}
    for sw in ("none", "balsara"):
        ps = copy.deepcopy(ps0)
        cfg = make_cfg(av_switch=sw, **over)
        b = CPUBackend(get_kernel(cfg.kernel, dim), cfg)
        if sw == "balsara":
            monkeypatch.setattr(b, "av_switch_factor", lambda ps: ps.av_s.fill(1.0))
        dom = Domain(SerialComm(), dim, np.zeros(dim), np.ones(dim), (True,) * dim, 0.16)
        dom.exchange_halos(ps)
        if h_mode == "adaptive":
            b.neighbours(ps, 0.16, 0.0)
        else:
            b.neighbours(ps)
        b.density(ps)
        b.eos(ps)
        b.av_switch_factor(ps)
        dom.update_halos(ps, ("rho", "p", "c", "H", "zeta", "av_s"))
        diag = b.rhs(ps)
        out[sw] = (ps.dv.copy(), ps.de.copy(), diag["vsig"])
    for a, c in zip(out["none"], out["balsara"]):
        assert np.array_equal(a, c)


def test_none_keeps_av_s_one_and_skips_the_gradients():
    ps, dx = open_lattice(1, 40, lambda x: -x)
    _, b = evaluate(ps, make_cfg(kernel="C4O4", scheme="KD", H=3.1 * dx))
    assert not b.av_switch and len(b.div) == 0
    assert (ps.av_s == 1.0).all()


# -- conservation and dissipation ------------------------------------------------------
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_kd_with_switch_conserves_momentum_and_energy(dim):
    rng = np.random.default_rng(11)
    n = 300
    ps = ParticleSet(dim, x=rng.uniform(0, 1, (n, dim)), v=rng.normal(0, 0.5, (n, dim)),
                     m=rng.uniform(0.5, 1.5, n) / n, e=rng.uniform(1.0, 3.0, n))
    cfg = switch_cfg(kernel="C6O4", scheme="KD", H=0.35, alpha_tc=0.5, alpha_min=0.1,
                     av_switch_eps=0.1)
    evaluate(ps, cfg)
    n = ps.n_owned
    s = ps.av_s[:n]
    assert s.min() >= 0.1 and s.max() <= 1.0 and np.ptp(s) > 0.3  # really switched
    assert_conserves(ps, n)


@pytest.mark.parametrize("scheme", ["KD", "DF"])
@pytest.mark.parametrize("kernel", ["C4O4", "C6O6"])
def test_switched_av_heats_every_particle_of_a_shock(scheme, kernel):
    """Two streams colliding (v = +-1, a compressive jump of the velocity) with the
    base-kernel AV and the switch: the AV heating (rhs with AV minus without, AC off)
    is >= 0 for every particle and > 0 where the streams meet."""
    dx = 1.0 / 200
    x = (np.arange(200) + 0.5)[:, None] * dx
    v = np.where(x < 0.5, 1.0, -1.0)
    base = dict(x=x, v=v, m=np.full(200, dx), e=np.ones(200))
    H = 4 * dx
    ps_on, ps_off = ParticleSet(1, **base), ParticleSet(1, **base)
    evaluate(ps_on, switch_cfg(kernel=kernel, scheme=scheme, H=H, ac=False, av_kernel="base"))
    evaluate(ps_off, make_cfg(kernel=kernel, scheme=scheme, H=H, ac=False, av=False))
    heat = ps_on.de - ps_off.de
    assert heat.min() >= -1e-12 * np.abs(heat).max()
    near = np.abs(x[:, 0] - 0.5) < H - dx  # particles with a pair across the jump
    assert (heat[near] > 0).all()
    assert ps_on.av_s[near].min() > 0.99  # the jump is pure compression


def test_sod_shock_raises_entropy_with_switch():
    """Sod (KD C4O4, psph's defaults) with av_switch = balsara to t = 0.2: between the
    contact (0.685) and the shock (0.850) the entropy p / rho^gamma has risen from the
    right state's 1.838 to the exact post-shock 1.939 (within 2 %), and no particle of
    the right state beyond the contact's smear (x > 0.72) lost entropy beyond 1 %."""
    cls = get_scene("sod")
    cfg = resolve(cls, {}, {"scheme": "KD", "av_switch": "balsara", "progress": "false"})
    sim = Simulation(cls(cfg), cfg)
    sim.run()
    ps, n = sim.ps, sim.ps.n_owned
    x, A = ps.x[:n, 0], ps.p[:n] / ps.rho[:n] ** 1.4
    A_r = 0.1 / 0.125 ** 1.4
    A_2 = 0.30313 / 0.26557 ** 1.4
    post = (x > 0.72) & (x < 0.83)
    assert abs(np.median(A[post]) / A_2 - 1.0) < 0.02
    right = (x > 0.72) & (x < 1.0) & (ps.kind[:n] == 0)
    assert A[right].min() > 0.99 * A_r


@pytest.mark.parametrize("scheme", ["KD", "DF"])
@pytest.mark.parametrize("h_mode", ["fixed", "adaptive"])
def test_av_part_scales_with_s(scheme, h_mode, monkeypatch):
    """With every s_a = 1/4 the AV's part of dv and de (rhs with AV minus without, AC
    off) is 1/4 of the constant-alpha one: the switch reaches Pi_ab in both schemes and
    both h_modes (the DF fallback's KD form included: df_kd_jump forces it for some)."""
    dim = 2
    ps0 = random_periodic(dim, 300, seed=8)
    over = dict(kernel="C6O4", scheme=scheme, H=0.16, alpha=1.0, ac=False, df_kd_jump=3.0)
    if h_mode == "adaptive":
        over.update(h_mode="adaptive", n_ngb=20.0, h_tol=1e-12, h_iter_max=60)
        ps0.H[:] = 0.08
    parts = {}
    for name, sw, s in (("off", "none", 1.0), ("one", "none", 1.0), ("quarter", "balsara", 0.25)):
        ps = copy.deepcopy(ps0)
        cfg = make_cfg(av_switch=sw, av=name != "off", **over)
        b = CPUBackend(get_kernel(cfg.kernel, dim), cfg)
        monkeypatch.setattr(b, "av_switch_factor", lambda ps, s=s: ps.av_s.fill(s))
        dom = Domain(SerialComm(), dim, np.zeros(dim), np.ones(dim), (True,) * dim, 0.16)
        dom.exchange_halos(ps)
        b.neighbours(ps, 0.16, 0.0) if h_mode == "adaptive" else b.neighbours(ps)
        b.density(ps)
        b.eos(ps)
        b.av_switch_factor(ps)
        dom.update_halos(ps, ("rho", "p", "c", "H", "zeta", "av_s"))
        diag = b.rhs(ps)
        parts[name] = (ps.dv[: ps.n_owned].copy(), ps.de[: ps.n_owned].copy())
        if scheme == "DF":
            assert 0 < diag["fallback"].sum() < ps.n_owned
    for k in (0, 1):
        full = parts["one"][k] - parts["off"][k]
        quarter = parts["quarter"][k] - parts["off"][k]
        assert np.abs(full).max() > 0
        np.testing.assert_allclose(quarter, 0.25 * full, rtol=0, atol=1e-9 * np.abs(full).max())


@pytest.mark.parametrize("scheme,floor", [("KD", 0.0), ("DF", 0.2)])
def test_scheme_floor(scheme, floor):
    """alpha_min = -1 (the default): the scheme's floor, KD 0 and DF 0.2 (DF's pairing
    mode needs the AV in uniform flow); an explicit value wins; s_a >= floor / alpha."""
    cls = get_scene("sod")
    cfg = resolve(cls, {}, {"scheme": scheme, "av_switch": "balsara"})
    assert cfg.alpha_min == -1.0 and av_floor(cfg) == floor
    assert av_floor(resolve(cls, {}, {"scheme": scheme, "av_switch": "balsara",
                                      "alpha_min": "0.05"})) == 0.05
    ps = random_periodic(2, 300, seed=4)
    evaluate(ps, make_cfg(kernel="C4O4", scheme=scheme, H=0.16, av_switch="balsara",
                          av_switch_eps=1e-2), box=(np.zeros(2), np.ones(2)),
             periodic=(True, True))
    s = ps.av_s[: ps.n_owned]
    assert s.min() >= floor / 0.5
    if floor > 0:
        assert (s == floor / 0.5).any()  # some particles sit at the floor
    else:
        assert s.min() < 0.2  # switched well below what DF's floor allows
