"""Snapshot writers for one or many ranks, XDMF descriptors, and the restart loader.

One snapshot is one file ``snap_NNNN.h5`` with the layout of :mod:`psph.io.snapshot`,
written in one of three modes (stored in the attribute ``write_mode`` and returned in
:class:`Written`):

``serial``   one rank: one plain HDF5 file.
``mpio``     several ranks and an h5py built with MPI (``h5py.get_config().mpi``): all
             ranks open the one file with ``driver="mpio"``; rank r writes rows
             ``[o_r, o_r + n_r)`` of every dataset, ``o_r`` the exclusive prefix sum of
             the owned counts ``n_r``. Collective MPI-IO; a rank with no particles takes
             part with an empty selection.
``virtual``  several ranks, serial h5py (the PyPI wheel) or forced: rank r writes its
             particles to ``snap_NNNN.h5.parts/rank_RRRRR.WWWWWWWW.h5`` (plain files,
             no MPI-IO; W: the first 8 hex digits of the snapshot's write_id),
             then rank 0 writes ``snap_NNNN.h5`` whose datasets are HDF5 virtual
             datasets mapping row ranges to the part files (relative paths, so the
             snapshot folder can be moved). It reads as one file with any h5py.

Safety (all modes): every file is written as ``.NAME.tmp`` in its final folder, flushed
to disk (``fsync``) and renamed with ``os.replace`` (atomic on POSIX); the part files
first, the master last, then the ``.xmf``. A crash at any moment leaves the earlier
snapshots intact and no truncated file under a final name (at worst complete part
files without their master, or a leftover ``.tmp``). A master always names the
``write_id`` its parts carry, so a part left from an older snapshot of the same name is
detected on reading. Errors on any rank are gathered and raised on every rank, so no
rank waits forever in a collective after another one failed.

Restart: :func:`load_for_restart` gives each rank its particles, either the rows of
its slab (with ``domain_rank_of``) or a contiguous share of the file (the caller then
migrates them).
"""
from __future__ import annotations

import json
import os
import shutil
import time
import uuid
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__
from ..particles import FIELDS, SNAPSHOT_FIELDS, ParticleSet
from .snapshot import (FORMAT, PART_FORMAT, SnapshotError, _one_line, decode_attrs,
                       open_snapshot, stored_fields)

MODES = ("serial", "mpio", "virtual")
#: most bytes one rank moves in one HDF5 write call (MPI-IO counts are C ints)
MAX_CALL_BYTES = 1 << 30
#: fill values of virtual datasets where no part maps (never read from a complete file)
_FILL = {"f8": np.nan, "i8": -1, "u1": 255}


@dataclass(frozen=True)
class Written:
    """What :func:`write` did: the snapshot's path, the mode used, the global particle
    count, the bytes of all datasets, and the wall time of the collective write (from
    the first rank's start to the last rank's rename; the .xmf not included)."""
    path: Path
    mode: str
    n_total: int
    nbytes: int
    seconds: float

    @property
    def gb_per_s(self) -> float:
        return self.nbytes / self.seconds / 1e9 if self.seconds > 0 else float("inf")


def h5py_has_mpi() -> bool:
    import h5py
    return bool(h5py.get_config().mpi)


def choose_mode(comm, mode: str = "auto") -> str:
    """The write mode for ``comm``: "auto" picks "serial" on one rank, "mpio" on several
    when h5py has MPI and comm is an MPI communicator, else "virtual". A forced mode
    that cannot run here raises ValueError."""
    if mode == "auto":
        if comm.size == 1:
            return "serial"
        return "mpio" if comm.is_mpi and h5py_has_mpi() else "virtual"
    if mode not in MODES:
        raise ValueError(f"unknown snapshot write mode {mode!r}; allowed: auto, " + ", ".join(MODES))
    if mode == "serial" and comm.size > 1:
        raise ValueError("write mode 'serial' needs one rank; use 'mpio' or 'virtual'")
    if mode == "mpio" and not (comm.is_mpi and h5py_has_mpi()):
        raise ValueError("write mode 'mpio' needs an MPI communicator and an h5py built with "
                         "MPI (scripts/install_parallel_h5py.sh)")
    return mode


def _dtype(name):
    return "f8" if FIELDS[name] == "vec" else FIELDS[name]


def _shape(name, n, dim):
    return (n, dim) if FIELDS[name] == "vec" else (n,)


def _row_bytes(dim) -> int:
    return sum(np.dtype(_dtype(k)).itemsize * (dim if FIELDS[k] == "vec" else 1)
               for k in SNAPSHOT_FIELDS)


def tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp")


def parts_dir(path: Path) -> Path:
    return path.with_name(path.name + ".parts")


def xdmf_path(path: Path) -> Path:
    return path.with_suffix(".xmf")


def _attr_value(v):
    if v is None or isinstance(v, dict) or (isinstance(v, (list, tuple)) and any(
            isinstance(e, (dict, list, tuple, type(None))) for e in v)):
        return json.dumps(v, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
    return v


def _set_attrs(f, attrs: dict) -> None:
    for k, v in attrs.items():
        f.attrs[k] = v


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _collective(comm, fn, *args):
    """Run ``fn(*args)`` on this rank, then agree on failure: if it raised on any rank,
    raise on every rank (the lowest failing rank's message, as OSError, or SnapshotError
    if that one was). Returns fn's result."""
    out, err = None, None
    try:
        out = fn(*args)
    except Exception as exc:  # noqa: BLE001 - re-raised on every rank below
        err = (type(exc).__name__, _one_line(exc))
    errs = comm.allgather(err) if comm.size > 1 else [err]
    bad = [(r, e) for r, e in enumerate(errs) if e is not None]
    if bad:
        r, (kind, msg) = bad[0]
        where = f" (rank {r})" if comm.size > 1 else ""
        if kind == "SnapshotError":
            raise SnapshotError(msg + where)
        raise OSError(f"{kind}: {msg}{where}")
    return out


# -- writing -----------------------------------------------------------------------------
def write(path, ps, comm, attrs: dict, mode: str = "auto", xdmf: bool = True,
          fsync: bool = True) -> Written:
    """Write the owned particles ``[0, ps.n_owned)`` of every rank to the snapshot
    ``path`` (collective: every rank calls it with the same path, attrs and mode).

    ``attrs`` (time, step, scene, kernel, scheme, dim, config, ...) are stored as file
    attributes, dicts as JSON; rank 0's values are used. ``format``, ``code_version``,
    ``n_ranks``, ``write_mode``, ``rank_counts`` and ``write_id`` are added. With
    ``xdmf`` rank 0 writes ``path`` with suffix .xmf after the snapshot is in place.
    ``fsync`` flushes each file to disk before its rename (crash safety against a lost
    node, not only a killed process). Returns a :class:`Written`."""
    path = Path(path)
    mode = choose_mode(comm, mode)
    dim = ps.x.shape[1]
    n = int(ps.n_owned)
    comm.barrier()
    t0 = time.perf_counter()
    counts = np.array(comm.allgather(n), np.int64)
    offset = int(counts[: comm.rank].sum())
    n_total = int(counts.sum())
    meta = None
    if comm.rank == 0:
        meta = {k: _attr_value(v) for k, v in attrs.items()}
        meta.update(format=FORMAT, code_version=__version__, n_ranks=comm.size,
                    write_mode=mode, rank_counts=counts, write_id=uuid.uuid4().hex)
        meta.setdefault("dim", dim)
    meta = comm.bcast(meta)
    data = {k: np.ascontiguousarray(getattr(ps, k)[:n], dtype=_dtype(k)).reshape(_shape(k, n, dim))
            for k in SNAPSHOT_FIELDS}
    if mode == "mpio":
        _collective(comm, _write_mpio, path, data, counts, offset, meta, comm, fsync)
    elif mode == "virtual":
        _write_virtual(path, data, counts, offset, meta, comm, fsync)
    else:
        _collective(comm, _write_plain_snapshot, path, data, meta, fsync)
    seconds = comm.allreduce(time.perf_counter() - t0, "max")
    if xdmf:
        def xmf():
            if comm.rank == 0:
                write_xdmf(path, n_total, dim, meta.get("time"))
        _collective(comm, xmf)
    return Written(path, mode, n_total, n_total * _row_bytes(dim), seconds)


#: rows of one HDF5 chunk (each chunk carries a fletcher32 checksum, verified on read)
CHUNK_BYTES = 1 << 20


def _chunks(shape) -> tuple:
    """Chunk shape of a snapshot dataset: whole rows, about CHUNK_BYTES per chunk."""
    row = int(np.prod(shape[1:])) if len(shape) > 1 else 1
    rows = max(1, min(int(shape[0]), CHUNK_BYTES // (8 * row)))
    return (rows,) + tuple(shape[1:])


def _write_plain(target: Path, data: dict, attrs: dict, fsync: bool) -> None:
    """One plain HDF5 file with ``data`` and ``attrs``, written as .tmp and renamed."""
    import h5py
    tmp = tmp_name(target)
    with h5py.File(tmp, "w") as f:
        g = f.create_group("particles")
        for k in SNAPSHOT_FIELDS:
            a = data[k]
            g.create_dataset(k, data=a, fill_time="never", fletcher32=a.size > 0,
                             chunks=_chunks(a.shape) if a.size else None)
        _set_attrs(f, attrs)
    if fsync:
        _fsync(tmp)
    os.replace(tmp, target)


def _write_plain_snapshot(path, data, meta, fsync):
    _write_plain(path, data, meta, fsync)
    _after_rename(path, fsync, keep_parts=())


def _after_rename(path: Path, fsync: bool, keep_parts) -> None:
    """Rank 0, once the master is in place: drop part files no master names any more
    (a former virtual snapshot of this name), and make the renames durable."""
    pd = parts_dir(path)
    if pd.is_dir():
        if not keep_parts:
            shutil.rmtree(pd, ignore_errors=True)
        else:
            for p in pd.glob("rank_*.h5"):
                if p.name not in keep_parts:
                    p.unlink(missing_ok=True)
    if fsync:
        _fsync(path.parent)


def _write_mpio(path, data, counts, offset, meta, comm, fsync):
    import h5py
    from h5py import h5fd, h5p, h5s
    tmp = tmp_name(path)
    n, n_total = int(counts[comm.rank]), int(counts.sum())
    dim = data["x"].shape[1]
    dxpl = h5p.create(h5p.DATASET_XFER)
    dxpl.set_dxpl_mpio(h5fd.MPIO_COLLECTIVE)
    # every rank makes the same number of write calls per dataset (collective), each
    # at most MAX_CALL_BYTES on the rank with the most particles
    rows = max(1, MAX_CALL_BYTES // (8 * dim))
    n_calls = -(-int(counts.max()) // rows)
    with h5py.File(tmp, "w", driver="mpio", comm=comm.comm,
                   alignment_threshold=1 << 20, alignment_interval=1 << 20) as f:
        g = f.create_group("particles")
        # chunked with fletcher32 checksums (HDF5 >= 1.10.2 writes filtered datasets
        # collectively); every rank passes the same shape and chunks
        dsets = {k: g.create_dataset(k, shape=_shape(k, n_total, dim), dtype=_dtype(k),
                                     fill_time="never", fletcher32=n_total > 0,
                                     chunks=_chunks(_shape(k, n_total, dim)) if n_total else None)
                 for k in SNAPSHOT_FIELDS}
        _set_attrs(f, meta)  # collective metadata: identical on every rank (bcast)
        for k, d in dsets.items():
            a = data[k]
            for c in range(n_calls):
                lo, hi = min(c * rows, n), min((c + 1) * rows, n)
                fspace = d.id.get_space()
                if hi > lo:
                    count = (hi - lo,) + a.shape[1:]
                    fspace.select_hyperslab((offset + lo,) + (0,) * (a.ndim - 1), count)
                    mspace, buf = h5s.create_simple(count), a[lo:hi]
                else:  # nothing left here: an empty part of the collective write
                    fspace.select_none()
                    buf = np.zeros((1,) + a.shape[1:], a.dtype)
                    mspace = h5s.create_simple(buf.shape)
                    mspace.select_none()
                d.id.write(mspace, fspace, buf, dxpl=dxpl)
    if fsync:
        _fsync(tmp)  # each rank flushes what it wrote (a parallel file system caches per client)
    comm.barrier()
    if comm.rank == 0:
        os.replace(tmp, path)
        _after_rename(path, fsync, keep_parts=())


def _write_virtual(path, data, counts, offset, meta, comm, fsync):
    """Per-rank part files, then rank 0's master of virtual datasets (two collective
    steps: the master is written only when every part is in place)."""
    pd = parts_dir(path)
    # the write_id in the names keeps an older snapshot of this name readable until
    # the new master replaces it
    part_names = [f"rank_{r:05d}.{meta['write_id'][:8]}.h5" for r in range(comm.size)]

    def part():
        pd.mkdir(exist_ok=True)
        n = int(counts[comm.rank])
        _write_plain(pd / part_names[comm.rank], data, {
            "format": PART_FORMAT, "rank": comm.rank, "offset": offset, "count": n,
            "n_ranks": comm.size, "write_id": meta["write_id"], "master": path.name}, fsync)

    _collective(comm, part)

    def master():
        if comm.rank != 0:
            return
        import h5py
        dim = data["x"].shape[1]
        n_total = int(counts.sum())
        starts = np.concatenate([[0], np.cumsum(counts)])
        tmp = tmp_name(path)
        with h5py.File(tmp, "w") as f:
            g = f.create_group("particles")
            for k in SNAPSHOT_FIELDS:
                shape, dt = _shape(k, n_total, dim), _dtype(k)
                layout = h5py.VirtualLayout(shape=shape, dtype=dt)
                for r, c in enumerate(counts):
                    if c == 0:  # no part rows: nothing to map
                        continue
                    src = h5py.VirtualSource(f"{pd.name}/{part_names[r]}", f"particles/{k}",
                                             shape=_shape(k, int(c), dim), dtype=dt)
                    layout[int(starts[r]): int(starts[r + 1])] = src
                g.create_virtual_dataset(k, layout, fillvalue=_FILL[dt])
            _set_attrs(f, meta)
            f.attrs["parts"] = [f"{pd.name}/{p}" for p in part_names]
        if fsync:
            _fsync(tmp)
        os.replace(tmp, path)
        _after_rename(path, fsync, keep_parts=set(part_names))

    _collective(comm, master)


# -- XDMF ----------------------------------------------------------------------------------
_XDMF_TYPE = {"f8": ("Float", "8"), "i8": ("Int", "8"), "u1": ("UChar", "1")}


def xdmf_text(h5name: str, n: int, dim: int, time_value=None) -> str:
    """XDMF 2 description of a snapshot (file name ``h5name``, relative to the .xmf) as
    one Polyvertex grid of n points: geometry from /particles/x (3D: XYZ, 2D: XY, 1D:
    X_Y with y = 0), scalar attributes rho, e, p, m, id, kind, and v (3D: a vector;
    1D, 2D: scalars v_x, v_y)."""
    def item(parent, k, dims=None):
        nt, prec = _XDMF_TYPE[_dtype(k)]
        dims = dims or _shape(k, n, dim)
        el = ET.SubElement(parent, "DataItem", Dimensions=" ".join(map(str, dims)),
                           NumberType=nt, Precision=prec, Format="HDF")
        el.text = f"{h5name}:/particles/{k}"
        return el

    def column(parent, k, c):
        """Column c of the (n, dim) dataset k as an (n, 1) hyperslab."""
        hs = ET.SubElement(parent, "DataItem", ItemType="HyperSlab", Type="HyperSlab",
                           Dimensions=f"{n} 1")
        sel = ET.SubElement(hs, "DataItem", Dimensions="3 2", NumberType="Int", Format="XML")
        sel.text = f"0 {c} 1 1 {n} 1"  # start, stride, count (rows, columns)
        item(hs, k)

    root = ET.Element("Xdmf", Version="2.0")
    grid = ET.SubElement(ET.SubElement(root, "Domain"), "Grid", Name="particles",
                         GridType="Uniform")
    if time_value is not None:
        ET.SubElement(grid, "Time", Value=repr(float(time_value)))
    ET.SubElement(grid, "Topology", TopologyType="Polyvertex", NumberOfElements=str(n),
                  NodesPerElement="1")
    geo = ET.SubElement(grid, "Geometry", GeometryType={3: "XYZ", 2: "XY", 1: "X_Y"}[dim])
    if dim > 1:
        item(geo, "x")
    else:
        item(geo, "x", (n, 1))
        zeros = ET.SubElement(geo, "DataItem", Dimensions=f"{n} 1", NumberType="Float",
                              Precision="8", Format="XML")
        zeros.text = " ".join(["0"] * n)
    for k in ("rho", "e", "p", "m", "id", "kind"):
        a = ET.SubElement(grid, "Attribute", Name=k, AttributeType="Scalar", Center="Node")
        item(a, k)
    if dim == 3:
        a = ET.SubElement(grid, "Attribute", Name="v", AttributeType="Vector", Center="Node")
        item(a, "v")
    else:
        for c in range(dim):
            a = ET.SubElement(grid, "Attribute", Name=f"v_{'xyz'[c]}", AttributeType="Scalar",
                              Center="Node")
            column(a, "v", c)
    ET.indent(root, space=" ")
    return ('<?xml version="1.0" ?>\n<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>\n'
            + ET.tostring(root, encoding="unicode") + "\n")


def write_xdmf(path, n=None, dim=None, time_value=None) -> Path:
    """Write the .xmf beside the snapshot ``path`` (temporary name, then rename); n, dim
    and time are read from the snapshot when not given. Returns the .xmf path."""
    path = Path(path)
    if n is None or dim is None:
        f, n, dim = open_snapshot(path, deep=False)
        with f:
            time_value = f.attrs.get("time", time_value)
    out = xdmf_path(path)
    tmp = tmp_name(out)
    tmp.write_text(xdmf_text(path.name, n, dim, time_value))
    os.replace(tmp, out)
    return out


# -- restart -------------------------------------------------------------------------------
def load_for_restart(path, comm, domain_rank_of=None, chunk_rows: int = 1 << 20):
    """Read the snapshot ``path`` for a restart on ``comm`` (collective). Returns
    (ParticleSet of this rank's particles, all owned, no halos; attrs of the file).

    With ``domain_rank_of`` (a function x[:, 0] -> rank array, e.g. the new Domain's
    ``rank_of``), every rank reads x in chunks of ``chunk_rows`` rows and keeps the rows
    of its own slab (reading the other fields only of chunks that hold some): the
    result is already decomposed. Without it, rank r reads a contiguous share: its own
    rows of the old run when the file was written by as many ranks (``rank_counts``),
    else an even split; the caller then migrates (Domain.migrate) after setting cuts.
    ``c`` is not stored: it is 0 here; the first evaluation recomputes it for fluid
    particles (frozen ones need c = sqrt(gamma p / rho) from the caller).
    Any problem (missing, corrupt, foreign file, or ranks not accounting for every
    particle exactly once) raises SnapshotError on every rank."""
    path = Path(path)

    # rank 0 checks the part files once; every rank checks the structure it reads
    def check():
        if comm.rank == 0:
            f, _, _ = open_snapshot(path, deep=True)
            f.close()

    _collective(comm, check)
    out = _collective(comm, _read_mine, path, comm, domain_rank_of, chunk_rows)
    arrays, attrs, n_file = out
    n_got = comm.allreduce(int(len(arrays["id"])))
    if n_got != n_file:
        raise SnapshotError(f"{str(path)!r}: the ranks took {n_got} of its {n_file} particles "
                            "(domain_rank_of must map every x to exactly one rank)")
    ps = ParticleSet(arrays["x"].shape[1], **arrays)
    return ps, attrs


def _read_mine(path, comm, domain_rank_of, chunk_rows):
    f, n, dim = open_snapshot(path, deep=False)
    try:
        with f:
            return _read_rows(f, n, dim, comm, domain_rank_of, chunk_rows)
    except SnapshotError:
        raise
    except (OSError, KeyError, ValueError) as exc:
        raise SnapshotError(f"{str(path)!r} cannot be read ({_one_line(exc)})") from None


def _read_rows(f, n, dim, comm, domain_rank_of, chunk_rows):
    """This rank's rows of the open, checked snapshot f (see load_for_restart)."""
    g = f["particles"]
    attrs = decode_attrs(f)
    if domain_rank_of is None:
        counts = np.asarray(attrs.get("rank_counts", []), np.int64)
        if int(attrs.get("n_ranks", 0)) == comm.size and len(counts) == comm.size:
            bounds = np.concatenate([[0], np.cumsum(counts)])
        else:
            bounds = (np.arange(comm.size + 1) * n) // comm.size
        lo, hi = int(bounds[comm.rank]), int(bounds[comm.rank + 1])
        arrays = {k: g[k][lo:hi] for k in stored_fields(g)}
    else:
        pieces = {k: [] for k in stored_fields(g)}
        x = g["x"]
        for a in range(0, n, chunk_rows):
            b = min(a + chunk_rows, n)
            xa = x[a:b]  # whole rows: a contiguous read is faster than the strided x[a:b, 0]
            mine = np.flatnonzero(np.asarray(domain_rank_of(xa[:, 0])) == comm.rank)
            if not len(mine):
                continue
            lo, hi = a + int(mine[0]), a + int(mine[-1]) + 1  # one contiguous read
            every = len(mine) == hi - lo  # all rows in [lo, hi): no copy by index
            sel = slice(None) if every else mine - (lo - a)
            for k in pieces:
                if k == "x":
                    pieces[k].append(xa[lo - a: hi - a] if every else xa[mine])
                else:
                    pieces[k].append(g[k][lo:hi][sel])
        arrays = {k: (v[0] if len(v) == 1 else np.concatenate(v) if v else
                      np.zeros(_shape(k, 0, dim), _dtype(k))) for k, v in pieces.items()}
    return arrays, attrs, n
