"""Whole-driver runs on the GPU backend against the numba backend (skipped cleanly
without a CUDA device: psph.backends.gpu_available()).

tests/test_gpu.py compares single evaluations (density, EOS, right-hand sides); here the
whole time loop runs on the device (neighbour grid, integrator, halos, snapshots):
  * sod (default setup, KD and DF C4O4, 2000 steps) on --backend gpu vs cpu: the L1
    errors agree to 1e-11 relative (F64_METRIC_TOL; up to 1.4e-12 measured on an H100)
    and the particles,
    matched by id, to 1e-9 of each field's largest value (float64 rounding differences of
    the device's fused multiply-adds and sum order, 1e-16 per operation, grown over 2000
    steps through the shock's viscosity; a bug gives differences of order 1);
  * a small sphere (3D, open boundaries, the vacuum edge), fixed and adaptive H: the
    same tolerances;
  * restart on the GPU: a run stopped half-way and restarted gives bit-identical
    particles (the snapshot holds the integrator's state; the same kernels run);
  * 2 MPI ranks sharing one GPU (marker mpi: ``mpiexec -n 2 python -m pytest --with-mpi
    -m mpi tests/test_gpu_driver.py``): equal to one GPU rank by id to 1e-12;
  * float32 (gpu_dtype = float32), KD: the Sod L1 errors within 1 % of float64 and the
    contact overshoot within 0.01 (float32 rounds at 6e-8; a 1 % change of an L1 error
    is below the tables' 3 digits, and a float32 bug, e.g. positions cast to float32
    (1e-7 of the box, 1e-4 of a particle spacing), changes them by far more);
  * mixed (gpu_dtype = mixed), KD and DF: the Sod L1 errors within 1e-3 relative of
    float64. One evaluation agrees to 1e-6 (tests/test_gpu.py); over 2000 steps through
    the shock differences grow about 1e4-fold (float64's 1e-16 rounding gives 1.4e-12
    above), so the pair terms' 6e-8 are expected to give ~6e-4; a sum or difference
    kept in float32 gives float32's percent-level changes.
Every run here has mood = false (the GPU backend has no a posteriori fallback: the CPU
side runs what the GPU runs). Every measured difference goes to $PSPH_GPU_REPORT_DRIVER (JSON) when it is set
(tools/gpu_check.sh prints them).
"""
import json
import os

import numpy as np
import pytest

from psph.backends import gpu_available

pytestmark = [pytest.mark.gpu,
              pytest.mark.skipif(not gpu_available(), reason="needs CuPy and a CUDA device")]

REPORT = {}
# whole runs: rounding differences (fused multiply-adds, another summation order) grow
# over the 2000 sod steps through the shock; measured on an H100 up to 1.4e-12 (adaptive
# KD sod L1_rho), so 1e-11 is rounding, far below any physics difference (>= 1e-6)
F64_METRIC_TOL = 1e-11
F64_PARTICLE_TOL = 1e-9


@pytest.fixture(scope="module", autouse=True)
def _report():
    yield
    path = os.environ.get("PSPH_GPU_REPORT_DRIVER")
    if path and REPORT:
        old = {}
        if os.path.exists(path):
            with open(path) as fh:
                old = json.load(fh)
        with open(path, "w") as fh:
            json.dump({**old, **REPORT}, fh, indent=1, sort_keys=True)


def simulate(scene, backend, comm=None, **sets):
    from psph.config import resolve
    from psph.driver import Simulation
    from psph.scenes import get_scene
    cls = get_scene(scene)
    # mood = false on both backends: the a posteriori fallback is the CPU backend's only
    # (the GPU run logs "mood: off"), so the CPU side runs what the GPU runs
    cfg = resolve(cls, {}, {"progress": "false", "mood": "false",
                            **{k: str(v) for k, v in sets.items()}})
    sim = Simulation(cls(cfg), cfg, comm=comm, backend=backend)
    summary = sim.run()
    ps = sim.ps.host_copy()
    n = ps.n_owned
    fields = {k: np.array(getattr(ps, k)[:n]) for k in ("id", "x", "v", "rho", "e", "p")}
    return summary, fields


def by_id(fields):
    o = np.argsort(fields["id"])
    return {k: v[o] for k, v in fields.items()}


