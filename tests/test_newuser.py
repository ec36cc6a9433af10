"""What a new user runs into (the issue "As a new user finds it"): restarts that never
write over the run they continue, scenes that know until when they are valid, Ctrl-C,
--overwrite, corrupt snapshots, guard rails against runs that cannot be what was meant,
scene files, the Python API, the log file, and mpirun without mpi4py."""
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from psph.run import main

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "docs" / "examples" / "my_riemann.py"
# a small, fast sod (fixed H: the particle-spacing check applies)
SOD = ["--set", "progress=false", "--set", "scheme=KD", "--set", "n_sph=500",
       "--set", "H=0.06", "--set", "dt=4e-4", "--set", "h_mode=fixed"]


def cli(args, capsys):
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def one_line_error(err, *needles):
    assert err.startswith("psph: error: "), err
    assert len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err
    for n in needles:
        assert n in err, err


def digests(d: Path) -> dict:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob("*")) if p.is_file()}


def env1():
    return {**os.environ, "NUMBA_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}


# -- 1. restart into its own folder; valid_until -------------------------------------------
def test_restart_writes_a_new_folder_and_never_touches_the_run(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["sod", *SOD, "--set", "t_end=0.008", "-o", str(run)]) == 0
    before = digests(run)
    assert main(["--restart", str(run / "snap_0001.h5"), "--set", "t_end=0.012"]) == 0
    r1 = run / "restart_1"
    s1 = json.loads((r1 / "summary.json").read_text())
    assert s1["t"] == pytest.approx(0.012) and (r1 / "snap_0002.h5").is_file()
    assert (r1 / "psph.log").is_file()
    # a second restart of the same snapshot, and a restart of the restart: new siblings
    assert main(["--restart", str(run / "snap_0001.h5"), "--set", "t_end=0.010"]) == 0
    assert main(["--restart", str(r1 / "snap_0002.h5"), "--set", "t_end=0.016"]) == 0
    assert (run / "restart_2" / "summary.json").is_file()
    assert json.loads((run / "restart_3" / "summary.json").read_text())["t"] == pytest.approx(0.016)
    assert not (r1 / "restart_1").exists()
    # -o the run's own folder: refused even with --overwrite
    capsys.readouterr()
    code, _, err = cli(["--restart", run / "snap_0001.h5", "--set", "t_end=0.012",
                        "-o", run, "--overwrite"], capsys)
    assert code == 2
    one_line_error(err, "never overwritten")
    now = digests(run)
    assert {k: v for k, v in now.items() if not k.startswith("restart_")} == before


def test_valid_until_of_the_scenes():
    from psph.config import resolve
    from psph.exact.riemann import wave_positions
    from psph.scenes import SCENES, get_scene
    sod = get_scene("sod")
    cfg = resolve(sod)
    w = wave_positions((1.0, 0.0, 1.0), (0.125, 0.0, 0.1), 1.4, 1.0, x0=0.0)
    assert sod.valid_until(cfg) == pytest.approx(0.5 / w["right_shock"])  # shock: 1.7522
    assert sod.valid_until(cfg) == pytest.approx(0.28536, abs=1e-5)
    # the 123 problem: the head (-2 - 0.748) against the buffer drifting at -2
    dr = get_scene("double_rarefaction")
    assert dr.valid_until(resolve(dr)) == pytest.approx(0.5 / np.sqrt(1.4 * 0.4), rel=1e-9)
    so = get_scene("shu_osher")
    assert 1.8 < so.valid_until(resolve(so)) < 2.0
    for name, cls in SCENES.items():  # every default run is inside its validity
        c = resolve(cls)
        assert c.t_end <= cls.valid_until(c), name


def test_t_end_past_validity_refused_fresh_and_on_restart(tmp_path, capsys):
    code, _, err = cli(["sod", "--set", "t_end=0.3", "-o", tmp_path / "a"], capsys)
    assert code == 2
    one_line_error(err, "t_end=0.3", "t_end <= 0.2853", "frozen buffer")
    assert not (tmp_path / "a").exists()
    run = tmp_path / "run"
    assert main(["sod", *SOD, "--set", "t_end=0.004", "-o", str(run)]) == 0
    capsys.readouterr()
    code, _, err = cli(["--restart", run / "snap_0001.h5", "--set", "t_end=0.5"], capsys)
    assert code == 2
    one_line_error(err, "t_end=0.5", "allowed: t_end <=")
    assert not (run / "restart_1").exists()


# -- 2. SIGINT ------------------------------------------------------------------------------
def test_sigint_checkpoints_and_exits_130(tmp_path):
    out = tmp_path / "int"
    cmd = [sys.executable, "-m", "psph.run", "sod", *SOD, "--set", "t_end=0.28",
           "--set", "dt=1e-6", "-o", str(out)]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env=env1())
    deadline = time.time() + 120
    while not (out / "snap_0000.h5").exists() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    assert "stopped by signal SIGINT" in err and "--restart" in err
    from psph.io.snapshot import read_snapshot
    snap = read_snapshot(out / "snap_restart.h5")
    assert snap["attrs"]["reason"] == "signal" and snap["attrs"]["step"] > 0
    assert json.loads((out / "summary.json").read_text())["interrupted"] is True
    assert "stopped by signal SIGINT" in (out / "psph.log").read_text()


