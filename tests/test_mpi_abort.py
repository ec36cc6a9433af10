"""A rank that raises brings the whole MPI job down with its message (no hang).
Launches mpiexec itself, so it runs in the serial tier; skipped where mpiexec or
mpi4py is missing."""
import os
import shutil
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent("""
    from psph.parallel.comm import get_comm, install_excepthook
    comm = get_comm()
    install_excepthook(comm)
    if comm.rank == 1:
        raise ValueError("boom on rank one")
    comm.barrier()   # rank 0 would wait here forever without the abort
""")


@pytest.mark.skipif(shutil.which("mpiexec") is None, reason="no mpiexec")
def test_failing_rank_aborts_job(tmp_path):
    pytest.importorskip("mpi4py")
    script = tmp_path / "fail.py"
    script.write_text(SCRIPT)
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMPI_MCA_rmaps_base_oversubscribe="1", NUMBA_NUM_THREADS="1")
    r = subprocess.run(["mpiexec", "-n", "2", sys.executable, str(script)], env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0
    assert "psph: rank 1 failed" in r.stderr and "ValueError: boom on rank one" in r.stderr
