"""Snapshots on one rank: round trip in every mode that runs on one rank, the XDMF
descriptor, rejection of corrupt and foreign files, a crash between write and rename,
and the restart loader. (Two ranks: tests/test_io_mpi.py.)"""
import json
import os
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest

from psph.io import parallel
from psph.io.parallel import load_for_restart, write, write_xdmf
from psph.io.snapshot import FORMAT, SnapshotError, read_snapshot, write_snapshot
from psph.parallel.comm import SerialComm
from psph.particles import FROZEN, SNAPSHOT_FIELDS, ParticleSet

from helpers import crash_on_rename

ATTRS = {"time": 0.125, "step": 7, "scene": "sod", "kernel": "C4O4", "scheme": "KD",
         "config": {"kernel": "C4O4", "H": 0.02, "t_end": 0.2}}


def particles(dim, n, seed=0, id0=0):
    rng = np.random.default_rng(seed)
    kind = np.zeros(n, np.uint8)
    kind[::3] = FROZEN
    return ParticleSet(dim, x=rng.random((n, dim)), v=rng.normal(size=(n, dim)),
                       m=rng.random(n), e=rng.random(n), rho=rng.random(n) + 1,
                       p=rng.random(n), id=np.arange(id0, id0 + n), kind=kind)


def assert_same(snap, ps):
    for k in SNAPSHOT_FIELDS:
        np.testing.assert_array_equal(snap[k], getattr(ps, k)[: ps.n_owned], err_msg=k)


@pytest.mark.parametrize("mode", ["serial", "virtual"])
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_round_trip(tmp_path, mode, dim):
    ps = particles(dim, 11)
    ps.append_halos(ps.subset([0, 1]))  # halo copies are not written
    w = write(tmp_path / "snap_0003.h5", ps, SerialComm(), ATTRS, mode=mode)
    assert (w.mode, w.n_total, w.path.name) == (mode, 11, "snap_0003.h5")
    assert w.nbytes == 11 * (3 * 8 * dim + 7 * 8 + 8 + 1) and w.seconds > 0  # x v dv; m rho e p de H hdot; id; kind
    s = read_snapshot(w.path)
    assert_same(s, ps)
    a = s["attrs"]
    assert a["format"] == FORMAT and a["write_mode"] == mode and a["n_ranks"] == 1
    assert a["dim"] == dim and a["time"] == 0.125 and a["step"] == 7
    assert (a["scene"], a["kernel"], a["scheme"]) == ("sod", "C4O4", "KD")
    assert a["config"] == ATTRS["config"] and a["code_version"]
    assert list(a["rank_counts"]) == [11]
    with h5py.File(w.path) as f:  # the layout, read without psph
        g = f["particles"]
        assert g["x"].shape == (11, dim) and g["v"].shape == (11, dim)
        assert g["id"].dtype == np.int64 and g["kind"].dtype == np.uint8
        assert g["rho"].dtype == np.float64 and g["rho"].shape == (11,)
        assert json.loads(f.attrs["config"])["H"] == 0.02
        assert g["x"].is_virtual == (mode == "virtual")
    assert not list(tmp_path.rglob("*.tmp"))


def test_write_snapshot_keeps_its_api(tmp_path):
    ps = particles(3, 5)
    out = write_snapshot(tmp_path / "snap_0000.h5", ps, SerialComm(), ATTRS)
    assert out == tmp_path / "snap_0000.h5" and out.is_file()
    assert (tmp_path / "snap_0000.xmf").is_file()
    assert read_snapshot(out)["attrs"]["write_mode"] == "serial"


def test_virtual_snapshot_moves_with_its_folder(tmp_path, monkeypatch):
    """Part paths are relative: the folder can be moved and read from anywhere."""
    ps = particles(2, 6)
    (tmp_path / "a").mkdir()
    write(tmp_path / "a" / "snap_0000.h5", ps, SerialComm(), ATTRS, mode="virtual")
    os.rename(tmp_path / "a", tmp_path / "b")
    monkeypatch.chdir("/")
    assert_same(read_snapshot(tmp_path / "b" / "snap_0000.h5"), ps)


