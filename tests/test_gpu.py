"""The CUDA backend.

(a) Without a GPU: every specialisation of the CUDA sources compiles with NVRTC for
    sm_90 (a subset that covers every kernel, dimension, scheme, AV/AC switch and float
    type). NVRTC missing: skip locally, FAIL where the environment variable CI is set.
(b) With a GPU (skipped cleanly otherwise): on random particle sets with periodic halos
    and frozen particles, density, EOS and both right-hand sides (AV and AC on) agree
    with the numba backend, for every kernel, scheme and dimension:
      float64: max |gpu - cpu| / max |cpu| < 1e-12 per field (the differences are the
               compiler's fused multiply-adds, which numba does not use, and, with the
               default grid of cells H / 2, the order of the sums); bit-identical with
               nsub=1, fmad=False;
      float32: the tolerances FLOAT32_TOL below, a few times the errors measured on an
               H100 (tools/NOTES.md, "GPU backend");
      mixed:   (pair arithmetic float32 relative to particle a, sums float64) within
               MIXED_TOL = 1e-6 per field, fixed and adaptive H.
    The grid works, with O(N) memory, for a set with two particles far away.
Measured errors are written to $PSPH_GPU_REPORT (JSON) when that variable is set.
"""
import copy
import json
import os

import numpy as np
import pytest

cupy = pytest.importorskip("cupy")

from psph.backends import gpu  # noqa: E402
from psph.backends.cpu import CPUBackend  # noqa: E402
from psph.kernels import KERNELS, get_kernel  # noqa: E402
from psph.parallel.comm import SerialComm  # noqa: E402
from psph.parallel.domain import Domain  # noqa: E402
from psph.particles import FROZEN, ParticleSet  # noqa: E402

from helpers import make_cfg  # noqa: E402

SCHEMES = ("KD", "DF")
FIELDS_DENSITY = ("rho", "p", "c")
FLOAT64_TOL = 1e-12
# float32 vs the float64 numba backend, max |gpu - cpu| / max |cpu| per field (DF: dv
# and de times S_a, see _run_both). Measured on an H100 (tools/NOTES.md, run 3):
# density, p, c <= 2.3e-6, vsig <= 9.3e-7, S <= 1e-7, KD dv, de <= 5.6e-6; DF dv, de
# <= 6e-6 in 3D, 5e-5 in 2D and 2.0e-3 in 1D: DF's weights W / r^2 amplify the float32
# rounding of the positions (about 6e-8 of the box) for close pairs (r << H), which
# the random 1D set has.
_F32 = {"rho": 1e-5, "p": 1e-5, "c": 1e-5, "vsig": 5e-6, "S": 1e-6, "av_s": 1e-5}
FLOAT32_TOL = {"KD": {**_F32, "dv": 3e-5, "de": 3e-5},
               "DF": {**_F32, "dv": 1e-2, "de": 1e-2}}
#: gpu_dtype = mixed against numba's float64 (the target of the mode: float32 pair terms,
#: 6e-8 each, summed in float64; a difference formed in float32, or a sum kept in it,
#: gives 1e-5 and more on these sets)
MIXED_TOL = 1e-6
#: zeta_a = sum m (d w + q^2 g) / sum m q^2 g~ of an O4/O6 kernel: its float32 pair terms
#: change sign and the sum cancels (seen on the CPU simulation: 2.1e-6 in 2D C4O4, 1.6e-6
#: in 3D C6O6); dv and de of the rhs stay within MIXED_TOL (KD, the mixed backend's own
#: closure and rhs against float64 numba at h_tol 1e-12: <= 7.8e-7)
MIXED_ZETA_TOL = 5e-6
#: the mixed closure's H_a: its F(h) is a step function of h at float32's resolution of
#: 1 / h (q = r float(1 / h): steps of up to 1.2e-7), so H_a is found to about 3e-7 of
#: the root (measured 3.6e-7 in 3D C4O4) where numba's float64 closure, accepting
#: Newton's last step h + s, is at the root to O(s^2); rho_a ~ H_a^-d then differs by
#: up to d x that (1.01e-6, and p with it). H_a itself stays within MIXED_TOL, and the
#: rhs on identical inputs within MIXED_TOL.
MIXED_CLOSURE_TOL = 2e-6
REPORT = {}


@pytest.fixture(scope="module", autouse=True)
def _report():
    yield
    path = os.environ.get("PSPH_GPU_REPORT")
    if path and REPORT:
        with open(path, "w") as fh:
            json.dump(REPORT, fh, indent=1, sort_keys=True)