# -- 3. --overwrite -------------------------------------------------------------------------
def test_overwrite_removes_the_psph_files_and_nothing_else(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["sod", *SOD, "--set", "t_end=0.004", "--set", "snap_dt=0.001",
                 "-o", str(out)]) == 0
    assert (out / "snap_0004.h5").is_file()
    for name in ("snap_restart.h5", "snap_failed.h5", ".snap_0009.h5.tmp"):
        (out / name).write_bytes(b"old")
    parts = out / "snap_0007.h5.parts"
    parts.mkdir()
    (parts / "rank_00000.abcdef12.h5").write_bytes(b"old part")
    mine = {"notes.txt": "my notes", "snap_plot.png": "png", "analysis/a.h5": "mine",
            "config.toml": "kernel = 'C4O4'"}
    for k, v in mine.items():
        (out / k).parent.mkdir(exist_ok=True)
        (out / k).write_text(v)
    assert main(["sod", *SOD, "--set", "t_end=0.0008", "-o", str(out), "--overwrite"]) == 0
    names = {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()}
    assert names == {*mine, "snap_0000.h5", "snap_0000.xmf", "snap_0001.h5", "snap_0001.xmf",
                     "summary.json", "psph.log"}
    for k, v in mine.items():
        assert (out / k).read_text() == v
    assert json.loads((out / "summary.json").read_text())["t"] == pytest.approx(0.0008)
    # bad input with --overwrite destroys nothing
    before = digests(out)
    code, _, err = cli(["sod", *SOD, "--set", "kernel=C9O9", "-o", out, "--overwrite"], capsys)
    assert code == 2 and digests(out) == before


# -- 4. snapshot integrity ------------------------------------------------------------------
def test_snapshots_carry_checksums_and_a_zeroed_block_is_refused(tmp_path, capsys):
    import h5py
    run = tmp_path / "run"
    assert main(["sod", *SOD, "--set", "n_sph=40000", "--set", "H=0.002", "--set", "t_end=0",
                 "-o", str(run)]) == 0
    snap = run / "snap_0001.h5"
    with h5py.File(snap) as f:
        assert all(f["particles"][k].fletcher32 for k in f["particles"])
    data = bytearray(snap.read_bytes())
    assert len(data) > 200_000
    mid = len(data) // 2
    data[mid - 5000: mid + 5000] = bytes(10_000)
    bad = tmp_path / "bad" / "snap_0001.h5"
    bad.parent.mkdir()
    bad.write_bytes(bytes(data))
    capsys.readouterr()
    code, _, err = cli(["--restart", bad, "--set", "t_end=0.001"], capsys)
    assert code == 2
    one_line_error(err, "cannot restart", "corrupt")
    assert sorted(p.name for p in bad.parent.iterdir()) == ["snap_0001.h5"]
    import psph
    from psph.io.snapshot import SnapshotError
    with pytest.raises(SnapshotError, match="Fletcher32|corrupt|cannot be read"):
        psph.load(bad)


