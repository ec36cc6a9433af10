"""Snapshots on 2 ranks: the collective MPI-IO write (when h5py has MPI) and the
virtual-dataset fallback (always, forced), read back as one file; uneven ranks, a rank
with no particles; a crash between write and rename; restart by slab and by share.

Run: ``mpiexec -n 2 python -m pytest --with-mpi -m mpi tests/test_io_mpi.py`` (wrap in
``timeout``: a rank that fails before a collective leaves the other waiting)."""
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

from psph.particles import SNAPSHOT_FIELDS, ParticleSet

from helpers import crash_on_rename

pytestmark = pytest.mark.mpi(min_size=2)

ATTRS = {"time": 0.5, "step": 40, "scene": "sod", "kernel": "C4O4", "scheme": "DF",
         "config": {"kernel": "C4O4", "H": 0.02}}


@pytest.fixture
def comm():
    from psph.parallel.comm import MPIComm
    c = MPIComm()
    if c.size != 2:
        pytest.skip("written for exactly 2 ranks")
    return c


@pytest.fixture
def shared(comm):
    """One folder both ranks write into (each rank's tmp_path differs)."""
    d = comm.bcast(tempfile.mkdtemp(prefix="psph_io_mpi_") if comm.rank == 0 else None)
    yield Path(d)
    comm.barrier()
    if comm.rank == 0:
        shutil.rmtree(d, ignore_errors=True)


def h5py_mpi():
    from psph.io.parallel import h5py_has_mpi
    return h5py_has_mpi()


MODES = [pytest.param("mpio", marks=pytest.mark.skipif(
             not h5py_mpi(), reason="h5py without MPI (scripts/install_parallel_h5py.sh)")),
         "virtual"]


def local_particles(comm, counts, dim=3, seed=0):
    """Rank r holds counts[r] particles with ids 1000 r + i and x in slab r of [0, 2)."""
    n = counts[comm.rank]
    rng = np.random.default_rng(seed + comm.rank)
    x = rng.random((n, dim))
    x[:, 0] += comm.rank  # slab r: r <= x < r + 1
    return ParticleSet(dim, x=x, v=rng.normal(size=(n, dim)), m=rng.random(n),
                       e=rng.random(n), rho=1 + rng.random(n), p=rng.random(n),
                       id=1000 * comm.rank + np.arange(n), kind=(np.arange(n) % 2))


def everyone(comm, ps):
    """All ranks' owned particles in rank order (what the file must hold)."""
    parts = comm.allgather({k: getattr(ps, k)[: ps.n_owned] for k in SNAPSHOT_FIELDS})
    return {k: np.concatenate([p[k] for p in parts]) for k in SNAPSHOT_FIELDS}


def test_auto_mode_picks_mpio_when_h5py_has_mpi(comm, shared):
    from psph.io.parallel import write
    w = write(shared / "snap_0000.h5", local_particles(comm, (3, 4)), comm, ATTRS)
    assert w.mode == ("mpio" if h5py_mpi() else "virtual")
    assert comm.allgather(w) == [w, w]


@pytest.mark.parametrize("counts", [(5, 3), (0, 7), (6, 0), (0, 0)])
@pytest.mark.parametrize("mode", MODES)
def test_write_and_read_back(comm, shared, mode, counts):
    from psph.io.parallel import write
    from psph.io.snapshot import read_snapshot
    ps = local_particles(comm, counts)
    ps.append_halos(ps.subset(np.arange(min(2, ps.n_owned))))  # halos are not written
    w = write(shared / "snap_0001.h5", ps, comm, ATTRS, mode=mode)
    assert (w.mode, w.n_total) == (mode, sum(counts))
    want = everyone(comm, ps)
    s = read_snapshot(shared / "snap_0001.h5")  # every rank reads the whole file
    for k in SNAPSHOT_FIELDS:
        np.testing.assert_array_equal(s[k], want[k], err_msg=k)
    a = s["attrs"]
    assert a["write_mode"] == mode and a["n_ranks"] == 2 and list(a["rank_counts"]) == list(counts)
    assert a["config"] == ATTRS["config"] and a["step"] == 40 and a["dim"] == 3
    assert (shared / "snap_0001.xmf").is_file()
    if mode == "virtual":
        parts = sorted((shared / "snap_0001.h5.parts").glob("rank_*.h5"))
        assert [p.name[:10] for p in parts] == ["rank_00000", "rank_00001"]
    comm.barrier()
    assert not list(shared.rglob("*.tmp"))