# -- (a) NVRTC, no device needed ----------------------------------------------------------
def _need_nvrtc():
    if os.environ.get("PSPH_CUDA_SIM", "") not in ("", "0"):
        # (they need no device, real or simulated: scripts/test.sh's serial tier runs
        # them with the real CuPy and NVRTC; the device runs them in tools/gpu_check.sh)
        pytest.skip("NVRTC compile checks: run by the serial tier, not again on the simulation")
    try:
        return gpu.nvrtc_version()
    except Exception as exc:  # CuPy without libnvrtc raises on first use
        msg = f"NVRTC not usable: {type(exc).__name__}: {exc}"
        if os.environ.get("CI"):
            pytest.fail(msg + " (CI is set: install nvidia-cuda-nvrtc-cu12)")
        pytest.skip(msg)


def _compile_cases(dim, scheme):
    """Per dimension and scheme: three kernels (a Latin square over base and order, so
    the three dimensions together cover all nine) with AV and AC on, float64; then, with
    the first of them, the other AV/AC switches in float64 and on/on, off/off in float32.
    With CONFIG_CASES and the grid variants about 70 modules: 20-30 s on two cores."""
    kernels = [f"{base}O{2 * ((i + dim) % 3) + 2}" for i, base in enumerate(("C2", "C4", "C6"))]
    cases = [(k, True, True, "float64") for k in kernels]
    cases += [(kernels[0], av, ac, "float64") for av, ac in ((True, False), (False, True),
                                                            (False, False))]
    cases += [(kernels[0], True, True, "float32"), (kernels[0], False, False, "float32")]
    cases += [(kernels[1], True, True, "mixed"), (kernels[2], False, False, "mixed")]
    return cases


CONFIG_CASES = [dict(av_kernel="base"), dict(df_norm="moment"),
                dict(av_kernel="base", df_norm="moment")]


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("scheme", SCHEMES)
def test_nvrtc_compiles(dim, scheme):
    _need_nvrtc()
    for kernel, av, ac, dt in _compile_cases(dim, scheme):
        srcs = gpu.compile_sources(dim, kernel, scheme, av, ac, dt, arch="sm_90")
        assert set(srcs) == {"grid", "density", "rhs", "step"}
        assert f"#define DIM {dim}" in srcs["rhs"]
    # the other grid and neighbour-walk variants, the av_kernel / df_norm options
    gpu.compile_sources(dim, "C4O4", scheme, True, True, "float64", arch="sm_90", nsub=1,
                        compact=True)
    for over in CONFIG_CASES if scheme == "DF" else CONFIG_CASES[:1]:
        gpu.compile_sources(dim, "C6O6", scheme, True, True, "float64", arch="sm_90", **over)


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("scheme", SCHEMES)
def test_nvrtc_compiles_av_switch(dim, scheme):
    """av_switch = balsara (AV_SWITCH 1: div v and curl v in both density kernels, the
    switched Pi_ab in the rhs): the Latin square's three kernels of _compile_cases (all
    nine kernels over the three dimensions; the switch's code depends on DIM and the
    base kernel) fixed and adaptive H, float64 and float32, with av_kernel base and
    same; the switch off is every other compile test."""
    _need_nvrtc()
    kernels = sorted({k for k, *_ in _compile_cases(dim, scheme)})
    for kernel in kernels:
        for adaptive in (False, True):
            srcs = gpu.compile_sources(dim, kernel, scheme, True, True, "float64",
                                       arch="sm_90", av_kernel="base", adaptive=adaptive,
                                       av_switch=True)
            assert "#define AV_SWITCH 1" in srcs["density"] and "#define AV_SWITCH 1" in srcs["rhs"]
    gpu.compile_sources(dim, kernels[0], scheme, True, True, "float32", arch="sm_90",
                        av_switch=True)
    gpu.compile_sources(dim, kernels[1], scheme, True, False, "float64", arch="sm_90",
                        av_kernel="same", av_switch=True, nsub=1, compact=True)
    off = gpu.build_sources(dim, kernels[0], scheme, True, True)
    assert "#define AV_SWITCH 0" in off["density"] and "#define AV_SWITCH 0" in off["rhs"]


def test_every_kernel_dim_scheme_is_compiled():
    seen = {(s, k) for d in (1, 2, 3) for s in SCHEMES for k, *_ in _compile_cases(d, s)}
    assert len(seen) == 2 * 9
    flags = {(av, ac, dt) for d in (1, 2, 3) for s in SCHEMES for _, av, ac, dt in _compile_cases(d, s)}
    assert len(flags) == 8


def test_sources_take_coefficients_from_kernels():
    k = get_kernel("C6O6", 3)
    n, _, qc, gc = k.packed()
    src = gpu.build_sources(3, "C6O6", "DF", True, True)["rhs"]
    assert f"#define KERNEL_N {n}" in src
    assert f"R({float(qc[-1])!r})" in src and f"R({float(gc[0])!r})" in src


def test_compile_error_carries_the_log():
    _need_nvrtc()
    with pytest.raises(gpu.NVRTCCompileError, match="error"):
        gpu._nvrtc_compile("extern \"C\" __global__ void k() { undefined_thing(); }", "bad.cu",
                           ("--gpu-architecture=sm_90",))


