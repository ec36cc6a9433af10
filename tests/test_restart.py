"""Restart: a run of N steps and a run stopped at N/2 and restarted (into its own
restart_1 folder) give bit-identical particles; SIGTERM writes a restart snapshot and
exits 0; bad restart files are refused."""
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from psph.io.snapshot import read_snapshot
from psph.run import main

SOD = ["--set", "progress=false", "--set", "scheme=KD", "--set", "n_sph=500",
       "--set", "H=0.06", "--set", "dt=4e-4"]


def by_id(snap):
    o = np.argsort(snap["id"])
    return {k: v[o] for k, v in snap.items() if k != "attrs"}


@pytest.mark.parametrize("integrator", ["leapfrog", "rk2"])
def test_restart_is_bit_identical(tmp_path, capsys, integrator):
    full, half = tmp_path / "full", tmp_path / "half"
    opts = SOD + ["--set", f"integrator={integrator}"]
    assert main(["sod", *opts, "--set", "t_end=0.016", "-o", str(full)]) == 0
    assert main(["sod", *opts, "--set", "t_end=0.008", "-o", str(half)]) == 0
    assert main(["--restart", str(half / "snap_0001.h5"), "--set", "t_end=0.016"]) == 0
    assert not (half / "snap_0002.h5").exists()  # the restart writes into its own folder
    a = by_id(read_snapshot(full / "snap_0001.h5"))
    b = by_id(read_snapshot(half / "restart_1" / "snap_0002.h5"))
    assert read_snapshot(half / "restart_1" / "snap_0002.h5")["attrs"]["step"] == 40
    for k in ("x", "v", "e", "rho", "p", "dv", "de", "id"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_restart_rejects_bad_files(tmp_path, capsys):
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not an hdf5 file at all")
    assert main(["--restart", str(junk)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("psph: error: cannot restart:") and len(err.strip().splitlines()) == 1
    assert main(["--restart", str(tmp_path / "missing.h5")]) == 2
    import h5py
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["data"] = np.arange(3)
    assert main(["--restart", str(foreign)]) == 2
    assert "cannot restart" in capsys.readouterr().err


def test_sigterm_writes_restart_snapshot_and_exits_0(tmp_path):
    out = tmp_path / "sig"
    # dt = 1e-6: a long run that sod's validity (t_end <= 0.285) allows
    cmd = [sys.executable, "-m", "psph.run", "sod", *SOD, "--set", "t_end=0.28", "--set", "dt=1e-6",
           "-o", str(out)]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (out / "snap_0000.h5").exists() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(1.0)  # let it take some steps
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert "stopped by signal SIGTERM" in err
    snap = read_snapshot(out / "snap_restart.h5")
    assert snap["attrs"]["reason"] == "signal" and snap["attrs"]["step"] > 0
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] is True
    # and the run continues from it
    assert main(["--restart", str(out / "snap_restart.h5"), "--set", "progress=false",
                 "--set", f"t_end={snap['attrs']['time'] + 0.002}"]) == 0