def particle_diff(a, b):
    """max |a - b| / max |b| per field, particles matched by id."""
    a, b = by_id(a), by_id(b)
    np.testing.assert_array_equal(a["id"], b["id"])
    out = {}
    for k in ("x", "v", "rho", "e", "p"):
        scale = np.abs(b[k]).max()
        out[k] = float(np.abs(a[k] - b[k]).max() / scale) if scale > 0 else float(np.abs(a[k]).max())
    return out


def metric_diff(ma, mb, keys):
    return {k: abs(ma[k] - mb[k]) / abs(mb[k]) for k in keys
            if isinstance(mb.get(k), (int, float)) and mb[k] != 0}


SOD_KEYS = ("L1_rho", "L1_v", "L1_p", "L1_e", "contact_p_overshoot")


@pytest.mark.parametrize("scheme", ["KD", "DF"])
def test_sod_gpu_equals_cpu(scheme):
    sg, fg = simulate("sod", "gpu", scheme=scheme)
    sc, fc = simulate("sod", "cpu", scheme=scheme)
    assert sg["backend"] == "gpu" and sc["backend"] == "cpu"
    assert sg["failed"] is None and sg["steps"] == sc["steps"]
    md = metric_diff(sg["metrics"], sc["metrics"], SOD_KEYS)
    pd = particle_diff(fg, fc)
    REPORT[f"driver sod {scheme} float64"] = {"metrics": md, "particles": pd}
    assert max(md.values()) < F64_METRIC_TOL, md
    assert max(pd.values()) < F64_PARTICLE_TOL, pd


# dt above the Courant step: the device path's time step limits bind (steps asserted)
SPHERE = dict(n_particles=4000, t_end=0.2, kernel="C4O2", scheme="KD", dt=0.1)
SPHERE_KEYS = ("R_sph_rel_err", "L1_vr_rel", "L1_rho_rel_xi08")


def _h_modes():
    from psph.config import declared
    from psph.scenes import get_scene
    p = declared(get_scene("sphere")).get("h_mode")
    return list(p.choices) if p is not None and p.choices else ["fixed"]


@pytest.mark.parametrize("h_mode", _h_modes())
def test_small_sphere_gpu_equals_cpu(h_mode):
    extra = {} if _h_modes() == ["fixed"] else {"h_mode": h_mode}
    sg, fg = simulate("sphere", "gpu", **SPHERE, **extra)
    sc, fc = simulate("sphere", "cpu", **SPHERE, **extra)
    assert sg["failed"] is None and sg["steps"] == sc["steps"]
    assert sc["steps"] >= 3 * SPHERE["t_end"] / SPHERE["dt"], sc["steps"]  # Courant-limited
    md = metric_diff(sg["metrics"], sc["metrics"], SPHERE_KEYS)
    pd = particle_diff(fg, fc)
    REPORT[f"driver sphere {h_mode} float64"] = {"metrics": md, "particles": pd}
    assert max(md.values()) < F64_METRIC_TOL, md
    assert max(pd.values()) < F64_PARTICLE_TOL, pd


RESTART_SOD = ["--set", "progress=false", "--set", "scheme=KD", "--set", "n_sph=500",
               "--set", "H=0.06", "--set", "dt=4e-4", "--backend", "gpu"]


@pytest.mark.parametrize("integrator", ["leapfrog", "rk2"])
def test_restart_on_gpu_is_bit_identical(tmp_path, integrator):
    from psph.io.snapshot import read_snapshot
    from psph.run import main
    full, half = tmp_path / "full", tmp_path / "half"
    opts = RESTART_SOD + ["--set", f"integrator={integrator}"]
    assert main(["sod", *opts, "--set", "t_end=0.016", "-o", str(full)]) == 0
    assert main(["sod", *opts, "--set", "t_end=0.008", "-o", str(half)]) == 0
    assert main(["--restart", str(half / "snap_0001.h5"), "--set", "t_end=0.016",
                 "--backend", "gpu"]) == 0
    a = read_snapshot(full / "snap_0001.h5")
    b = read_snapshot(half / "restart_1" / "snap_0002.h5")
    assert b["attrs"]["step"] == 40
    oa, ob = np.argsort(a["id"]), np.argsort(b["id"])
    worst = 0.0
    for k in ("x", "v", "e", "rho", "p", "dv", "de", "id"):
        worst = max(worst, float(np.abs(a[k][oa].astype(float) - b[k][ob].astype(float)).max()))
        np.testing.assert_array_equal(a[k][oa], b[k][ob], err_msg=k)
    REPORT[f"driver restart {integrator}"] = {"max_abs_diff": worst}