def test_mode_choice():
    c = SerialComm()
    assert parallel.choose_mode(c) == "serial"
    assert parallel.choose_mode(c, "virtual") == "virtual"
    with pytest.raises(ValueError, match="unknown snapshot write mode 'gather'"):
        parallel.choose_mode(c, "gather")
    with pytest.raises(ValueError, match="needs an MPI communicator"):
        parallel.choose_mode(c, "mpio")


# -- XDMF -------------------------------------------------------------------------------
def hdf_items(root):
    return [el for el in root.iter("DataItem") if el.get("Format") == "HDF"]


@pytest.mark.parametrize("mode", ["serial", "virtual"])
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_xdmf_names_every_field(tmp_path, mode, dim):
    n = 9
    write(tmp_path / "snap_0001.h5", particles(dim, n), SerialComm(), ATTRS, mode=mode)
    xmf = tmp_path / "snap_0001.xmf"
    root = ET.parse(xmf).getroot()  # well-formed XML
    assert root.tag == "Xdmf"
    grid = root.find("Domain/Grid")
    topo = grid.find("Topology")
    assert topo.get("TopologyType") == "Polyvertex" and topo.get("NumberOfElements") == str(n)
    assert float(grid.find("Time").get("Value")) == 0.125
    geo = grid.find("Geometry")
    assert geo.get("GeometryType") == {1: "X_Y", 2: "XY", 3: "XYZ"}[dim]
    names = {a.get("Name") for a in grid.findall("Attribute")}
    vel = {"v"} if dim == 3 else {f"v_{c}" for c in "xyz"[:dim]}
    assert names == {"rho", "e", "p", "m", "id", "kind"} | vel
    # every heavy-data reference names the master file and a dataset of that shape
    with h5py.File(tmp_path / "snap_0001.h5") as f:
        seen = set()
        for el in hdf_items(root):
            fname, dset = el.text.strip().split(":")
            assert fname == "snap_0001.h5"
            dims = tuple(int(d) for d in el.get("Dimensions").split())
            assert int(np.prod(dims)) == f[dset].size, dset
            prec = int(el.get("Precision"))
            assert prec == f[dset].dtype.itemsize, dset
            seen.add(dset.rsplit("/", 1)[1])
        assert seen == {"x", "v", "rho", "e", "p", "m", "id", "kind"}
    if dim == 1:  # y padded with zeros, inline
        inline = [el for el in geo.iter("DataItem") if el.get("Format") == "XML"]
        assert len(inline[0].text.split()) == n


def test_write_xdmf_from_an_existing_file(tmp_path):
    write(tmp_path / "s.h5", particles(3, 4), SerialComm(), ATTRS, xdmf=False)
    assert not (tmp_path / "s.xmf").exists()
    out = write_xdmf(tmp_path / "s.h5")
    grid = ET.parse(out).getroot().find("Domain/Grid")
    assert grid.find("Topology").get("NumberOfElements") == "4"


# -- corrupt and foreign files ----------------------------------------------------------
def _text(p):
    p.write_text("not hdf5 at all\n")


def _empty(p):
    p.write_bytes(b"")


def _foreign(p):
    with h5py.File(p, "w") as f:
        f["data"] = np.arange(3)


def _wrong_format(p):
    with h5py.File(p, "w") as f:
        f.attrs["format"] = "gadget-2"


def _missing(p):
    with h5py.File(p, "a") as f:
        del f["particles/rho"]


def _short(p):
    with h5py.File(p, "a") as f:
        e = f["particles/e"][:-1]
        del f["particles/e"]
        f["particles/e"] = e


def _dim(p):
    with h5py.File(p, "a") as f:
        f.attrs["dim"] = 2


def _truncated(p):
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])


def _bad_config(p):
    with h5py.File(p, "a") as f:
        f.attrs["config"] = "{not json"


CORRUPT = {"text": (_text, "not an HDF5 file"), "empty": (_empty, "not an HDF5 file"),
           "foreign": (_foreign, "not a psph snapshot"), "format": (_wrong_format, "gadget-2"),
           "missing": (_missing, "lacks dataset(s) particles/rho"),
           "short": (_short, "particles/e has shape (7,)"),
           "dim": (_dim, "attribute dim = 2"), "truncated": (_truncated, ""),
           "config": (_bad_config, "cannot be read")}


