"""HDF5 snapshots.

Layout (one file per snapshot, ``snap_NNNN.h5``):
    /particles/x (N, d)  /particles/v (N, d)  m  rho  e  p  id  kind
    attributes: time, step, scene, kernel, scheme, dim, n_ranks, code_version,
                config (the resolved config as JSON), write_mode
Owned particles only, in rank order. A file is written as ``.snap_NNNN.h5.tmp`` and
renamed when complete, so a crash mid-write never leaves a truncated file under a final
name and never touches earlier snapshots.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np

from .. import __version__
from ..particles import SNAPSHOT_FIELDS

FORMAT = "psph-snapshot-1"


def write_snapshot(path, ps, comm, attrs: dict) -> Path:
    """Write the owned particles of every rank into one file at ``path`` (collective).

    Serial path: rank 0 gathers the particles of all ranks. (Parallel writes are the
    job of the parallel writer; see psph.io.parallel when present.)"""
    path = Path(path)
    n = ps.n_owned
    parts = {name: getattr(ps, name)[:n] for name in SNAPSHOT_FIELDS}
    if comm.size > 1:
        gathered = comm.allgather(parts)
        if comm.rank != 0:
            comm.barrier()
            return path
        parts = {name: np.concatenate([g[name] for g in gathered]) for name in SNAPSHOT_FIELDS}
    tmp = path.with_name(f".{path.name}.tmp")
    with h5py.File(tmp, "w") as f:
        g = f.create_group("particles")
        for name in SNAPSHOT_FIELDS:
            g.create_dataset(name, data=parts[name])
        f.attrs["format"] = FORMAT
        f.attrs["code_version"] = __version__
        f.attrs["n_ranks"] = comm.size
        f.attrs["write_mode"] = "serial"
        for k, v in attrs.items():
            f.attrs[k] = json.dumps(v) if isinstance(v, dict) else v
    os.replace(tmp, path)
    if comm.size > 1:
        comm.barrier()
    return path


class SnapshotError(ValueError):
    pass


def read_snapshot(path) -> dict:
    """Read a snapshot into a dict of arrays plus ``attrs``; a missing, corrupt or
    foreign file raises SnapshotError with a one-line message."""
    path = Path(path)
    if not path.is_file():
        raise SnapshotError(f"snapshot {str(path)!r} does not exist")
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != FORMAT:
                raise SnapshotError(f"{str(path)!r} is not a psph snapshot (no format={FORMAT!r} attribute)")
            out = {name: f["particles"][name][...] for name in SNAPSHOT_FIELDS}
            attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    except SnapshotError:
        raise
    except (OSError, KeyError) as exc:
        raise SnapshotError(f"{str(path)!r} is corrupt or not a psph snapshot ({exc})") from None
    if "config" in attrs:
        attrs["config"] = json.loads(attrs["config"])
    out["attrs"] = attrs
    return out