@pytest.mark.mpi(min_size=2)
def test_two_ranks_share_one_gpu():
    """Each rank takes device node_local_rank % device count: with one GPU both ranks
    share it; halos go through host memory. Equal to one GPU rank by id to 1e-12."""
    from psph.parallel.comm import MPIComm, SerialComm
    comm = MPIComm()
    sets = dict(t_end=0.02, scheme="DF", rebalance_every=7, rebalance_threshold=1.0)
    _, par = simulate("sod", "gpu", comm=comm, **sets)
    parts = comm.allgather(par)
    merged = {k: np.concatenate([p[k] for p in parts]) for k in par}
    _, ser = simulate("sod", "gpu", comm=SerialComm(), **sets)
    pd = particle_diff(merged, ser)
    if comm.rank == 0:
        REPORT[f"driver sod 2 ranks on one GPU (size {comm.size})"] = {"particles": pd}
    assert max(pd.values()) < 1e-12, pd


@pytest.mark.mpi(min_size=2)
@pytest.mark.parametrize("h_mode", ["fixed", "adaptive"])
def test_a_rank_without_particles(h_mode):
    """A rank that owns nothing (cuts moved past every particle) takes part in every
    collective of the device path (the grid's redo decision included: its own deferred
    grid values are none) and the run goes on; the particles equal one rank's."""
    from psph.config import resolve
    from psph.driver import Simulation
    from psph.parallel.comm import MPIComm, SerialComm
    from psph.scenes import get_scene
    cls = get_scene("sphere")

    def run(comm, cuts):
        cfg = resolve(cls, {}, {"progress": "false", "mood": "false", "n_particles": "300",
                                "t_end": "1", "snap_dt": "10", "h_mode": h_mode})
        sim = Simulation(cls(cfg), cfg, comm=comm, backend="gpu")
        if cuts:  # every particle to rank 0 at the next migration
            sim.domain.set_cuts(np.array([-np.inf] + [1e6] * (comm.size - 1) + [np.inf]))
        for _ in range(3):
            sim.step(sim.dt_next)
        ps = sim.ps.host_copy()
        n = ps.n_owned
        return {k: np.array(getattr(ps, k)[:n]) for k in ("id", "x", "v", "rho", "e", "p")}

    comm = MPIComm()
    par = run(comm, cuts=True)
    if comm.rank:
        assert len(par["id"]) == 0
    merged = {k: np.concatenate([p[k] for p in comm.allgather(par)]) for k in par}
    ser = run(SerialComm(), cuts=False)
    pd = particle_diff(merged, ser)
    assert max(pd.values()) < 1e-12, pd


@pytest.mark.mpi(min_size=2)
def test_grid_redo_on_two_ranks(monkeypatch):
    """Cell tables too small on rank 0 only: every rank redoes the evaluation with it
    (the halos are exchanged again), and the run equals one rank's to 1e-12."""
    from psph.backends.gpu import GPUBackend
    from psph.parallel.comm import MPIComm, SerialComm
    comm = MPIComm()
    real = GPUBackend._ncell_capacity
    monkeypatch.setattr(GPUBackend, "_ncell_capacity", lambda self, cell, n: (
        1 if comm.rank == 0 else real(self, cell, n)))
    sets = dict(SPHERE, h_mode="adaptive", t_end=0.1)
    s, par = simulate("sphere", "gpu", comm=comm, **sets)
    monkeypatch.undo()
    assert s["failed"] is None and s["grid_redos"] >= s["steps"]
    merged = {k: np.concatenate([p[k] for p in comm.allgather(par)]) for k in par}
    _, ser = simulate("sphere", "gpu", comm=SerialComm(), **sets)
    pd = particle_diff(merged, ser)
    assert max(pd.values()) < 1e-12, pd


def test_float32_within_tolerance():
    s32, _ = simulate("sod", "gpu", scheme="KD", gpu_dtype="float32")
    s64, _ = simulate("sod", "cpu", scheme="KD")
    assert s32["failed"] is None
    m32, m64 = s32["metrics"], s64["metrics"]
    md = metric_diff(m32, m64, ("L1_rho", "L1_v", "L1_p", "L1_e"))
    REPORT["driver sod KD float32"] = {"metrics": md}
    assert max(md.values()) < 0.01, md
    assert abs(m32["contact_p_overshoot"] - m64["contact_p_overshoot"]) < 0.01


