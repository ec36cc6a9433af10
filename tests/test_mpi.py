"""MPI tests (2 ranks): hand-built halo and migration cases with literal expected
results, and whole runs on 2 ranks against 1 rank, particles matched by id.

Run: ``mpiexec -n 2 python -m pytest --with-mpi -m mpi tests``. Plain ``pytest`` skips
them without importing mpi4py."""
import numpy as np
import pytest

from psph.particles import ParticleSet

pytestmark = pytest.mark.mpi(min_size=2)


@pytest.fixture
def comm():
    from psph.parallel.comm import MPIComm
    return MPIComm()


@pytest.fixture
def comm2(comm):
    if comm.size != 2:
        pytest.skip("hand-built case written for exactly 2 ranks")
    return comm


def test_collectives(comm2):
    comm = comm2
    assert comm.allreduce(comm.rank + 1) == 3
    assert comm.allreduce(comm.rank + 1.0, "min") == 1.0
    np.testing.assert_array_equal(comm.allreduce(np.array([comm.rank, 1.0])), [1.0, 2.0])
    assert comm.exscan(5) == (0 if comm.rank == 0 else 5)
    got = comm.alltoallv([np.full((r + 1, 2), 10 * comm.rank + r, float) for r in range(2)])
    # from rank s to me: (me + 1) rows of 10 s + me
    for s in range(2):
        assert got[s].shape == (comm.rank + 1, 2)
        assert (got[s] == 10 * s + comm.rank).all()


def test_migration_keeps_ids(comm2):
    comm = comm2
    from psph.parallel.domain import Domain
    dom = Domain(comm, 1, [0.0], [1.0], (False,), 0.1, cuts=[-np.inf, 0.5, np.inf])
    # rank 0 holds ids 0..3 at x = 0.1, 0.6, 0.7, 0.2; rank 1 holds ids 10, 11 at 0.9, 0.3
    if comm.rank == 0:
        ps = ParticleSet(1, x=[0.1, 0.6, 0.7, 0.2], id=[0, 1, 2, 3], e=[1.0, 2.0, 3.0, 4.0])
    else:
        ps = ParticleSet(1, x=[0.9, 0.3], id=[10, 11], e=[5.0, 6.0])
    sent = dom.migrate(ps)
    assert sent == (2 if comm.rank == 0 else 1)
    if comm.rank == 0:
        assert ps.id.tolist() == [0, 3, 11] and ps.e.tolist() == [1.0, 4.0, 6.0]
    else:
        assert ps.id.tolist() == [10, 1, 2] and ps.x[:, 0].tolist() == [0.9, 0.6, 0.7]


def test_halos_across_the_cut_and_periodic_faces(comm2):
    comm = comm2
    from psph.parallel.domain import Domain
    H = 0.1
    dom = Domain(comm, 1, [0.0], [1.0], (True,), H)   # cuts 0, 0.5, 1
    xs = {0: [0.05, 0.3, 0.45], 1: [0.55, 0.8, 0.97]}[comm.rank]
    ps = ParticleSet(1, x=xs, id=np.array(xs) * 100)
    dom.exchange_halos(ps)
    halo = sorted(np.round(ps.x[ps.n_owned:, 0], 12).tolist())
    if comm.rank == 0:   # slab [0, 0.5): needs x in [-0.1, 0.6) -> 0.55, and 0.97 - 1
        assert halo == [-0.03, 0.55]
    else:                # slab [0.5, 1): needs [0.4, 1.1) -> 0.45, and 0.05 + 1
        assert halo == [0.45, 1.05]
    # update_halos moves new values along the same plan
    ps.e[: ps.n_owned] = ps.id[: ps.n_owned] + 0.5
    dom.update_halos(ps, ("e",))
    np.testing.assert_allclose(ps.e[ps.n_owned:], ps.id[ps.n_owned:] + 0.5)


def test_thin_slab_sends_several_ranks_away(comm2):
    comm = comm2
    from psph.parallel.domain import Domain
    H = 0.3
    dom = Domain(comm, 1, [0.0], [1.0], (False,), H, cuts=[-np.inf, 0.1, np.inf])
    xs = {0: [0.0, 0.05], 1: [0.2, 0.5]}[comm.rank]
    ps = ParticleSet(1, x=xs)
    dom.exchange_halos(ps)
    halo = sorted(ps.x[ps.n_owned:, 0].tolist())
    assert halo == ([0.2] if comm.rank == 0 else [0.0, 0.05])


def run_scene(name, comm, sets):
    from psph.config import resolve
    from psph.driver import Simulation
    from psph.scenes import get_scene
    cls = get_scene(name)
    # mood off unless ``sets`` turns it on (test_ranks_equal_serial_with_mood)
    cfg = resolve(cls, {}, {"progress": "false", "mood": "false", **sets})
    sim = Simulation(cls(cfg), cfg, comm=comm)
    summary = sim.run()
    n = sim.ps.n_owned
    fields = {k: getattr(sim.ps, k)[:n].copy() for k in ("id", "x", "v", "rho", "e", "p", "H")}
    return sim, summary, fields


