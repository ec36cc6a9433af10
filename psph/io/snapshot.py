"""HDF5 snapshots: the file format, its checks, and the public read / write functions.

Layout (one file per snapshot, ``snap_NNNN.h5``; N particles, d dimensions):
    /particles/x (N, d)  /particles/v (N, d)  m  rho  e  p  (N,) float64
    /particles/id (N,) int64   /particles/kind (N,) uint8
    attributes: format ("psph-snapshot-1"), time, step, scene, kernel, scheme, dim,
                n_ranks, code_version, config (the resolved config as JSON),
                write_mode ("serial", "mpio" or "virtual"), rank_counts (owned
                particles of each rank, in rank order), write_id (hex token)
Every dataset is chunked (about 1 MiB per chunk) with HDF5's fletcher32 checksum, in all
write modes (the collective ``mpio`` one included: HDF5 >= 1.10.2 writes filtered
datasets collectively); reading a damaged chunk fails, and :func:`verify_snapshot` reads
them all (``--restart`` does, before anything is written). Files without checksums
(older psph) still read.
Owned particles only, in rank order: rank r's particles are rows
[sum(rank_counts[:r]), sum(rank_counts[:r + 1])). Beside it, ``snap_NNNN.xmf`` (XDMF)
opens the file in ParaView / VisIt as a point cloud.

How the file is written (one rank, one writer per rank through MPI-IO, or per-rank part
files joined by virtual datasets) is the business of :mod:`psph.io.parallel`; every
mode reads the same way through :func:`read_snapshot`. A file is written under a
temporary name (``.snap_NNNN.h5.tmp``) and renamed when complete, so a crash mid-write
never leaves a truncated file under a final name and never touches earlier snapshots.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..particles import FIELDS, OPTIONAL_FIELDS, SNAPSHOT_FIELDS

FORMAT = "psph-snapshot-1"
#: ``format`` attribute of one rank's part file of a virtual-dataset snapshot
PART_FORMAT = "psph-snapshot-part-1"
#: attributes stored as JSON text and decoded on reading
JSON_ATTRS = ("config",)


class SnapshotError(ValueError):
    """A snapshot that is missing, corrupt, foreign or inconsistent. The message is one
    line naming the file and the problem."""


def _one_line(exc) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def stored_fields(g) -> tuple:
    """The SNAPSHOT_FIELDS the group ``g`` (particles/) holds: all but an OPTIONAL_FIELDS
    one that an older snapshot lacks (a restart reads it as 0)."""
    return tuple(k for k in SNAPSHOT_FIELDS if k in g or k not in OPTIONAL_FIELDS)


def write_snapshot(path, ps, comm, attrs: dict, mode: str = "auto", xdmf: bool = True) -> Path:
    """Write the owned particles of every rank into the snapshot ``path`` (collective:
    every rank calls it) and, with ``xdmf``, its ``.xmf`` beside it. Returns ``path``.

    ``mode``: "auto" (one rank: "serial"; several: "mpio" when h5py has MPI, else
    "virtual"), or one of those forced. :func:`psph.io.parallel.write` does the work
    and also returns the mode used, sizes and timing."""
    from .parallel import write
    return write(path, ps, comm, attrs, mode=mode, xdmf=xdmf).path


def check_snapshot(f, path, deep: bool = True) -> tuple[int, int]:
    """Check an open h5py File ``f`` (read from ``path``) is a complete psph snapshot;
    return (N, d). Raises SnapshotError naming the problem. ``deep`` also checks that
    the part files behind virtual datasets exist and belong to this snapshot (a
    virtual dataset silently reads fill values where a source file is missing)."""
    name = repr(str(path))
    fmt = f.attrs.get("format")
    if isinstance(fmt, bytes):
        fmt = fmt.decode()
    if fmt is None:
        raise SnapshotError(f"{name} is not a psph snapshot (no 'format' attribute)")
    if fmt == PART_FORMAT:
        raise SnapshotError(f"{name} is one rank's part of a virtual-dataset snapshot; "
                            "read the master file beside its .parts folder")
    if fmt != FORMAT:
        raise SnapshotError(f"{name} has format {fmt!r}, expected {FORMAT!r}")
    g = f.get("particles")
    missing = [k for k in SNAPSHOT_FIELDS
               if g is None or (k not in g and k not in OPTIONAL_FIELDS)]
    if missing:
        raise SnapshotError(f"{name} lacks dataset(s) " + ", ".join(f"particles/{k}" for k in missing))
    x = g["x"]
    if x.ndim != 2 or not 1 <= x.shape[1] <= 3:
        raise SnapshotError(f"{name}: particles/x has shape {x.shape}, expected (N, d) with d in 1..3")
    n, dim = x.shape
    if "dim" in f.attrs and int(f.attrs["dim"]) != dim:
        raise SnapshotError(f"{name}: attribute dim = {int(f.attrs['dim'])} but particles/x "
                            f"has {dim} columns")
    for k in stored_fields(g):
        d = g[k]
        want = (n, dim) if FIELDS[k] == "vec" else (n,)
        if d.shape != want:
            raise SnapshotError(f"{name}: particles/{k} has shape {d.shape}, particles/x "
                                f"has {n} rows (expected {want})")
        if d.dtype.kind not in "fiu":
            raise SnapshotError(f"{name}: particles/{k} has non-numeric type {d.dtype}")
    if "rank_counts" in f.attrs and int(np.sum(f.attrs["rank_counts"])) != n:
        raise SnapshotError(f"{name}: rank_counts add up to {int(np.sum(f.attrs['rank_counts']))}, "
                            f"particles/x has {n} rows")
    if deep:
        _check_parts(f, path)
    return n, dim


def _check_parts(f, path) -> None:
    """Every source file of every virtual dataset exists and carries this snapshot's
    write_id (a part left from an older snapshot of the same name does not)."""
    import h5py
    name = repr(str(path))
    want = f.attrs.get("write_id")
    want = want.decode() if isinstance(want, bytes) else want
    seen = set()
    for k in stored_fields(f["particles"]):
        d = f["particles"][k]
        if not d.is_virtual:
            continue
        for src in d.virtual_sources():
            if src.file_name in seen:
                continue
            seen.add(src.file_name)
            p = Path(src.file_name)
            p = p if p.is_absolute() else Path(path).parent / p
            if not p.is_file():
                raise SnapshotError(f"{name}: part file {str(p)!r} of particles/{k} is missing")
            try:
                with h5py.File(p, "r") as pf:
                    got = pf.attrs.get("write_id")
            except OSError as exc:
                raise SnapshotError(f"{name}: part file {str(p)!r} cannot be read "
                                    f"({_one_line(exc)})") from None
            got = got.decode() if isinstance(got, bytes) else got
            if want is not None and got != want:
                raise SnapshotError(f"{name}: part file {str(p)!r} belongs to another write "
                                    f"(write_id {got!r}, expected {want!r})")


def decode_attrs(f) -> dict:
    attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    for k in JSON_ATTRS:
        if isinstance(attrs.get(k), str):
            attrs[k] = json.loads(attrs[k])
    return attrs


def open_snapshot(path, deep: bool = True):
    """Open ``path`` read-only and check it (:func:`check_snapshot`). Returns
    (h5py.File, N, d); the caller closes the file. Raises SnapshotError."""
    import h5py
    path = Path(path)
    if not path.is_file():
        raise SnapshotError(f"snapshot {str(path)!r} does not exist")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise SnapshotError(f"{str(path)!r} is not an HDF5 file or is corrupt "
                            f"({_one_line(exc)})") from None
    try:
        n, dim = check_snapshot(f, path, deep=deep)
    except SnapshotError:
        f.close()
        raise
    except (OSError, KeyError, ValueError, RuntimeError) as exc:
        f.close()
        raise SnapshotError(f"{str(path)!r} is corrupt ({_one_line(exc)})") from None
    return f, n, dim


def verify_snapshot(path, chunk_rows: int = 1 << 20) -> None:
    """Read every dataset of the snapshot ``path`` once, so that HDF5 checks the
    fletcher32 checksum of every chunk (snapshots written by psph >= 0.1 carry them;
    older ones have none to check); check the values are what a state can hold (finite
    x, m > 0). Raises SnapshotError with one line naming the dataset."""
    f, n, _ = open_snapshot(path, deep=True)
    name = repr(str(path))
    with f:
        g = f["particles"]
        for k in stored_fields(g):
            d = g[k]
            for a in range(0, max(n, 1), chunk_rows):
                try:
                    block = d[a: a + chunk_rows]
                except (OSError, ValueError, RuntimeError) as exc:
                    raise SnapshotError(f"{name}: particles/{k} is corrupt (rows {a} to "
                                        f"{min(a + chunk_rows, n) - 1}: {_one_line(exc)})") from None
                if k == "x" and not np.isfinite(block).all():
                    raise SnapshotError(f"{name}: particles/x holds non-finite positions")
                if k == "m" and not (block > 0).all():
                    raise SnapshotError(f"{name}: particles/m holds non-positive masses")


def read_snapshot(path) -> dict:
    """Read a snapshot of any write mode into a dict of arrays (``x``, ``v``, ``m``,
    ``rho``, ``e``, ``p``, ``id``, ``kind``) plus ``attrs`` (``config`` decoded from
    JSON). Virtual datasets read transparently. A missing, corrupt or foreign file
    raises SnapshotError with a one-line message."""
    f, _, _ = open_snapshot(path)
    try:
        with f:
            g = f["particles"]
            out = {k: g[k][...] for k in stored_fields(g)}
            attrs = decode_attrs(f)
    except (OSError, KeyError, ValueError) as exc:
        raise SnapshotError(f"{str(path)!r} cannot be read ({_one_line(exc)})") from None
    out["attrs"] = attrs
    return out