@pytest.mark.parametrize("scheme", ["KD", "DF"])
def test_mixed_within_tolerance(scheme):
    # h_tol 1e-7 (the mixed floor): at the default 1e-5 the float32 rounding of the
    # closure's sums flips some particles' stopping step, which moves their H_a by up
    # to 1e-5 (a legitimate difference far above the pair arithmetic's 6e-8)
    sm, _ = simulate("sod", "gpu", scheme=scheme, gpu_dtype="mixed", h_tol=1e-7)
    s64, _ = simulate("sod", "cpu", scheme=scheme, h_tol=1e-7)
    assert sm["failed"] is None
    md = metric_diff(sm["metrics"], s64["metrics"], ("L1_rho", "L1_v", "L1_p", "L1_e"))
    REPORT[f"driver sod {scheme} mixed"] = {"metrics": md}
    assert max(md.values()) < 1e-3, md


def _gpu_sod(**sets):
    from psph.config import resolve
    from psph.driver import Simulation
    from psph.scenes import get_scene
    cls = get_scene("sod")
    cfg = resolve(cls, {}, {"progress": "false", "mood": "false", "n_sph": "400",
                            **{k: str(v) for k, v in sets.items()}})
    return Simulation(cls(cfg), cfg, backend="gpu")


@pytest.mark.parametrize("h_mode", ["adaptive", "fixed"])
def test_device_tail_equals_the_host_checks(h_mode):
    """The device path's end of an evaluation (one host read: state and rhs checks,
    fallback counters, the time step's reductions, the next search radius's H_a
    statistics) gives the host path's time step and failure messages."""
    import cupy
    from psph.driver import S_MIN_REL, SimulationFailure
    sim = _gpu_sod(scheme="DF", h_mode=h_mode, c_e=0.3, dt_mode="courant")
    assert sim.device_checks
    ps, n = sim.ps, sim.ps.n_owned
    rng = np.random.default_rng(3)
    ps.dv[:n] = cupy.asarray(rng.normal(size=(n, 1)))
    ps.de[:n] = cupy.asarray(rng.normal(size=n))
    diag = {"vsig": cupy.asarray(rng.uniform(0.5, 2.0, n)), "S": ps.rho[:n] * 0.5,
            "fallback": cupy.asarray((rng.uniform(size=n) < 0.3).astype(np.uint8))}
    # each limit in turn the one that binds (a lost or misread term gives cfg.dt)
    for scale_v, scale_a, ce in ((1e3, 1.0, 0.0), (1.0, 1e6, 0.0), (1.0, 1.0, 1e-6)):
        sim.cfg = sim.cfg.replace(c_e=ce)
        d = dict(diag, vsig=diag["vsig"] * scale_v)
        ps.dv[:n] *= scale_a
        sim._device_tail(d)
        assert sim.dt_next == sim._dt(d) < 0.5 * sim.cfg.dt, (scale_v, scale_a, ce)
        ps.dv[:n] /= scale_a
    sim.cfg = sim.cfg.replace(c_e=0.3)
    f0, e0 = sim.fallback_count, sim.fluid_evals
    sim._device_tail(diag)
    assert sim.dt_next == sim._dt(diag)
    fb = cupy.asnumpy(diag["fallback"])
    fluid = cupy.asnumpy(ps.kind[:n]) == 0
    assert sim.fallback_count - f0 == int(fb[fluid].sum()) and sim.fluid_evals - e0 == int(fluid.sum())
    if h_mode == "adaptive":
        # the sum is CuPy's (the host path's, _tail_parts_fused): numpy's pairwise sum
        # of the same values groups them otherwise (on an H100 one rounding apart)
        assert sim._h_local == (float(ps.H[:n].max()), float(ps.H[:n].sum()), n)
    else:
        assert sim._h_local is None
    i = int(np.flatnonzero(fluid)[5])
    bad = dict(diag, S=diag["S"].copy(), fallback=cupy.zeros(n, cupy.uint8))
    bad["S"][i] = 1e-3 * S_MIN_REL * ps.rho[i]
    msgs = []
    for check in (lambda: sim._device_tail(bad), lambda: sim._check_rhs(bad)):
        with pytest.raises(SimulationFailure, match="S_a = ") as exc:
            check()
        msgs.append(str(exc.value))
    assert msgs[0] == msgs[1]
    ps.p[i] = -1.0
    msgs = []
    for check in (lambda: sim._device_tail(diag), lambda: sim._check_state()):
        with pytest.raises(SimulationFailure, match="p = -1") as exc:
            check()
        msgs.append(str(exc.value))
    assert msgs[0] == msgs[1]


