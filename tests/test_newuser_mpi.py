"""Snapshot checksums on 2 ranks: the collective MPI-IO write keeps fletcher32 on its
chunked datasets (HDF5 >= 1.10.2 writes filtered datasets collectively), the virtual
mode's part files carry them, and a zeroed chunk is refused by verify_snapshot and by
the reader in both modes; --overwrite's clean-up removes the part folders.

Run: ``timeout 300 mpiexec -n 2 python -m pytest --with-mpi -m mpi tests/test_newuser_mpi.py``."""
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

from psph.particles import ParticleSet

pytestmark = pytest.mark.mpi(min_size=2)


@pytest.fixture
def comm():
    from psph.parallel.comm import MPIComm
    c = MPIComm()
    if c.size != 2:
        pytest.skip("written for exactly 2 ranks")
    return c


@pytest.fixture
def shared(comm):
    d = comm.bcast(tempfile.mkdtemp(prefix="psph_newuser_mpi_") if comm.rank == 0 else None)
    yield Path(d)
    comm.barrier()
    if comm.rank == 0:
        shutil.rmtree(d, ignore_errors=True)


def particles(n, rank):
    rng = np.random.default_rng(rank)
    x = np.sort(rng.random(n)) + rank
    return ParticleSet(1, x=x[:, None], v=np.zeros((n, 1)), m=np.full(n, 1e-3), e=np.ones(n),
                       rho=np.ones(n), p=np.ones(n), c=np.ones(n), kind=np.zeros(n, np.uint8),
                       id=np.arange(n) + 10_000 * rank)


def zero_first_chunk(path: Path, dataset: str) -> None:
    import h5py
    with h5py.File(path) as f:
        info = f[dataset].id.get_chunk_info(0)
    data = bytearray(path.read_bytes())
    data[info.byte_offset + 16: info.byte_offset + 16 + 4000] = bytes(4000)
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("mode", ["mpio", "virtual"])
def test_checksums_on_two_ranks(comm, shared, mode):
    import h5py
    from psph.io.parallel import h5py_has_mpi, write
    from psph.io.snapshot import SnapshotError, read_snapshot, verify_snapshot
    if mode == "mpio" and not h5py_has_mpi():
        pytest.skip("h5py without MPI: no collective writes")
    snap = shared / "snap_0000.h5"
    w = write(snap, particles(3000 + 500 * comm.rank, comm.rank), comm,
              {"time": 0.0, "step": 0, "config": {}}, mode=mode)
    assert w.mode == mode
    comm.barrier()
    if comm.rank == 0:
        verify_snapshot(snap)
        with h5py.File(snap) as f:
            if mode == "mpio":
                assert all(f["particles"][k].fletcher32 for k in f["particles"])
                victim, dataset = snap, "particles/rho"
            else:
                victim = sorted((shared / "snap_0000.h5.parts").glob("rank_*.h5"))[1]
                dataset = "particles/rho"
        if mode == "virtual":
            with h5py.File(victim) as pf:
                assert all(pf["particles"][k].fletcher32 for k in pf["particles"])
        zero_first_chunk(victim, dataset)
        with pytest.raises(SnapshotError, match="Fletcher32|corrupt"):
            verify_snapshot(snap)
        with pytest.raises(SnapshotError, match="Fletcher32|cannot be read"):
            read_snapshot(snap)
        from psph.api import clean_outdir
        removed = {p.name for p in clean_outdir(shared)}
        assert "snap_0000.h5" in removed and "snap_0000.xmf" in removed
        assert list(shared.iterdir()) == []
    comm.barrier()