# -- (b) on a GPU ---------------------------------------------------------------------------
def _has_gpu():
    try:
        return bool(cupy.cuda.is_available())
    except Exception:
        return False


def needs_gpu(test):
    """Marker ``gpu`` (pyproject) and a clean skip without a device."""
    return pytest.mark.gpu(pytest.mark.skipif(not _has_gpu(), reason="needs a CUDA device")(test))

# random sets: (n, H) per dimension, about 40 / 50 / 70 neighbours
CLOUDS = {1: (400, 0.05), 2: (1500, 0.1), 3: (3000, 0.18)}


def random_set(dim, seed, h_scale=1.0):
    """Uniform random positions in the periodic unit box, random v, m, e; 5% of the
    particles FROZEN; halos from the domain (periodic images), H = h_scale x CLOUDS'."""
    n, H = CLOUDS[dim]
    H *= h_scale
    rng = np.random.default_rng(seed)
    ps = ParticleSet(dim, x=rng.uniform(0, 1, (n, dim)), v=rng.normal(0, 0.5, (n, dim)),
                     m=rng.uniform(0.5, 1.5, n) / n, e=rng.uniform(1.0, 3.0, n))
    frozen = rng.uniform(size=n) < 0.05
    ps.kind[frozen] = FROZEN
    ps.rho[:] = rng.uniform(0.8, 1.2, n)  # frozen particles keep theirs
    dom = Domain(SerialComm(), dim, np.zeros(dim), np.ones(dim), (True,) * dim, H)
    dom.exchange_halos(ps)
    return ps, dom, H


def _rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert np.isfinite(b).all()
    scale = np.abs(b).max()
    return float(np.abs(a - b).max() / scale) if scale > 0 else float(np.abs(a).max())


def _run_both(dim, kernel, scheme, seed, ps_dom=None, cfg_over=None, **opts):
    """CPU and GPU (options ``opts``) on copies of one set: density + eos compared on
    their own; the rhs compared on identical inputs (the CPU's rho, p, c, halos
    refreshed). Errors are max |gpu - cpu| / max |cpu| per field. DF divides its sums by
    S_a, which with the order-4 and -6 kernels comes near 0 for a few particles of a
    random set, and 1/S_a then amplifies the rounding of S_a (seen: 7.6e-13 in 3D
    C4O6, 4e-16 with C2O2): dv and de of DF are compared as S_a dv and S_a de (the
    sums before that division); the plain errors are reported as dv_plain, de_plain."""
    ps0, dom, H = ps_dom or random_set(dim, seed)
    cfg = make_cfg(kernel=kernel, scheme=scheme, H=H, av=True, ac=True, alpha=1.0,
                   alpha_tc=0.5, **(cfg_over or {}))
    k = get_kernel(kernel, dim)
    cpu = CPUBackend(k, cfg)
    dev = gpu.GPUBackend(k, cfg, **opts)
    pc, pg = copy.deepcopy(ps0), copy.deepcopy(ps0)
    for b, ps in ((cpu, pc), (dev, pg)):
        b.neighbours(ps)
        b.density(ps)
        b.eos(ps)
        b.av_switch_factor(ps)  # av_switch: av_s from div v, curl v (else a no-op)
    err = {f: _rel(getattr(pg, f)[: pg.n_owned], getattr(pc, f)[: pc.n_owned])
           for f in FIELDS_DENSITY + ("av_s",)}
    if cpu.av_switch:
        err["div"] = _rel(dev.div.get(), cpu.div)
        err["curl"] = _rel(dev.curl.get(), cpu.curl)
    dom.update_halos(pc, ("rho", "p", "c", "av_s"))
    for f in ("rho", "p", "c", "av_s"):
        getattr(pg, f)[:] = getattr(pc, f)
    dc, dg = cpu.rhs(pc), dev.rhs(pg)
    assert set(dg) == set(dc)
    for f in dc:
        err[f] = _rel(dg[f], dc[f])
    n = pc.n_owned
    gdv, cdv, gde, cde = pg.dv[:n], pc.dv[:n], pg.de[:n], pc.de[:n]
    err["dv_plain"] = _rel(gdv, cdv)
    err["de_plain"] = _rel(gde, cde)
    if scheme == "DF":
        err["dv"] = _rel(gdv * dg["S"][:, None], cdv * dc["S"][:, None])
        err["de"] = _rel(gde * dg["S"], cde * dc["S"])
    else:
        err["dv"], err["de"] = err["dv_plain"], err["de_plain"]
    return err, cpu, dev, pc


def _checked(err, tol):
    """The fields whose error is not below their tolerance (a field without one must be
    exact: e.g. av_s and the fallback flags where the switch and the fallback are off)."""
    return {f: v for f, v in err.items()
            if not f.endswith("_plain") and not (v == 0.0 or v < tol.get(f, 0.0))}


