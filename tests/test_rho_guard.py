"""The density guard (config rho_guard, h_mode = adaptive, kernels of order 4 and 6).

A particle ahead of a vacuum edge whose neighbours lie mostly in the negative lobe of a
sign-changing kernel gets a run-kernel density far below its base-kernel density (on
the GPU, 1M-particle sphere, DF C6O4: rho = -1.9e-6 against 2.9e-2, the run stopped at
t = 0.49; tools/NOTES.md session 10). The guard gives such a particle the base kernel's
density and grad-h factor and, with DF, the KD form with the base kernel's gradient.
Checked here against sums formed with numpy from psph.kernels (not from psph's own
output), on a lattice block with one particle 3 spacings above its top face."""
import sys

import numpy as np
import pytest

from psph.config import METHOD_SETUP, ConfigError, resolve
from psph.kernels import get_kernel
from psph.particles import ParticleSet
from psph.scenes import get_scene

from helpers import lattice
from test_adaptive import adaptive_cfg, evaluate


def block_with_outlier(lift=3.0, kernel="C6O4", scheme="DF", **over):
    """8^3 simple cubic block (spacing 1, m = 1, e = 1, at rest) and one particle
    ``lift`` above the middle of its top face (the last one)."""
    x = np.vstack([lattice(3, 8, 1.0), [[4.0, 4.0, 8.0 + lift]]])
    n = len(x)
    ps = ParticleSet(3, x=x, v=np.zeros((n, 3)), m=np.ones(n), e=np.ones(n))
    ps.H[:] = 3.0
    cfg = adaptive_cfg(kernel=kernel, scheme=scheme, n_ngb=60.0, av=False, ac=False,
                       H=3.0, **over)
    return ps, cfg


def _sums(ps, i, H, kernel):
    """(rho, base rho) of particle i at support H, formed with numpy over all particles."""
    kh, kb = get_kernel(kernel, 3), get_kernel(kernel[:3] + "2", 3)
    r = np.linalg.norm(ps.x[:ps.n_owned] - ps.x[i], axis=1)
    m = ps.m[:ps.n_owned]
    return float(np.sum(m * kh.w(r, H))), float(np.sum(m * kb.w(r, H)))


def test_outlier_takes_the_base_density():
    ps, cfg = block_with_outlier(rho_guard=0.5)
    diag, _ = evaluate(ps, cfg)
    i = ps.n_owned - 1
    rho_ho, rho_base = _sums(ps, i, ps.H[i], "C6O4")
    assert rho_ho < 0.5 * rho_base  # the case the guard is for (measured ratio 0.43)
    assert diag["guard"][i] == 1
    assert ps.rho[i] == pytest.approx(rho_base, rel=1e-12)
    # and the base kernel's grad-h factor: zeta = (d sw + sum m q^2 g~) / (-sum m q^2 g~),
    # w~ = W~ H^d / sigma, g~ = (dW~/dr / r) H^(d+2) / sigma
    kb = get_kernel("C6O2", 3)
    H = ps.H[i]
    r = np.linalg.norm(ps.x[:ps.n_owned] - ps.x[i], axis=1)
    m = ps.m[:ps.n_owned]
    sw = np.sum(m * kb.w(r, H)) * H ** 3 / kb.sigma
    tq = -np.sum(m * (r / H) ** 2 * kb.f(r, H)) * H ** 5 / kb.sigma
    assert ps.zeta[i] == pytest.approx((3.0 * sw - tq) / tq, rel=1e-9)
    # every particle of the block keeps its own kernel's density
    assert diag["guard"][:i].sum() == 0
    j = 4 * 64 + 4 * 8 + 4  # a particle inside the block
    assert ps.rho[j] == pytest.approx(_sums(ps, j, ps.H[j], "C6O4")[0], rel=1e-12)