def gather_by_id(comm, fields):
    parts = comm.allgather(fields)
    out = {k: np.concatenate([p[k] for p in parts]) for k in fields}
    order = np.argsort(out["id"])
    return {k: v[order] for k, v in out.items()}


def assert_same_particles(comm, par, ser):
    """The particles of all ranks (par) equal the serial ones (ser), matched by id, to
    1e-12 of each field's largest value."""
    par = gather_by_id(comm, par)
    ser = {k: v[np.argsort(ser["id"])] for k, v in ser.items()}
    np.testing.assert_array_equal(par["id"], ser["id"])
    for k in ("x", "v", "rho", "e", "p", "H"):
        scale = np.abs(ser[k]).max()
        np.testing.assert_allclose(par[k], ser[k], rtol=0, atol=1e-12 * scale, err_msg=k)


@pytest.mark.parametrize("h_mode", ["fixed", "adaptive"])
@pytest.mark.parametrize("integrator", ["leapfrog", "rk2"])
@pytest.mark.parametrize("scheme", ["KD", "DF"])
def test_ranks_equal_serial_sod(comm, scheme, integrator, h_mode):
    """Any rank count gives the particles of one rank, matched by id, to 1e-12, with
    rebalancing forced every 7 steps (the cuts move and particles migrate); rk2 too
    (its predictor is evaluated after a migration), both h_modes."""
    from psph.parallel.comm import SerialComm
    sets = {"t_end": "0.01", "scheme": scheme, "rebalance_every": "7",
            "rebalance_threshold": "1.0", "integrator": integrator, "h_mode": h_mode}
    sim, summary, par = run_scene("sod", comm, sets)
    _, _, ser = run_scene("sod", SerialComm(), sets)
    assert_same_particles(comm, par, ser)
    assert any(b["rebalanced"] for b in summary["balance_log"])




@pytest.mark.parametrize("scene,sets", [
    ("sod", {"t_end": "0.05", "scheme": "DF", "h_mode": "adaptive"}),
    ("strong_shock", {"t_end": "0.004", "scheme": "DF", "kernel": "C4O4"}),
])
def test_ranks_equal_serial_with_mood(comm, scene, sets):
    """mood on (the fallback's redo decisions, the base pass's halo updates and the
    marks of halo particles agreed between ranks): any rank count gives the particles
    and the fallback counts of one rank, with cuts forced to move. The strong shock's
    jump (and its a priori shock marks, grown by a support) lies at the 2-rank cut."""
    from psph.parallel.comm import SerialComm
    sets = {**sets, "mood": "true", "rebalance_every": "7", "rebalance_threshold": "1.0"}
    _, summary, par = run_scene(scene, comm, sets)
    _, ser_summary, ser = run_scene(scene, SerialComm(), sets)
    assert_same_particles(comm, par, ser)
    assert summary["mood_fraction"] == ser_summary["mood_fraction"] > 0
    assert summary["mood_marks"] == ser_summary["mood_marks"]
    assert summary["mood_steps_redone"] == ser_summary["mood_steps_redone"]


@pytest.mark.parametrize("h_mode", ["fixed", "adaptive"])
@pytest.mark.parametrize("scene,scheme", [("sod", "KD"), ("sod", "DF"), ("sphere", "KD")])
def test_ranks_equal_serial_av_switch(comm, scene, scheme, h_mode):
    """av_switch = balsara: the switch factor av_s is a halo field (div v, curl v of the
    density pass need every neighbour, so do the pairs' (s_a + s_b) / 2): any rank count
    equals one rank to 1e-12, cuts forced to move."""
    from psph.parallel.comm import SerialComm
    sets = {"scheme": scheme, "h_mode": h_mode, "rebalance_every": "3",
            "rebalance_threshold": "1.0", "av_switch": "balsara", "av_switch_eps": "0.1"}
    if scene == "sod":
        sets.update(t_end="0.01")
    else:
        sets.update(n_particles="3000", t_end="0.05", kernel="C4O2")
    _, summary, par = run_scene(scene, comm, sets)
    _, _, ser = run_scene(scene, SerialComm(), sets)
    assert_same_particles(comm, par, ser)
    assert any(b["rebalanced"] for b in summary["balance_log"])


@pytest.mark.parametrize("h_mode", ["fixed", "adaptive"])
def test_ranks_equal_serial_sphere(comm, h_mode):
    """The 3D gas sphere (open boundaries, a ball expanding into vacuum) on any rank
    count equals one rank, matched by id, to 1e-12, with cuts forced to move."""
    from psph.parallel.comm import SerialComm
    sets = {"n_particles": "3000", "t_end": "0.05", "rebalance_every": "2",
            "rebalance_threshold": "1.0", "kernel": "C4O2", "scheme": "KD", "h_mode": h_mode}
    _, summary, par = run_scene("sphere", comm, sets)
    _, _, ser = run_scene("sphere", SerialComm(), sets)
    assert_same_particles(comm, par, ser)
    assert summary["steps"] >= 3 and any(b["rebalanced"] for b in summary["balance_log"])