@needs_gpu
@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("scheme", SCHEMES)
def test_float64_matches_numba(dim, scheme):
    """Default options (nsub = 2, fused multiply-adds), every kernel."""
    worst = {}
    for i, kernel in enumerate(KERNELS):
        err, *_ = _run_both(dim, kernel, scheme, seed=100 * dim + i)
        REPORT[f"float64 {dim}D {scheme} {kernel}"] = err
        for f, v in err.items():
            worst[f] = max(worst.get(f, 0.0), v)
        bad = _checked(err, dict.fromkeys(err, FLOAT64_TOL))
        assert not bad, (kernel, bad)
    REPORT[f"float64 {dim}D {scheme} worst"] = worst


@needs_gpu
@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("scheme", SCHEMES)
def test_bitwise_with_cpu_order(dim, scheme):
    """nsub = 1 (the numba grid, so the same summation order) and no fused multiply-add:
    every operation is the numba loop's, and the results are bit-identical."""
    for kernel in ("C2O2", "C4O6", "C6O4"):
        err, *_ = _run_both(dim, kernel, scheme, seed=30 + dim, nsub=1, fmad=False)
        REPORT[f"bitwise {dim}D {scheme} {kernel}"] = err
        assert max(err.values()) == 0.0, (kernel, err)


VARIANTS = {
    "cpu grid": dict(nsub=1),
    "compact walk": dict(compact=True),
    "cpu grid, compact walk": dict(nsub=1, compact=True),
    "maxrreg 80": dict(maxrreg=80),
    "maxrreg 128": dict(maxrreg=128),
    "three cells per H": dict(nsub=3),
}


@needs_gpu
@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_variants_match_numba(variant, dim):
    """The other grid and neighbour-walk variants give the same sums to rounding."""
    for scheme in SCHEMES:
        err, *_ = _run_both(dim, "C6O4", scheme, seed=9, **VARIANTS[variant])
        REPORT[f"{variant} {dim}D {scheme}"] = err
        bad = _checked(err, dict.fromkeys(err, FLOAT64_TOL))
        assert not bad, (scheme, bad)


CONFIG_OPTIONS = {
    "KD av_kernel=base": ("KD", dict(av_kernel="base")),
    "DF av_kernel=base": ("DF", dict(av_kernel="base")),
    "DF df_norm=moment eps_df s_floor": ("DF", dict(df_norm="moment", eps_df=0.01,
                                                    s_floor=0.5)),
    "DF eps_df s_floor": ("DF", dict(eps_df=0.05, s_floor=0.5)),
}


@needs_gpu
@pytest.mark.parametrize("option", list(CONFIG_OPTIONS))
@pytest.mark.parametrize("dim", [1, 3])
def test_config_options_match_numba(option, dim):
    """av_kernel = base, df_norm = moment and the DF regularisations, high-order kernel."""
    scheme, over = CONFIG_OPTIONS[option]
    err, *_ = _run_both(dim, "C4O6", scheme, seed=13, cfg_over=over)
    REPORT[f"{option} {dim}D"] = err
    bad = _checked(err, dict.fromkeys(err, FLOAT64_TOL))
    assert not bad, bad


@needs_gpu
@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("scheme", SCHEMES)
def test_float32_within_tolerance(dim, scheme):
    """float32 against numba's float64. DF's per-particle KD fallback is a threshold
    decision (a pressure ratio, S_a / rho_a) that float32 rounding flips for particles
    at the threshold of a random set (seen on an H100: 3 failures with it on), so it is
    off here; its branch is compared in float64 by every other test."""
    tol = FLOAT32_TOL[scheme]
    for kernel in ("C2O2", "C4O4", "C6O6"):
        err, *_ = _run_both(dim, kernel, scheme, seed=7 * dim, dtype="float32",
                            cfg_over={"df_kd_jump": 0.0, "df_kd_s": 0.0})
        REPORT[f"float32 {dim}D {scheme} {kernel}"] = err
        bad = _checked(err, tol)
        assert not bad, (kernel, bad)


def _loop_f64_arith(ptx, entry):
    """f64 multiplies, fmas, divisions, reciprocals and square roots inside the loops
    (backward branches) of one kernel's PTX: what the pair bodies must not have in
    mixed mode (differences and accumulations are add / sub)."""
    import re
    part = re.split(r"(?=\.visible \.entry )", ptx)
    body = next(b for b in part[1:] if re.match(rf"\.visible \.entry {entry}\b", b))
    lines = [ln.strip() for ln in body.splitlines()]
    labels = {ln[:-1]: i for i, ln in enumerate(lines) if re.match(r"^\$L__\w+:$", ln)}
    inloop = [False] * len(lines)
    for i, ln in enumerate(lines):
        m = re.search(r"bra(?:\.uni)?\s+(\$L__\w+);", ln)
        if m and labels.get(m.group(1), len(lines)) < i:
            for k in range(labels[m.group(1)], i + 1):
                inloop[k] = True
    return [ln for ln, inside in zip(lines, inloop) if inside
            and re.match(r"^(?:@!?%\w+\s+)?(mul|fma|div|rcp|sqrt)[\w.]*\.f64\s", ln)]