def _gpu_sim(scene, **sets):
    from psph.config import resolve
    from psph.driver import Simulation
    from psph.scenes import get_scene
    cls = get_scene(scene)
    cfg = resolve(cls, {}, {"progress": "false", "mood": "false",
                            **{k: str(v) for k, v in sets.items()}})
    return Simulation(cls(cfg), cfg, backend="gpu")


@pytest.mark.parametrize("scene", ["sod", "sphere"])
def test_fused_tail_equals_array_operations(scene):
    """GPUBackend.tail_fused (step.cu: the evaluation's checks, time-step reductions,
    closure counts, kept state and box terms in two kernels) against the same values
    from CuPy array operations (Simulation._tail_parts), on states with every kind of
    bad value (NaN, inf, rho, p, e <= 0, S_a = 0, S_a below S_MIN_REL rho, fallback
    rows, frozen rows, e going negative in the kick) and every switch: counts, maxima,
    minima, box terms and the kept v, e equal; the dt terms to two roundings (CuPy's
    sum(axis=1) may add |a|^2's terms in another order). Also with one block of
    threads (the grid-stride loop) and with frozen rows holding the largest vsig, |a|,
    with and without the density guard's flags (n_guard, and n_fluid with them alone). A
    slot read from the wrong
    place, a dropped condition or a swapped min/max fails. And the drift kernel
    against _leapfrog's array operations: equal."""
    import cupy
    from psph.config import resolve  # noqa: F401  (the sims below)
    sets = {"n_sph": 400} if scene == "sod" else {"n_particles": 2000}
    rng = np.random.default_rng(7)
    checked = 0
    for h_mode in ("adaptive", "fixed"):
        sim = _gpu_sim(scene, h_mode=h_mode, scheme="DF", **sets)
        assert sim.fused_tail
        warp, sms = sim.backend._tail_device()
        ps, n, d = sim.ps, sim.ps.n_owned, sim.ps.dim
        kind = ps.kind[:n].get()
        if scene == "sphere":  # (sod has its frozen walls)
            kind[rng.uniform(size=n) < 0.1] = 1
            ps.kind[:n] = cupy.asarray(kind)
            sim.all_fluid = False
        fluid = kind == 0
        for trial in range(4):
            # odd trials: one block of 256 threads (< n), so the grid-stride loop runs on
            sim.backend._warp_sms = (warp, 0 if trial % 2 else sms)
            ps.dv[:n] = cupy.asarray(rng.normal(size=(n, d)) * 10.0 ** rng.uniform(-3, 3))
            ps.de[:n] = cupy.asarray(rng.normal(size=n))
            ps.v[:n] = cupy.asarray(rng.normal(size=(n, d)))
            ps.e[:n] = cupy.asarray(rng.uniform(0.01, 2.0, n))
            rho = rng.uniform(0.5, 2.0, n)
            p = rng.uniform(0.1, 1.0, n)
            S = rho * rng.uniform(0.1, 1.0, n)
            fb = (rng.uniform(size=n) < 0.3).astype(np.uint8)
            if trial > 0:  # bad values at random rows
                for arr, vals in ((rho, (0.0, -1.0, np.nan, np.inf)), (p, (0.0, -2.0, np.nan)),
                                  (S, (0.0, 1e-9, 1e-300))):
                    rows = rng.choice(n, 5, replace=False)
                    arr[rows] = rng.choice(vals, 5)
                dv = ps.dv[:n].get()
                dv[rng.choice(n, 3, replace=False), rng.integers(0, d, 3)] = [np.nan, np.inf, -np.inf]
                ps.dv[:n] = cupy.asarray(dv)
                e = ps.e[:n].get()
                e[rng.choice(n, 2, replace=False)] = [np.nan, -0.5]
                ps.e[:n] = cupy.asarray(e)
            ps.rho[:n], ps.p[:n] = cupy.asarray(rho), cupy.asarray(p)
            old = (cupy.asarray(rng.normal(size=(n, d))), cupy.asarray(rng.normal(size=n) * 50))
            st = {"status": cupy.asarray(rng.choice([0, 0, 0, 1, 2], n).astype(np.int8)),
                  "iters": cupy.asarray(rng.integers(0, 30, n).astype(np.int32))}
            for df, dt_mode, c_e, mode in ((True, "courant", 0.3, "kick"),
                                           (False, "courant", 0.0, "final"),
                                           (True, "fixed", 0.3, None),
                                           (True, "fixed", 0.0, "kick")):
                sim.cfg = sim.cfg.replace(dt_mode=dt_mode, c_e=c_e)
                vsig = rng.uniform(0.0, 2.0, n)
                if trial == 2:  # the frozen rows hold the largest vsig and |a|
                    vsig[~fluid] = 3.0
                    dv = ps.dv[:n].get()
                    dv[~fluid] = 1e4
                    dv[~np.isfinite(dv)] = 0.0  # (a NaN would hide them in the maxima)
                    ps.dv[:n] = cupy.asarray(dv)
                diag = {"vsig": cupy.asarray(vsig)}
                if df:
                    diag.update(S=cupy.asarray(S), fallback=cupy.asarray(fb))
                if trial % 2 == 0 or not df:  # the density guard's flags (KD alone too)
                    diag["guard"] = cupy.asarray((rng.uniform(size=n) < 0.2).astype(np.uint8))
                kick = 0.5 * 10.0 ** rng.uniform(-4, -1) if mode == "kick" else None
                ref, kref = sim._tail_parts(diag, kick, old, mode == "final", st)
                got, kgot = sim._tail_parts_fused(diag, kick, old, mode == "final", st)
                assert sorted(ref) == sorted(got), (sorted(ref), sorted(got))
                for k in ref:
                    a, b = cupy.asnumpy(got[k]).astype(float), cupy.asnumpy(ref[k]).astype(float)
                    if k.startswith("dt:"):
                        # (|a|^2's three terms may be grouped otherwise by CuPy: 2 ulp)
                        np.testing.assert_allclose(a, b, rtol=5e-16, err_msg=k)
                    else:
                        np.testing.assert_array_equal(a, b, err_msg=k)
                if mode is None:
                    assert kgot is None and kref is None
                else:
                    for a, b in zip(kgot, kref):
                        np.testing.assert_array_equal(cupy.asnumpy(a), cupy.asnumpy(b))
                checked += 1
        # the drift: equal to the array operations (fused off)
        dv = ps.dv[:n].get()
        ps.dv[:n] = cupy.asarray(np.nan_to_num(dv, nan=1.0, posinf=2.0, neginf=-2.0))
        ps.e[:n] = cupy.abs(ps.e[:n])
        x0, v0, e0 = ps.x.copy(), ps.v.copy(), ps.e.copy()
        sim.backend.drift(ps, 0.0123)
        fused = (ps.x.copy(), ps.v.copy(), ps.e.copy())
        ps.x[...], ps.v[...], ps.e[...] = x0, v0, e0
        sim.fused_tail = False
        sim.evaluate = lambda migrate, kick=None, final=False, tau=0.0: (ps.dv[:n].copy(), ps.de[:n].copy())
        sim._step_box = lambda dt: None
        sim._leapfrog(0.0123)
        for a, b, name in zip(fused, (ps.x, ps.v, ps.e), "xve"):
            np.testing.assert_array_equal(cupy.asnumpy(a[:n]), cupy.asnumpy(b[:n]), err_msg=name)
    assert checked == 32