@pytest.mark.parametrize("case", sorted(CORRUPT))
def test_corrupt_or_foreign_file_is_rejected(tmp_path, case):
    p = tmp_path / "snap_0000.h5"
    write(p, particles(3, 8), SerialComm(), ATTRS, xdmf=False)
    spoil, words = CORRUPT[case]
    spoil(p)
    for load in (read_snapshot, lambda q: load_for_restart(q, SerialComm())):
        with pytest.raises(SnapshotError) as err:
            load(p)
        msg = str(err.value)
        assert "\n" not in msg and str(p) in msg and words in msg, msg


def test_missing_file_is_rejected(tmp_path):
    with pytest.raises(SnapshotError, match="does not exist"):
        read_snapshot(tmp_path / "nope.h5")


def test_virtual_snapshot_with_a_lost_or_foreign_part_is_rejected(tmp_path):
    p = tmp_path / "snap_0000.h5"
    write(p, particles(3, 8), SerialComm(), ATTRS, mode="virtual")
    (part,) = (tmp_path / "snap_0000.h5.parts").glob("rank_*.h5")
    with pytest.raises(SnapshotError, match="is one rank's part"):
        read_snapshot(part)
    # a part of another write put in its place
    other = tmp_path / "other.h5"
    write(other, particles(3, 8, seed=1), SerialComm(), ATTRS, mode="virtual")
    (other_part,) = (tmp_path / "other.h5.parts").glob("rank_*.h5")
    os.replace(other_part, part)
    with pytest.raises(SnapshotError, match="belongs to another write"):
        read_snapshot(p)
    part.unlink()
    with pytest.raises(SnapshotError, match="part file .* is missing") as err:
        read_snapshot(p)
    assert "\n" not in str(err.value)


# -- a crash between writing and renaming (tests/helpers.py: crash_on_rename) -----------
@pytest.mark.parametrize("mode", ["serial", "virtual"])
def test_kill_before_rename_leaves_earlier_snapshots_intact(tmp_path, monkeypatch, mode):
    ps0, ps1 = particles(3, 10, seed=0), particles(3, 12, seed=1)
    write(tmp_path / "snap_0000.h5", ps0, SerialComm(), ATTRS, mode=mode)
    write(tmp_path / "snap_0001.h5", ps0, SerialComm(), ATTRS, mode=mode)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()}
    crash_on_rename(monkeypatch, "snap_0002.h5")
    with pytest.raises(OSError, match="killed"):
        write(tmp_path / "snap_0002.h5", ps1, SerialComm(), ATTRS, mode=mode)
    # an overwrite of an existing snapshot killed the same way keeps the old one
    crash_on_rename(monkeypatch, "snap_0001.h5")
    with pytest.raises(OSError, match="killed"):
        write(tmp_path / "snap_0001.h5", ps1, SerialComm(), ATTRS, mode=mode)
    monkeypatch.undo()
    assert not (tmp_path / "snap_0002.h5").exists() and not (tmp_path / "snap_0002.xmf").exists()
    for name in ("snap_0000.h5", "snap_0001.h5"):
        assert (tmp_path / name).read_bytes() == before[name]
        assert_same(read_snapshot(tmp_path / name), ps0)
    # the next complete write of that name replaces it and drops the stale parts
    write(tmp_path / "snap_0001.h5", ps1, SerialComm(), ATTRS, mode=mode)
    assert_same(read_snapshot(tmp_path / "snap_0001.h5"), ps1)
    if mode == "virtual":
        assert len(list((tmp_path / "snap_0001.h5.parts").glob("rank_*.h5"))) == 1


# -- restart ----------------------------------------------------------------------------
def test_load_for_restart_one_rank(tmp_path):
    ps = particles(2, 25)
    p = write(tmp_path / "snap_0004.h5", ps, SerialComm(), ATTRS).path
    got, attrs = load_for_restart(p, SerialComm())
    assert got.n_owned == got.n == 25 and got.dim == 2 and attrs["step"] == 7
    for k in SNAPSHOT_FIELDS:
        np.testing.assert_array_equal(getattr(got, k), getattr(ps, k), err_msg=k)
    got, _ = load_for_restart(p, SerialComm(), lambda x0: np.zeros(len(x0), int), chunk_rows=4)
    np.testing.assert_array_equal(got.id, ps.id)
    with pytest.raises(SnapshotError, match="took 12 of its 25 particles"):
        load_for_restart(p, SerialComm(), lambda x0: (x0 >= np.sort(ps.x[:, 0])[12]).astype(int))