def test_mixed_sources_keep_sums_and_records_float64():
    """dtype = mixed: sorted records and sums double, the pair arithmetic float (the
    other dtypes have one type for both); in the PTX of the mixed pair loops (rhs KD
    and DF, fixed and adaptive H, the fixed-H density) no f64 multiply, fma, division
    or square root is left, where the float64 loops are full of them (the control)."""
    _need_nvrtc()
    from cupy.cuda import nvrtc
    for dt, (real, preal) in {"float64": ("double", "double"), "float32": ("float", "float"),
                              "mixed": ("double", "float")}.items():
        src = gpu.build_sources(3, "C4O4", "DF", True, True, dt)["rhs"]
        assert f"typedef {real} real;" in src and f"typedef {preal} preal;" in src
    with pytest.raises(ValueError, match="allowed: float64, float32, mixed"):
        gpu.build_sources(3, "C4O4", "DF", True, True, "half")

    def ptx(src):
        prog = nvrtc.createProgram(src, "m.cu", (), ())
        nvrtc.compileProgram(prog, gpu.nvrtc_options() + ("--gpu-architecture=compute_90",))
        out = nvrtc.getPTX(prog)
        return out.decode() if isinstance(out, bytes) else out
    for scheme, entry in (("KD", "rhs_kd"), ("DF", "rhs_df")):
        for adaptive in (False, True):
            for dt in ("mixed", "float64"):
                srcs = gpu.build_sources(3, "C6O4", scheme, True, True, dt, adaptive=adaptive,
                                         av_kernel="base")
                left = _loop_f64_arith(ptx(srcs["rhs"]), entry)
                if dt == "mixed":
                    assert not left, (scheme, adaptive, left[:5])
                else:
                    assert len(left) > 20, (scheme, adaptive, len(left))
                if not adaptive:
                    dens = _loop_f64_arith(ptx(srcs["density"]), "density")
                    assert (not dens) if dt == "mixed" else len(dens) > 3, (dt, dens[:5])


@needs_gpu
@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("scheme", SCHEMES)
def test_mixed_within_1e6(dim, scheme):
    """gpu_dtype = mixed against numba's float64 within MIXED_TOL, fixed and adaptive H
    (DF's KD fallback off, as for float32: a threshold that a rounding flips)."""
    off = {"df_kd_jump": 0.0, "df_kd_s": 0.0}
    for i, kernel in enumerate(("C2O2", "C4O4", "C6O6")):
        err, *_ = _run_both(dim, kernel, scheme, seed=11 * dim + i, dtype="mixed",
                            cfg_over=off)
        REPORT[f"mixed {dim}D {scheme} {kernel}"] = err
        bad = _checked(err, dict.fromkeys(err, MIXED_TOL))
        assert not bad, (kernel, bad)
        # h_tol: the mixed closure's floor (psph.config.MIN_H_TOL; 1e-10 is below the
        # rounding of its sums, so its Newton steps would not get there)
        err = _run_both_adaptive(dim, kernel, scheme, seed=900 + 10 * dim + i,
                                 cfg_over={**off, "h_tol": 1e-7}, dtype="mixed")
        REPORT[f"mixed adaptive {dim}D {scheme} {kernel}"] = err
        bad = _checked(err, {**dict.fromkeys(err, MIXED_TOL), "zeta": MIXED_ZETA_TOL,
                             **dict.fromkeys(("rho", "p", "c"), MIXED_CLOSURE_TOL)})
        assert not bad, ("adaptive", kernel, bad)


@needs_gpu
def test_cupy_arrays_stay_on_device():
    """A ParticleSet holding cupy arrays: results land in its cupy arrays, equal to the
    numpy path."""
    ps0, dom, H = random_set(3, seed=11)
    cfg = make_cfg(kernel="C4O4", scheme="DF", H=H)
    dev = gpu.GPUBackend(get_kernel("C4O4", 3), cfg)
    ph, pd = copy.deepcopy(ps0), copy.deepcopy(ps0)
    pd.to(cupy)
    out = {}
    for ps in (ph, pd):
        dev.neighbours(ps)
        dev.density(ps)
        dev.eos(ps)
        out[id(ps)] = dev.rhs(ps)
    assert isinstance(pd.dv, cupy.ndarray) and isinstance(out[id(pd)]["S"], cupy.ndarray)
    np.testing.assert_array_equal(cupy.asnumpy(pd.rho), ph.rho)
    np.testing.assert_array_equal(cupy.asnumpy(pd.dv), ph.dv)
    np.testing.assert_array_equal(cupy.asnumpy(out[id(pd)]["vsig"]), out[id(ph)]["vsig"])