def test_host_reads_per_step():
    """On the simulated GPU (tests/cudasim.py counts every host read of a device value,
    which a device makes a synchronisation): a leapfrog step of the one-rank sphere
    reads back once, in adaptive mode and with fixed H: the evaluation's read holds its
    checks, time step, closure counts, the grid's deferred checks (predicted box, cell
    tables' capacity), the kept state's check and the next box's terms (the issue asks
    <= 2). Before the checks were batched: 16 and 11; before the grid's reads were
    deferred: 4 and 4. An rk2 step (two evaluations) reads twice (5 before its box was
    predicted and its kept check taken along)."""
    import cupy
    if not hasattr(cupy, "HOST_READS"):
        pytest.skip("counts host reads on the simulated GPU only (PSPH_CUDA_SIM=1)")
    per_step = {}
    cases = (("sphere", "adaptive", {"n_particles": "3000"}, (0.02, 0.08)),
             ("sphere", "fixed", {"n_particles": "3000"}, (0.02, 0.08)),
             ("sphere", "adaptive", {"n_particles": "3000", "integrator": "rk2"},
              (0.02, 0.08)),
             # frozen wall particles: the integrator's fluid-only updates read nothing
             ("sod", "adaptive", {"n_sph": "400"}, (0.004, 0.012)))
    for scene, h_mode, sets, t_ends in cases:
        bound = 2 if sets.get("integrator") == "rk2" else 1
        counts = []
        for t_end in t_ends:
            from psph.config import resolve
            from psph.driver import Simulation
            from psph.scenes import get_scene
            cls = get_scene(scene)
            cfg = resolve(cls, {}, {"progress": "false", "mood": "false", **sets,
                                    "t_end": str(t_end), "snap_dt": "10", "h_mode": h_mode})
            sim = Simulation(cls(cfg), cfg, backend="gpu")
            cupy.HOST_READS = []
            try:
                steps = sim.run()["steps"]
                counts.append((steps, len(cupy.HOST_READS)))
            finally:
                cupy.HOST_READS = None
        (s1, r1), (s2, r2) = counts
        assert s2 > s1
        name = f"{scene} {h_mode} {sets.get('integrator', 'leapfrog')}"
        per_step[name] = (r2 - r1) / (s2 - s1)
        assert per_step[name] <= bound, per_step
    REPORT["host reads per step (simulated)"] = per_step