def test_guard_off_keeps_the_run_kernels_density():
    ps, cfg = block_with_outlier(rho_guard=0.0)
    diag, _ = evaluate(ps, cfg)
    i = ps.n_owned - 1
    assert "guard" not in diag
    assert ps.rho[i] == pytest.approx(_sums(ps, i, ps.H[i], "C6O4")[0], rel=1e-12)


def test_guarded_df_particle_takes_the_base_kd_force():
    """dv_a = -sum m_b (p_a/rho_a^2 + p_b/rho_b^2) (f~(r, H_a) + f~(r, H_b))/2 r_ab with
    the base kernel's f~ = dW~/dr / r (AV and AC off); the KD form of the run's kernel
    pulls this particle towards the block (measured: dv_z = -0.36 without the guard),
    the base kernel's pushes it out, as the pressure of the block must."""
    ps, cfg = block_with_outlier(rho_guard=0.5)
    diag, _ = evaluate(ps, cfg)
    i = ps.n_owned - 1
    assert diag["fallback"][i] == 1
    kb = get_kernel("C6O2", 3)
    n = ps.n_owned
    dx = ps.x[i] - ps.x[:n]
    r = np.linalg.norm(dx, axis=1)
    f = 0.5 * (kb.f(r, ps.H[i]) + kb.f(r, ps.H[:n]))
    f[i] = 0.0
    pr = ps.p[:n] / ps.rho[:n] ** 2
    dv = -np.sum((ps.m[:n] * (pr[i] + pr) * f)[:, None] * dx, axis=0)
    assert np.allclose(ps.dv[i], dv, rtol=1e-10, atol=1e-14 * np.abs(dv).max())
    assert ps.dv[i, 2] > 0.0


def test_kd_scheme_counts_the_guard_and_keeps_its_force_symmetric():
    """KD: the guarded particle's density is the base kernel's; its pairs keep the run's
    kernel gradient on both sides, so the total momentum change stays zero."""
    ps, cfg = block_with_outlier(rho_guard=0.5, scheme="KD")
    diag, _ = evaluate(ps, cfg)
    n = ps.n_owned
    assert diag["guard"][n - 1] == 1 and diag["guard"].sum() == 1
    mom = (ps.m[:n, None] * ps.dv[:n]).sum(axis=0)
    assert np.abs(mom).max() < 1e-12 * np.abs(ps.m[:n, None] * ps.dv[:n]).sum()


def test_o2_kernel_and_fixed_h_have_no_guard():
    for over in ({"kernel": "C6O2"}, {}):
        ps, cfg = block_with_outlier(rho_guard=0.5, **over)
        if not over:  # fixed H: the method's density, no closure sums to compare with
            cfg = cfg.replace(h_mode="fixed", H=6.0)
            from helpers import evaluate as evaluate_fixed
            diag = evaluate_fixed(ps, cfg)[0]
        else:
            diag, _ = evaluate(ps, cfg)
        assert "guard" not in diag


def test_config_and_method_setup():
    assert METHOD_SETUP["rho_guard"] == "0"
    with pytest.raises(ConfigError, match="rho_guard"):
        resolve(get_scene("sphere"), {}, {"rho_guard": "-1"})
    assert resolve(get_scene("sphere"), {}, {}).rho_guard == 0.5


def test_ordinary_states_are_not_guarded():
    """A jittered block's interior and surface particles (ratio 0.92-1.3 measured on
    the sphere and Sod): nothing flagged at the default 0.5."""
    x = lattice(3, 8, 1.0, jitter=0.2, seed=3)
    n = len(x)
    ps = ParticleSet(3, x=x, v=np.zeros((n, 3)), m=np.ones(n), e=np.ones(n))
    ps.H[:] = 3.0
    cfg = adaptive_cfg(kernel="C6O4", scheme="DF", n_ngb=60.0, H=3.0, rho_guard=0.5)
    diag, _ = evaluate(ps, cfg)
    assert diag["guard"].sum() == 0