@needs_gpu
def test_grid_with_a_particle_far_away():
    """Two particles (a pair within H) 1e4 away on every axis: the bounding box holds
    1e15 cells of size H (int64 keys), the grid only O(N) entries, and the results
    still match the numba backend."""
    dim, n, H = 3, 2000, 0.1
    rng = np.random.default_rng(2)
    x = rng.uniform(0, 1, (n, dim))
    x[-2] = 1e4
    x[-1] = 1e4 + 0.03
    ps = ParticleSet(dim, x=x, v=rng.normal(0, 0.5, (n, dim)), m=np.full(n, 1.0 / n),
                     e=rng.uniform(1.0, 3.0, n))
    dom = Domain(SerialComm(), dim, np.full(dim, -np.inf), np.full(dim, np.inf), (False,) * dim, H)
    dom.exchange_halos(ps)
    err, cpu, dev, pc = _run_both(dim, "C4O4", "DF", 0, ps_dom=(ps, dom, H))
    assert not _checked(err, dict.fromkeys(err, FLOAT64_TOL)), err
    g = dev.grid
    assert g.n_cells <= n and g.ranges.shape == (g.n_cells, dev.nrows, 2)
    # order (int64), cell number (int32) per particle, 2 int32 per row of occupied cells
    assert g.ranges.nbytes + g.scell.nbytes + g.order.nbytes <= (12 + 8 * dev.nrows) * n
    k = get_kernel("C4O4", 3)
    assert pc.rho[n - 1] == pytest.approx((k.w0(H) + k.w(0.03 * 3 ** 0.5, H)) / n)
    assert dev.grid.mean_neighbours(pc) == cpu.grid.mean_neighbours(pc, H)
    REPORT["far particle 3D DF C4O4"] = err


@needs_gpu
def test_mean_neighbours_matches_cpu():
    ps0, dom, H = random_set(2, seed=3)
    cfg = make_cfg(kernel="C4O4", scheme="KD", H=H)
    k = get_kernel("C4O4", 2)
    cpu, dev = CPUBackend(k, cfg), gpu.GPUBackend(k, cfg)
    cpu.neighbours(ps0)
    dev.neighbours(ps0)
    assert dev.grid.mean_neighbours(ps0) == cpu.grid.mean_neighbours(ps0, H)


# -- adaptive support radii (h_mode = adaptive) ----------------------------------------
#: target neighbours of the random sets (H 1.6 x CLOUDS'): H_a about 0.2 / 0.4 / 0.6 of
#: the set's H, so the halos (H wide) cover every H_a, sparse spots included; 3D
#: above the C6 self term (n_ngb > 28.4)
ADAPTIVE_NGB = {1: 12.0, 2: 20.0, 3: 60.0}
LAST_GRID = {}  # the GPU grid of the last _run_both_adaptive (its neighbour lists)


def _run_both_adaptive(dim, kernel, scheme, seed, grow=0.0, cpu_opts=None, cfg_over=None,
                       **opts):
    """CPU and GPU on copies of one random set in adaptive mode: the closure (H, rho,
    zeta compared on their own), then the rhs on identical inputs (the CPU's rho, p, c,
    H, zeta, halos refreshed). The search radius is the set's H; ``grow`` > 0 bounds
    each H_a by grow x its start. ``cpu_opts``: run a second GPU backend with these
    options in place of the numba one."""
    ps0, dom, H = random_set(dim, seed, h_scale=1.6)
    cfg = make_cfg(kernel=kernel, scheme=scheme, H=H, av=True, ac=True, alpha=1.0,
                   alpha_tc=0.5, h_mode="adaptive", n_ngb=ADAPTIVE_NGB[dim],
                   h_iter_max=50, h_grow=1.25, cpu_trim=False,  # numba in the GPU's order
                   **{"h_tol": 1e-10, **(cfg_over or {})})
    ps0.H[:] = 0.5 * H
    k = get_kernel(kernel, dim)
    cpu = CPUBackend(k, cfg) if cpu_opts is None else gpu.GPUBackend(k, cfg, **cpu_opts)
    dev = gpu.GPUBackend(k, cfg, **opts)
    pc, pg = copy.deepcopy(ps0), copy.deepcopy(ps0)
    st = {}
    for name, b, ps in (("cpu", cpu, pc), ("gpu", dev, pg)):
        b.neighbours(ps, H, grow)
        st[name] = b.density(ps)
        b.eos(ps)
        b.av_switch_factor(ps)  # a no-op without av_switch
    LAST_GRID["gpu"] = dev.grid
    LAST_GRID["run"] = (dev, copy.deepcopy(ps0), H, grow)
    assert (st["cpu"]["status"] == 0).all() and (st["gpu"]["status"] == 0).all()
    n = pc.n_owned
    fields = ("rho", "p", "c", "H", "zeta", "av_s")
    err = {f: _rel(getattr(pg, f)[:n], getattr(pc, f)[:n]) for f in fields}
    if getattr(cpu, "av_switch", False) and isinstance(cpu, CPUBackend):
        err["div"] = _rel(dev.div.get(), cpu.div)
        err["curl"] = _rel(dev.curl.get(), cpu.curl)
    dom.update_halos(pc, fields)
    for f in fields:
        getattr(pg, f)[:] = getattr(pc, f)
    dc, dg = cpu.rhs(pc), dev.rhs(pg)
    for f in dc:
        err[f] = _rel(dg[f], dc[f])
    gdv, cdv, gde, cde = pg.dv[:n], pc.dv[:n], pg.de[:n], pc.de[:n]
    err["dv_plain"], err["de_plain"] = _rel(gdv, cdv), _rel(gde, cde)
    if scheme == "DF":  # as in _run_both: the sums before the division by S_a
        err["dv"] = _rel(gdv * dg["S"][:, None], cdv * dc["S"][:, None])
        err["de"] = _rel(gde * dg["S"], cde * dc["S"])
    else:
        err["dv"], err["de"] = err["dv_plain"], err["de_plain"]
    return err