def test_ranks_equal_restart_bit_identical(comm, tmp_path_factory):
    """On the same rank count, a run stopped half-way and restarted from its snapshot
    gives bit-identical particles; the whole run on one rank agrees to rounding."""
    from psph.driver import Simulation
    from psph.config import resolve
    from psph.io.snapshot import read_snapshot
    from psph.parallel.comm import SerialComm
    from psph.scenes import get_scene
    base = comm.bcast(str(tmp_path_factory.mktemp("restart")) if comm.rank == 0 else None)
    cls = get_scene("sod")
    sets = {"progress": "false", "scheme": "KD", "n_sph": "500", "H": "0.06", "dt": "4e-4",
            "rebalance_every": "5", "rebalance_threshold": "1.0", "mood": "false"}

    def run(outdir, t_end, restart=None, c=comm):
        cfg = resolve(cls, {}, {**sets, "t_end": str(t_end)})
        sim = Simulation(cls(cfg), cfg, comm=c, restart=restart)
        sim.outdir = __import__("pathlib").Path(outdir)
        if c.rank == 0:
            sim.outdir.mkdir(parents=True, exist_ok=True)
        c.barrier()
        sim.run()

    run(f"{base}/full", 0.016)
    run(f"{base}/half", 0.008)
    run(f"{base}/half", 0.016, restart=f"{base}/half/snap_0001.h5")
    if comm.rank == 0:
        run(f"{base}/serial", 0.016, c=SerialComm())
    comm.barrier()
    a = read_snapshot(f"{base}/full/snap_0001.h5")
    b = read_snapshot(f"{base}/half/snap_0002.h5")
    s = read_snapshot(f"{base}/serial/snap_0001.h5")
    oa, ob, os_ = (np.argsort(x["id"]) for x in (a, b, s))
    for k in ("x", "v", "e", "rho", "p", "dv", "de", "id"):
        np.testing.assert_array_equal(a[k][oa], b[k][ob], err_msg=k)
        scale = np.abs(s[k]).max()
        np.testing.assert_allclose(a[k][oa], s[k][os_], rtol=0, atol=1e-12 * max(scale, 1e-300),
                                   err_msg=k)


def test_signal_on_one_rank_checkpoints_all(comm, tmp_path_factory):
    """SIGUSR1 reaching only one rank (as a signal may) still stops every rank at the
    end of the same step with one collective restart snapshot."""
    import os
    import signal
    from pathlib import Path
    from psph.config import resolve
    from psph.driver import Simulation, install_stop_signals
    from psph.io.snapshot import read_snapshot
    from psph.scenes import get_scene
    base = Path(comm.bcast(str(tmp_path_factory.mktemp("sig")) if comm.rank == 0 else None))
    cls = get_scene("sod")
    cfg = resolve(cls, {}, {"progress": "false", "scheme": "KD", "n_sph": "500", "H": "0.06",
                            "dt": "4e-4", "t_end": "1.0"})
    sim = Simulation(cls(cfg), cfg, comm=comm)
    sim.outdir = base
    install_stop_signals(sim)

    def progress(t, step):
        if step == 3 and comm.rank == comm.size - 1:
            os.kill(os.getpid(), signal.SIGUSR1)

    summary = sim.run(progress=progress)
    signal.signal(signal.SIGUSR1, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    assert summary["interrupted"] and sim.step_no == 3
    snap = read_snapshot(base / "snap_restart.h5")
    assert snap["attrs"]["reason"] == "signal" and snap["attrs"]["step"] == 3
    assert len(snap["id"]) == sim.n_total


def test_initial_particles_memory_per_rank(comm):
    """Distributed initial conditions: each rank builds only its slab of the sphere,
    so the start-up allocations per rank (tracemalloc peak while building the initial
    particles) are within 1.3x of 1/size of one process building them all; a scene
    without initial_x_weights builds everything on every rank (the old way, measured
    here as the control: far above that bound)."""
    import tracemalloc
    from psph.config import resolve
    from psph.driver import Simulation
    from psph.parallel.comm import SerialComm
    from psph.parallel.domain import Domain
    from psph.scenes import get_scene

    cls = get_scene("sphere")

    def peak(c, distributed=True):
        scene = cls(resolve(cls, {}, {"n_particles": "200000", "progress": "false"}))
        if not distributed:
            scene.initial_x_weights = lambda: None
        sim = Simulation.__new__(Simulation)  # only the start-up pieces it needs
        sim.scene, sim.comm = scene, c
        lo, hi, periodic = scene.box()
        sim.domain = Domain(c, 3, lo, hi, periodic, scene.cfg.H)
        tracemalloc.start()
        ps = sim._initial_particles()
        p = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        return p, ps

    one, whole = peak(SerialComm())
    mine, ps = peak(comm)
    old, _ = peak(comm, distributed=False)
    assert comm.allreduce(ps.n_owned) == whole.n_owned
    assert mine <= 1.3 * one / comm.size, (mine, one, comm.size)
    assert old > 0.9 * one  # the control: every rank held the whole set