def test_guard_that_does_not_fire_changes_nothing():
    """rho_guard 0.5 against 0 on a state where it does not fire: every field equal bit
    for bit (the guard's test adds no arithmetic to the sums)."""
    out = []
    for g in (0.0, 0.5):
        x = lattice(3, 8, 1.0, jitter=0.2, seed=4)
        n = len(x)
        rng = np.random.default_rng(1)
        ps = ParticleSet(3, x=x, v=rng.normal(0, 0.1, (n, 3)), m=np.ones(n),
                         e=rng.uniform(0.5, 1.5, n))
        ps.H[:] = 3.0
        cfg = adaptive_cfg(kernel="C4O4", scheme="DF", n_ngb=60.0, H=3.0, rho_guard=g)
        evaluate(ps, cfg)
        out.append(ps)
    a, b = out
    for f in ("rho", "H", "zeta", "dv", "de"):
        assert np.array_equal(getattr(a, f)[:a.n_owned], getattr(b, f)[:b.n_owned]), f


def test_summary_reports_the_fraction(tmp_path):
    """summary.json rho_guard_fraction: a fraction where the guard applies, None where it
    cannot (an O2 kernel)."""
    from psph.api import simulate
    for kernel, want in (("C6O4", float), ("C6O2", type(None))):
        s = simulate("sphere", tmp_path / kernel, log=lambda msg: None,
                     n_particles=2000, kernel=kernel, t_end=0.05)
        assert isinstance(s["rho_guard_fraction"], want), (kernel, s["rho_guard_fraction"])
        if want is float:
            assert 0.0 <= s["rho_guard_fraction"] <= 1.0


def _evaluate_on(backend, ps, width=None):
    """test_adaptive.evaluate with a given backend (the search widened until every
    closure has its root)."""
    from psph.parallel.comm import SerialComm
    from psph.parallel.domain import Domain
    dom = Domain(SerialComm(), 3, np.full(3, -np.inf), np.full(3, np.inf), (False,) * 3,
                 backend.cfg.H)
    width = width or 1.25 * float(ps.H.max())
    while True:
        dom.exchange_halos(ps, width)
        backend.neighbours(ps, width)
        st = backend.density(ps)
        if not (np.asarray(st["status"]) == 1).any():
            break
        width *= 2.0
        ps.drop_halos()
    backend.eos(ps)
    dom.update_halos(ps, ("rho", "p", "c", "H", "zeta"))
    return backend.rhs(ps), width


@pytest.mark.gpu
@pytest.mark.parametrize("scheme", ["DF", "KD"])
def test_gpu_guard_equals_numba(scheme):
    """The CUDA closure flags the same particle and gives the same density, and the DF
    rhs its base-kernel KD form (to rounding; skipped without a GPU)."""
    cupy = pytest.importorskip("cupy")
    from psph.backends import gpu
    try:
        ok = bool(cupy.cuda.is_available())
    except Exception:
        ok = False
    if not ok:
        pytest.skip("needs a CUDA device")
    from psph.backends.cpu import CPUBackend
    out = {}
    for name, cls in (("cpu", CPUBackend), ("gpu", gpu.GPUBackend)):
        ps, cfg = block_with_outlier(rho_guard=0.5, scheme=scheme, cpu_trim=False)
        diag, _ = _evaluate_on(cls(get_kernel("C6O4", 3), cfg), ps)
        out[name] = (ps, {k: np.asarray(v) for k, v in diag.items()})
    (pc, dc), (pg, dg) = out["cpu"], out["gpu"]
    n = pc.n_owned
    assert dg["guard"][n - 1] == 1 and (dg["guard"] == dc["guard"]).all()
    for f in ("rho", "H", "zeta"):
        assert np.allclose(getattr(pg, f)[:n], getattr(pc, f)[:n], rtol=1e-11, atol=0), f
    scale = np.abs(pc.dv[:n]).max()
    assert np.abs(pg.dv[:n] - pc.dv[:n]).max() <= 1e-10 * scale
    if scheme == "DF":
        assert (dg["fallback"] == dc["fallback"]).all()


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