@needs_gpu
@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("scheme", SCHEMES)
def test_adaptive_matches_numba(dim, scheme):
    """h_mode = adaptive, default GPU options, every kernel: H_a, rho, zeta and the rhs
    agree with numba to rounding (the closure's H_a may differ by the rounding of its
    sums, amplified at most by the Newton step's tolerance h_tol = 1e-10)."""
    for i, kernel in enumerate(KERNELS):
        err = _run_both_adaptive(dim, kernel, scheme, seed=500 + 10 * dim + i)
        REPORT[f"adaptive {dim}D {scheme} {kernel}"] = err
        bad = _checked(err, dict.fromkeys(err, FLOAT64_TOL))
        assert not bad, (kernel, bad)


@needs_gpu
@pytest.mark.parametrize("dim", [1, 3])
@pytest.mark.parametrize("scheme", SCHEMES)
def test_adaptive_bitwise_with_cpu_order(dim, scheme):
    """nsub = 1, no fused multiply-add: the adaptive closure and rhs are the numba
    loops operation for operation, so bit-identical."""
    for kernel in ("C2O2", "C4O4", "C6O6"):
        err = _run_both_adaptive(dim, kernel, scheme, seed=70 + dim, nsub=1, fmad=False)
        REPORT[f"adaptive bitwise {dim}D {scheme} {kernel}"] = err
        assert max(err.values()) == 0.0, (kernel, err)


@needs_gpu
@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("scheme", SCHEMES)
def test_adaptive_lists_grow_match_numba(dim, scheme):
    """Per-particle bracket tops (grow = 1.7: every root below its top) on both
    backends: the closure's lists hold r < max(top_a, top_b) and are used; GPU equals
    numba to rounding, and bit for bit with nsub = 1 and fmad off. The first capacity
    is a guess (2 n_ngb grow^d: these sets start at H_a = H / 2, far above their root,
    so in 1D a fifth of the lists overflow and walk the grid); the next evaluation's
    capacity follows the longest list, so the same set evaluated again fits every list."""
    for i, kernel in enumerate(("C2O2", "C4O4", "C6O6")):
        err = _run_both_adaptive(dim, kernel, scheme, seed=900 + 10 * dim + i, grow=1.7,
                                 lists=True)
        REPORT[f"adaptive lists grow {dim}D {scheme} {kernel}"] = err
        g = LAST_GRID["gpu"]
        assert g.K > 0
        used = ((g.lcount >= 0) & (g.lcount <= g.K)).sum()
        assert int(used) >= 0.5 * g.n_owned, (int(used), g.n_owned, g.K)
        dev, pg, H, grow = LAST_GRID["run"]
        dev.neighbours(pg, H, grow)
        dev.density(pg)
        g2 = dev.grid
        lc = cupy.asnumpy(g2.lcount)  # -1: not an active owned particle
        assert g2.K >= lc.max() and (lc >= 0).sum() >= 0.9 * g2.n_owned, (g2.K, int(lc.max()))
        bad = _checked(err, dict.fromkeys(err, FLOAT64_TOL))
        assert not bad, (kernel, bad)
        err = _run_both_adaptive(dim, kernel, scheme, seed=900 + 10 * dim + i, grow=1.7,
                                 nsub=1, fmad=False, lists=True)
        assert max(err.values()) == 0.0, (kernel, err)


