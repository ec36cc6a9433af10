"""Communicators: :class:`SerialComm` (one process, no MPI) and :class:`MPIComm`
(mpi4py), with the same methods, so the driver and the domain never branch on MPI.

Methods (collective ones must be called by every rank):
    rank, size
    allreduce(value, op)  op in 'sum', 'min', 'max'; value a number or a numpy array
    alltoallv(parts)      parts[r] is a numpy array for rank r (same dtype and trailing
                          shape on every rank); returns the arrays received, by source
    allgather(obj), bcast(obj, root=0), exscan(value) (exclusive prefix sum, 0 on rank 0)
    barrier(), abort(code)
"""
from __future__ import annotations

import os
import sys

import numpy as np


class SerialComm:
    """One process. Every collective is the identity."""

    rank = 0
    size = 1
    is_mpi = False

    def allreduce(self, value, op="sum"):
        return value

    def alltoallv(self, parts):
        assert len(parts) == 1
        return [parts[0]]

    def allgather(self, obj):
        return [obj]

    def bcast(self, obj, root=0):
        return obj

    def exscan(self, value):
        return 0 * value

    def barrier(self):
        pass

    def abort(self, code=1):
        sys.exit(code)


class MPIComm:
    """mpi4py COMM_WORLD (or another communicator)."""

    is_mpi = True

    def __init__(self, comm=None):
        from mpi4py import MPI
        self.MPI = MPI
        self.comm = comm if comm is not None else MPI.COMM_WORLD
        self.rank = self.comm.Get_rank()
        self.size = self.comm.Get_size()
        self._ops = {"sum": MPI.SUM, "min": MPI.MIN, "max": MPI.MAX}

    def allreduce(self, value, op="sum"):
        if isinstance(value, np.ndarray):
            out = np.empty_like(value)
            self.comm.Allreduce(np.ascontiguousarray(value), out, op=self._ops[op])
            return out
        return self.comm.allreduce(value, op=self._ops[op])

    def alltoallv(self, parts):
        assert len(parts) == self.size
        trailing = parts[0].shape[1:]
        dtype = parts[0].dtype
        width = int(np.prod(trailing)) if trailing else 1
        send_counts = np.array([len(p) * width for p in parts], np.int64)
        recv_counts = np.empty(self.size, np.int64)
        self.comm.Alltoall(send_counts, recv_counts)
        send = np.ascontiguousarray(np.concatenate([p.reshape(-1) for p in parts])) \
            if parts else np.zeros(0, dtype)
        recv = np.empty(int(recv_counts.sum()), dtype)
        sdispl = np.concatenate([[0], np.cumsum(send_counts)[:-1]])
        rdispl = np.concatenate([[0], np.cumsum(recv_counts)[:-1]])
        mpitype = self.MPI._typedict[dtype.char]
        self.comm.Alltoallv([send, send_counts, sdispl, mpitype],
                            [recv, recv_counts, rdispl, mpitype])
        out = []
        for r in range(self.size):
            chunk = recv[rdispl[r]: rdispl[r] + recv_counts[r]]
            out.append(chunk.reshape((-1,) + trailing))
        return out

    def allgather(self, obj):
        return self.comm.allgather(obj)

    def bcast(self, obj, root=0):
        return self.comm.bcast(obj, root=root)

    def exscan(self, value):
        out = self.comm.exscan(value)
        return 0 * value if out is None else out

    def barrier(self):
        self.comm.Barrier()

    def abort(self, code=1):
        self.comm.Abort(code)


def node_local_rank() -> int:
    """This process's rank among the ranks on its node, from the launcher's environment
    (Open MPI, MPICH/PMI, SLURM); 0 without a launcher. GPU ranks pick their device by it."""
    for k in ("OMPI_COMM_WORLD_LOCAL_RANK", "MPI_LOCALRANKID", "PMI_LOCAL_RANK",
              "SLURM_LOCALID", "LOCAL_RANK"):
        if k in os.environ:
            try:
                return int(os.environ[k])
            except ValueError:
                pass
    return 0