# -- 5. guard rails -------------------------------------------------------------------------
@pytest.mark.parametrize("args,needles", [
    (["sod", "--set", "n_sph=1000000000"], ["n_sph=1000000000", "GB", "lower n_sph"]),
    (["sod", "--set", "dt=1e-10"], ["dt=1e-10", "steps", "at most 1e+08"]),
    (["sod", "--set", "h_mode=fixed", "--set", "H=0.001"],
     ["H=0.001", "particle spacing", "no neighbours"]),
    (["sod", "--set", "snap_dt=1e-7", "--set", "dt=1e-7", "--set", "t_end=0.1"],
     ["snap_dt=1e-07", "snapshots"]),
    (["sod", "-o", ""], ["-o ''"]),
    (["sod", "-c", "."], ["is a directory"]),
    (["sod", "--no-such-flag"], ["unrecognized arguments: --no-such-flag"]),
    (["no_such_file.py"], ["scene file 'no_such_file.py' does not exist"]),
    (["sod", "--set", "gpu_dtype=mixed", "--set", "h_tol=1e-9"],
     ["h_tol=1e-09", "gpu_dtype=mixed", "h_tol >= 1e-07"]),
    (["sod", "--set", "gpu_dtype=half"], ["gpu_dtype='half'", "float64, float32, mixed"]),
])
def test_guard_rails_one_line_exit_2(args, needles, tmp_path):
    """In a child process with a timeout and a 6 GB address-space limit: without the
    checks these runs would take years, or memory until the OOM killer comes."""
    import resource

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (6 << 30, 6 << 30))

    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "psph.run", *args], cwd=tmp_path, env=env1(),
                       capture_output=True, text=True, timeout=60, preexec_fn=limit)
    assert r.returncode == 2, r.stderr[-2000:]
    one_line_error(r.stderr, *needles)
    assert time.perf_counter() - t0 < 30  # fails fast, before building anything
    assert list(tmp_path.iterdir()) == []


def test_warnings_for_legal_but_unintended(tmp_path, capsys):
    code, _, err = cli(["sod", *SOD, "--set", "snap_dt=1e-4", "--set", "t_end=0.0008",
                        "-o", tmp_path / "w"], capsys)
    assert code == 0
    assert "warning: snap_dt=0.0001 is smaller than dt=0.0004" in err
    code, _, err = cli(["sod", *SOD, "--set", "H=0.024", "--set", "t_end=0",
                        "-o", tmp_path / "h"], capsys)
    assert "warning: H=0.024 is only 1.5 particle spacings" in err


def test_version_and_list_into_a_closed_pipe(tmp_path):
    r = subprocess.run([sys.executable, "-m", "psph.run", "--version"], capture_output=True,
                       text=True, env=env1())
    assert r.returncode == 0 and r.stdout.strip() == "psph 0.1.0"
    r = subprocess.run(f"{sys.executable} -m psph.run --list | head -1", shell=True,
                       capture_output=True, text=True, env=env1())
    assert r.stdout == "scenes:\n"
    assert "Traceback" not in r.stderr and "BrokenPipe" not in r.stderr, r.stderr
    r = subprocess.run([sys.executable, "-m", "psph.run", "--list", "sod"], capture_output=True,
                       text=True, env=env1())
    assert "keys of scene sod:" in r.stdout and "keys of scene shu_osher" not in r.stdout


# -- 6. scene files, the Python API, the log file -------------------------------------------
def test_scene_file_by_path_and_by_option(tmp_path, capsys):
    out = tmp_path / "mine"
    code, _, err = cli([EXAMPLE, "--set", "t_end=0.01", "-o", out], capsys)
    assert code == 0, err
    s = json.loads((out / "summary.json").read_text())
    assert s["scene"] == "my_riemann" and s["metrics"]["L1_rho"] < 0.1
    code, _, err = cli(["--scene-file", EXAMPLE, "--set", "t_end=0.004", "--set", "p_l=5",
                        "-o", tmp_path / "mine5"], capsys)
    assert code == 0, err
    code, _, err = cli([EXAMPLE, "--set", "t_end=1", "-o", tmp_path / "long"], capsys)
    assert code == 2
    one_line_error(err, "t_end <= 0.13")
    # its restart takes the scene file too
    code, _, err = cli(["--restart", out / "snap_0001.h5", "--scene-file", EXAMPLE,
                        "--set", "t_end=0.012"], capsys)
    assert code == 0, err and (out / "restart_1" / "summary.json").is_file()
    broken = tmp_path / "broken.py"
    broken.write_text("import numpy\n\nraise RuntimeError('oops\\nsecond line')\n")
    code, _, err = cli([broken], capsys)
    assert code == 2
    one_line_error(err, "broken.py", ":3", "RuntimeError: oops second line")
    src = EXAMPLE.read_text().replace('name = "my_riemann"', 'name = "buggy"')
    line = "        m = 1.0 / c.n_sph"
    buggy = tmp_path / "buggy.py"
    buggy.write_text(src.replace(line, "        m = c.no_such_key"))
    code, _, err = cli([buggy, "-o", tmp_path / "bug"], capsys)
    assert code == 2
    one_line_error(err, "needs config key 'no_such_key'", "does not declare")
    buggy.write_text(src.replace(line, "        m = 1.0 / 0"))
    code, _, err = cli([buggy, "-o", tmp_path / "bug"], capsys)
    assert code == 2
    one_line_error(err, "scene 'buggy' failed while setting up", "buggy.py:", "ZeroDivisionError")
    assert not (tmp_path / "bug").exists()
    empty = tmp_path / "empty.py"
    empty.write_text("x = 1\n")
    code, _, err = cli([empty], capsys)
    assert code == 2
    one_line_error(err, "defines no Scene subclass")