@pytest.mark.parametrize("mode", MODES)
def test_restart_by_slab_and_by_share(comm, shared, mode):
    from psph.io.parallel import load_for_restart, write
    ps = local_particles(comm, (9, 2))
    write(shared / "snap_0002.h5", ps, comm, ATTRS, mode=mode)
    # same decomposition as written: each rank gets back exactly its own particles
    got, attrs = load_for_restart(shared / "snap_0002.h5", comm)
    np.testing.assert_array_equal(got.id, ps.id)
    np.testing.assert_array_equal(got.x, ps.x)
    assert attrs["write_mode"] == mode
    # new slabs: cut at x = 0.5; rows come from both ranks' parts
    cut = lambda x0: (x0 >= 0.5).astype(int)  # noqa: E731
    got, _ = load_for_restart(shared / "snap_0002.h5", comm, cut, chunk_rows=3)
    allp = everyone(comm, ps)
    mine = cut(allp["x"][:, 0]) == comm.rank
    np.testing.assert_array_equal(got.id, allp["id"][mine])
    np.testing.assert_array_equal(got.e, allp["e"][mine])
    assert got.n_owned == got.n == int(mine.sum())


@pytest.mark.parametrize("mode", MODES)
def test_kill_before_rename_on_two_ranks(comm, shared, monkeypatch, mode):
    """Rank 0 renames the master: a kill there makes both ranks raise, and leaves the
    earlier snapshot (and the old file of the same name) readable and unchanged."""
    from psph.io.parallel import write
    from psph.io.snapshot import read_snapshot
    ps0, ps1 = local_particles(comm, (4, 3)), local_particles(comm, (0, 6), seed=5)
    write(shared / "snap_0000.h5", ps0, comm, ATTRS, mode=mode)
    write(shared / "snap_0001.h5", ps0, comm, ATTRS, mode=mode)
    crash_on_rename(monkeypatch, "snap_0002.h5")
    with pytest.raises(OSError, match="killed"):
        write(shared / "snap_0002.h5", ps1, comm, ATTRS, mode=mode)
    crash_on_rename(monkeypatch, "snap_0001.h5")
    with pytest.raises(OSError, match=r"killed \(rank 0\)"):
        write(shared / "snap_0001.h5", ps1, comm, ATTRS, mode=mode)
    monkeypatch.undo()
    assert not (shared / "snap_0002.h5").exists() and not (shared / "snap_0002.xmf").exists()
    want = everyone(comm, ps0)
    for name in ("snap_0000.h5", "snap_0001.h5"):
        s = read_snapshot(shared / name)
        np.testing.assert_array_equal(s["id"], want["id"])
        np.testing.assert_array_equal(s["x"], want["x"])
    comm.barrier()


def test_virtual_fallback_from_a_serial_reader(comm, shared):
    """A virtual snapshot reads with any h5py, in any folder: rank 1 moves it, rank 0
    reads it from elsewhere."""
    from psph.io.parallel import write
    from psph.io.snapshot import read_snapshot
    ps = local_particles(comm, (2, 5), dim=2)
    if comm.rank == 0:
        (shared / "a").mkdir()
    comm.barrier()
    write(shared / "a" / "snap_0003.h5", ps, comm, ATTRS, mode="virtual")
    want = everyone(comm, ps)
    comm.barrier()
    if comm.rank == 1:
        os.rename(shared / "a", shared / "b")
    comm.barrier()
    s = read_snapshot(shared / "b" / "snap_0003.h5")
    np.testing.assert_array_equal(s["x"], want["x"])
    np.testing.assert_array_equal(s["kind"], want["kind"])
    comm.barrier()