@needs_gpu
@pytest.mark.parametrize("dim", [1, 3])
@pytest.mark.parametrize("scheme", SCHEMES)
@pytest.mark.parametrize("cap", [None, 8, 40])
def test_adaptive_lists_equal_grid_walk(dim, scheme, cap):
    """The lists change which loop finds the pairs, not the sums: GPU with lists (their
    own capacity, or a capacity of 8 / 40 that most / some lists overflow, so those
    particles walk the grid) is bit-identical to GPU without lists."""
    for grow in (0.0, 1.7):
        err = _run_both_adaptive(dim, "C4O4", scheme, seed=950 + dim, grow=grow,
                                 cpu_opts={"lists": False}, lists=True, list_cap=cap)
        g = LAST_GRID["gpu"]
        assert g.K == (cap or g.K) and g.K > 0
        assert max(err.values()) == 0.0, (grow, err)


@needs_gpu
@pytest.mark.parametrize("dim", [1, 3])
@pytest.mark.parametrize("scheme", SCHEMES)
def test_adaptive_split_equals_one_launch(dim, scheme):
    """gpu_split: the closure's first pass over all particles, then its later passes
    over the pending ones (compacted) gives bit for bit what one launch gives (H, rho,
    zeta, iterations), with and without lists and bracket tops; these sets start
    at H_a = H / 2, so every closure is pending after its first pass."""
    for kernel in ("C2O2", "C6O4"):
        for grow, lists in ((0.0, False), (1.7, True)):
            err = _run_both_adaptive(dim, kernel, scheme, seed=980 + dim, grow=grow,
                                     cpu_opts={"split": False, "lists": lists},
                                     split=True, lists=lists)
            assert max(err.values()) == 0.0, (kernel, grow, err)
    dev, ps, H, grow = LAST_GRID["run"]
    assert dev.split
    dev.neighbours(ps, H, grow)
    assert np.asarray(dev.density(ps)["iters"]).max() > 1


@needs_gpu
@pytest.mark.parametrize("scheme", SCHEMES)
def test_adaptive_three_cells_per_h(scheme):
    """gpu_nsub = 3 in adaptive mode (cells of h_search / 3, lists and bracket tops on):
    the same sums as numba to rounding."""
    for dim in (2, 3):
        err = _run_both_adaptive(dim, "C6O4", scheme, seed=995 + dim, grow=1.7, nsub=3,
                                 lists=True)
        bad = _checked(err, dict.fromkeys(err, FLOAT64_TOL))
        assert not bad, (dim, bad)


def test_adaptive_sources_compile():
    """The adaptive variants compile with NVRTC (no device needed)."""
    _need_nvrtc()
    for dim in (1, 2, 3):
        for scheme in SCHEMES:
            for kernel in ("C2O2", "C6O4"):
                gpu.compile_sources(dim, kernel, scheme, True, True, "float64", adaptive=True)
                gpu.compile_sources(dim, kernel, scheme, True, True, "float32", adaptive=True,
                                    av_kernel="base")
                gpu.compile_sources(dim, kernel, scheme, True, True, "mixed", adaptive=True,
                                    av_kernel="base", av_switch=kernel == "C6O4")


# -- the per-particle AV switch (av_switch = balsara) -----------------------------------
SWITCH = dict(av_switch="balsara", alpha_min=0.05, av_switch_eps=0.05, av_kernel="base")


@needs_gpu
@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("scheme", SCHEMES)
def test_av_switch_matches_numba(dim, scheme):
    """av_switch = balsara: div v, |curl v| (density pass), av_s and the switched rhs
    agree with numba to rounding, fixed and adaptive H; bit-identical with nsub = 1 and
    fmad off (the same operations in the same order)."""
    for i, kernel in enumerate(("C2O2", "C4O4", "C6O6")):
        err, cpu, *_ = _run_both(dim, kernel, scheme, seed=300 + 10 * dim + i, cfg_over=SWITCH)
        assert cpu.av_switch and {"div", "curl", "av_s"} <= set(err)
        REPORT[f"av_switch {dim}D {scheme} {kernel}"] = err
        bad = _checked(err, dict.fromkeys(err, FLOAT64_TOL))
        assert not bad, (kernel, bad)
        err, *_ = _run_both(dim, kernel, scheme, seed=300 + 10 * dim + i, cfg_over=SWITCH,
                            nsub=1, fmad=False)
        assert max(err.values()) == 0.0, (kernel, err)
        err = _run_both_adaptive(dim, kernel, scheme, seed=600 + 10 * dim + i, cfg_over=SWITCH)
        REPORT[f"av_switch adaptive {dim}D {scheme} {kernel}"] = err
        assert {"div", "curl", "av_s"} <= set(err)
        bad = _checked(err, dict.fromkeys(err, FLOAT64_TOL))
        assert not bad, (kernel, bad)
        err = _run_both_adaptive(dim, kernel, scheme, seed=600 + 10 * dim + i, cfg_over=SWITCH,
                                 nsub=1, fmad=False)
        assert max(err.values()) == 0.0, (kernel, err)