def test_python_api_run_and_load(tmp_path):
    import psph
    cls = psph.load_scene_file(EXAMPLE)
    summary = psph.simulate(cls, outdir=tmp_path / "api", t_end=0.004, p_l=4.0,
                       log=lambda msg: None)
    assert summary["scene"] == "my_riemann" and summary["steps"] == 20
    snap = psph.load(tmp_path / "api" / "snap_0001.h5")
    assert snap["x"].shape[1] == 1 and len(snap["rho"]) == summary["n_particles"]
    assert snap["attrs"]["config"]["p_l"] == 4.0 and snap["attrs"]["time"] == pytest.approx(0.004)
    with pytest.raises(psph.ConfigError, match="not empty"):
        psph.simulate(cls, outdir=tmp_path / "api", t_end=0.004)
    with pytest.raises(psph.ConfigError, match="t_end <="):
        psph.simulate("sod", outdir=tmp_path / "x", t_end=1.0)
    try:
        import pandas  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="pip install pandas"):
            psph.load(tmp_path / "api" / "snap_0001.h5", frame=True)
    else:
        df = psph.load(tmp_path / "api" / "snap_0001.h5", frame=True)
        assert {"x", "vx", "rho"} <= set(df.columns) and df.attrs["scene"] == "my_riemann"


def test_log_file_has_what_the_run_prints(tmp_path, capsys):
    out = tmp_path / "log"
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1)}
    code, _, err = cli(["sod", *SOD, "--set", "t_end=0.0008", "-o", out], capsys)
    assert code == 0
    # main() in-process leaves the signal handlers as it found them (Ctrl-C still works)
    assert {s: signal.getsignal(s) for s in before} == before
    log = (out / "psph.log").read_text().splitlines()
    assert log[0].startswith("# ") and "psph.run sod" in log[0]
    printed = [line for line in err.splitlines() if line.startswith("psph:")]
    assert log[1:] == printed and any("done, 2 steps" in line for line in log)


# -- 7. mpirun without mpi4py ----------------------------------------------------------------
def _fake_mpi4py(tmp_path, kind):
    d = tmp_path / f"fake_{kind}" / "mpi4py"
    d.mkdir(parents=True)
    if kind == "missing":
        (d / "__init__.py").write_text("raise ImportError('No module named mpi4py (fake)')\n")
    else:  # an mpi4py of another MPI library: a singleton
        (d / "__init__.py").write_text("")
        (d / "MPI.py").write_text("class _W:\n    def Get_size(self):\n        return 1\n"
                                  "    def Get_rank(self):\n        return 0\n"
                                  "COMM_WORLD = _W()\n")
    return str(d.parent)


@pytest.mark.parametrize("kind", ["missing", "singleton"])
@pytest.mark.parametrize("var", [{"OMPI_COMM_WORLD_SIZE": "3", "OMPI_COMM_WORLD_RANK": "0"},
                                 {"PMI_SIZE": "3", "PMI_RANK": "0"},
                                 {"PMIX_RANK": "2"},
                                 {"MPI_LOCALNRANKS": "3"},
                                 {"SLURM_PROCID": "0", "SLURM_STEP_NUM_TASKS": "3",
                                  "SLURM_NTASKS": "3"}])
def test_mpi_launch_without_mpi_is_refused(tmp_path, kind, var):
    env = {k: v for k, v in env1().items() if not k.startswith(("OMPI_", "PMI", "SLURM_"))}
    env.update(var)
    env["PYTHONPATH"] = _fake_mpi4py(tmp_path, kind) + os.pathsep + str(ROOT)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "psph.run", "sod", "--set", "t_end=0",
                        "-o", str(out)], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2, r.stderr
    one_line_error(r.stderr, "MPI launcher", "same files")
    assert not out.exists()


def test_batch_script_without_srun_is_not_an_mpi_launch(tmp_path):
    """Inside an sbatch script (SLURM_PROCID=0, SLURM_NTASKS=4, no step) one process is
    one process: it runs."""
    env = {k: v for k, v in env1().items() if not k.startswith(("OMPI_", "PMI", "SLURM_"))}
    env.update(SLURM_PROCID="0", SLURM_NTASKS="4", SLURM_JOB_ID="1")
    env["PYTHONPATH"] = _fake_mpi4py(tmp_path, "missing") + os.pathsep + str(ROOT)
    r = subprocess.run([sys.executable, "-m", "psph.run", "--list", "sod"], capture_output=True,
                       text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