def _sphere_run(monkeypatch, box=None, cap=None, **sets):
    """The one-rank sphere on the device path, its grid's predicted box (``box``:
    "exact" = none, read back; "short" = one that misses a particle) and the cell
    tables' capacity (``cap``: "exact" = the count read back; "short" = 1) forced."""
    from psph.backends.gpu import GPUBackend
    from psph.driver import Simulation
    if box == "exact":
        monkeypatch.setattr(Simulation, "_predict_box", staticmethod(lambda terms, dt: None))
    elif box == "short":
        real = Simulation._predict_box

        def short(terms, dt):
            lo, hi = real(terms, dt)
            return lo, hi - 0.01 * (hi - lo)
        monkeypatch.setattr(Simulation, "_predict_box", staticmethod(short))
    if cap is not None:
        monkeypatch.setattr(GPUBackend, "_ncell_capacity",
                            lambda self, cell, n: None if cap == "exact" else 1)
    summary, fields = simulate("sphere", "gpu", **{**SPHERE, "h_mode": "adaptive", **sets})
    monkeypatch.undo()
    return summary, fields


@pytest.mark.parametrize("integrator", ["leapfrog", "rk2"])
def test_grid_redo_gives_the_read_grid(monkeypatch, integrator):
    """The device path builds the grid without host reads (the box predicted from the
    step's start; the cell tables' capacity from the last count) and checks
    both with the evaluation's read. A box that misses a particle or tables too small
    must be found and the evaluation redone from the same H_a on a grid from read
    values: bit for bit the run that read them back in the first place."""
    def same(a, b):
        for k in a:
            np.testing.assert_array_equal(by_id(a)[k], by_id(b)[k], err_msg=k)

    ref, f_read = _sphere_run(monkeypatch, box="exact", cap="exact", integrator=integrator)
    pred, f_pred = _sphere_run(monkeypatch, integrator=integrator)
    assert ref["failed"] is None and pred["failed"] is None
    assert ref["grid_redos"] == 0 and pred["grid_redos"] == 0
    assert pred["steps"] == ref["steps"]
    evals = ref["steps"] * (1 if integrator == "leapfrog" else 2)  # + the set-up's
    # a short box: every evaluation of a step redone on the read box and count
    s, f = _sphere_run(monkeypatch, box="short", integrator=integrator)
    assert s["grid_redos"] == evals, (s["grid_redos"], evals)
    same(f, f_read)
    # tables too small: redone with the count read, on the same (predicted) box
    s, f = _sphere_run(monkeypatch, cap="short", integrator=integrator)
    assert s["grid_redos"] >= evals, (s["grid_redos"], evals)
    same(f, f_pred)
    # the predicted box against the read one: another cell origin, another sum order
    pd = particle_diff(f_pred, f_read)
    REPORT[f"driver sphere predicted box vs read box {integrator}"] = {"particles": pd}
    assert max(pd.values()) < F64_PARTICLE_TOL, pd