def cuda_aware_mpi() -> bool:
    """True when the MPI library reports CUDA support (Open MPI's MPIX extension through
    mpi4py); device buffers are staged through host memory otherwise."""
    try:
        from mpi4py import MPI
        return bool(MPI.Query_cuda_support())
    except Exception:  # older mpi4py / MPI, or no MPI: assume not
        return False


def _launched_by_mpi() -> bool:
    env = os.environ
    return any(k in env for k in ("OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMI_RANK",
                                   "PMIX_RANK", "MPI_LOCALNRANKS", "SLURM_PROCID"))


class MPILaunchError(RuntimeError):
    """Started by an MPI launcher with several ranks, but this process cannot see them
    (no mpi4py, or an mpi4py of another MPI library): every process would run the whole
    problem and write the same files. The message is one line."""


def launcher_ranks() -> tuple[int, str] | None:
    """(rank count, the variable that says so) when the environment shows a parallel
    launch of more than one process: Open MPI (OMPI_COMM_WORLD_SIZE), MPICH / Intel MPI
    (PMI_SIZE, MPI_LOCALNRANKS), PMIx (PMIX_RANK > 0), SLURM's srun
    (SLURM_STEP_NUM_TASKS, or SLURM_NTASKS with SLURM_PROCID and SLURM_STEP_ID: a step,
    not the batch script itself, which also has SLURM_PROCID = 0); None otherwise."""
    env = os.environ

    def num(k):
        try:
            return int(env[k])
        except (KeyError, ValueError):
            return None

    for k in ("OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "MPI_LOCALNRANKS"):
        n = num(k)
        if n is not None and n > 1:
            return n, f"{k}={n}"
    for k in ("PMIX_RANK", "PMI_RANK", "OMPI_COMM_WORLD_RANK"):
        r = num(k)
        if r is not None and r > 0:  # a rank above 0: at least r + 1 processes
            return r + 1, f"{k}={r}"
    if "SLURM_PROCID" in env:
        n = num("SLURM_STEP_NUM_TASKS")
        if n is not None and n > 1:
            return n, f"SLURM_STEP_NUM_TASKS={n}"
        n = num("SLURM_NTASKS")
        if n is not None and n > 1 and "SLURM_STEP_ID" in env and \
                env.get("SLURM_STEP_ID") not in ("batch", "extern", "4294967294"):
            return n, f"SLURM_NTASKS={n}"
    return None


def get_comm():
    """MPIComm when started by an MPI launcher with mpi4py importable and more than one
    rank; SerialComm otherwise (nothing imports mpi4py then). Raises MPILaunchError when
    the launcher started several processes that MPI does not join (mpi4py missing, or
    reporting one rank): they would be independent serial copies writing the same
    files."""
    if not _launched_by_mpi():
        return SerialComm()
    launch = launcher_ranks()
    try:
        from mpi4py import MPI
    except ImportError as exc:
        if launch is not None:
            raise MPILaunchError(
                f"started by an MPI launcher ({launch[1]}) but mpi4py cannot be imported "
                f"({exc}): the {launch[0]} processes would each run the whole problem and "
                "write the same files; install mpi4py (.venv/bin/python -m pip install "
                "mpi4py, or PSPH_EXTRAS=mpi bash scripts/setup.sh) or run without mpirun"
            ) from None
        return SerialComm()
    if MPI.COMM_WORLD.Get_size() == 1:
        if launch is not None:
            raise MPILaunchError(
                f"started by an MPI launcher ({launch[1]}) but mpi4py sees 1 rank: mpi4py "
                "is built for another MPI library than the launcher's, so the "
                f"{launch[0]} processes would each run the whole problem and write the "
                "same files; use the mpirun of the MPI mpi4py was built with, or rebuild "
                "mpi4py (MPICC=mpicc pip install --no-binary=mpi4py mpi4py)")
        return SerialComm()
    return MPIComm()


def install_excepthook(comm) -> None:
    """Under MPI, an uncaught exception on one rank prints its message with the rank and
    aborts the whole job, so the other ranks never hang in a collective."""
    if not comm.is_mpi:
        return
    previous = sys.excepthook

    def hook(etype, value, tb):
        sys.stderr.write(f"psph: rank {comm.rank} failed:\n")
        previous(etype, value, tb)
        sys.stderr.flush()
        comm.abort(1)

    sys.excepthook = hook
