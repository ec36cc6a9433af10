"""Command line: bad input gives one line naming the value and what is allowed, exit 2,
and nothing written; --list shows every key; a failing run stops with a snapshot."""
import json
import subprocess
import sys

import pytest

from psph.run import main


def run_cli(args, capsys):
    code = main(args)
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("args,needle", [
    (["sodd"], "unknown scene 'sodd' (did you mean 'sod'?)"),
    (["sod", "--set", "kernel=C4X4"], "kernel='C4X4' is not allowed (did you mean 'C4O4'?)"),
    (["sod", "--set", "scheme=XX"], "allowed: KD, DF"),
    (["sod", "--set", "H=-1"], "H=-1.0 is out of range; allowed: H > 0"),
    (["sod", "--set", "H=0"], "allowed: H > 0"),
    (["sod", "--set", "dt=0"], "allowed: dt > 0"),
    (["sod", "--set", "t_end=-1"], "allowed: t_end >= 0"),
    (["sod", "--set", "alpha=-0.1"], "allowed: alpha >= 0"),
    (["sod", "--set", "kernal=C4O4"], "unknown config key 'kernal' (did you mean 'kernel'?)"),
    (["sod", "--set", "H=abc"], "H='abc' is not a valid float"),
    (["sod", "--set", "H=nan"], "must be a finite number"),
    (["sod", "--set", "av=maybe"], "av='maybe' is not a valid bool"),
    (["sod", "--set", "n_sph=10.5"], "n_sph='10.5' is not a valid int"),
    (["sod", "--set", "n_sph=1.05e1"], "n_sph='1.05e1' is not a valid int"),
    (["sod", "--set", "n_sph=1e400"], "n_sph='1e400' is not a valid int"),
    (["sod", "--set", "H"], "not of the form KEY=VALUE"),
    (["sod", "--set", "x0=2"], "x0=2.0 is out of range"),
    (["sod", "--set", "integrator=euler"], "allowed: leapfrog, rk2"),
    ([], "no scene given"),
])
def test_bad_input_one_line_exit_2(args, needle, tmp_path, capsys):
    out = tmp_path / "out"
    code, _, err = run_cli(args + ["-o", str(out)], capsys)
    assert code == 2
    assert needle in err, err
    assert len(err.strip().splitlines()) == 1 and err.startswith("psph: error: ")
    assert not out.exists()


def test_bad_toml(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("kernel = \n")
    code, _, err = run_cli(["sod", "-c", str(bad), "-o", str(tmp_path / "o")], capsys)
    assert code == 2 and "is not valid TOML" in err
    bad.write_text("[numerics]\nH = 0.1\n")
    code, _, err = run_cli(["sod", "-c", str(bad), "-o", str(tmp_path / "o")], capsys)
    assert code == 2 and "flat" in err
    code, _, err = run_cli(["sod", "-c", str(tmp_path / "none.toml")], capsys)
    assert code == 2 and "does not exist" in err


def test_existing_output_is_never_clobbered(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "precious.h5").write_text("keep me")
    code, _, err = run_cli(["sod", "--set", "t_end=0", "-o", str(out)], capsys)
    assert code == 2 and "exists and is not empty" in err and "--overwrite" in err
    assert (out / "precious.h5").read_text() == "keep me"
    assert sorted(p.name for p in out.iterdir()) == ["precious.h5"]


def test_unwritable_output(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    code, _, err = run_cli(["sod", "-o", str(f)], capsys)
    assert code == 2 and "is not a directory" in err
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    import os
    if os.geteuid() == 0:
        pytest.skip("root can write anywhere; the permission check cannot be exercised")
    code, _, err = run_cli(["sod", "-o", str(ro / "sub")], capsys)
    assert code == 2 and "cannot be written" in err


def test_list_shows_everything(capsys):
    code, out, _ = run_cli(["--list"], capsys)
    assert code == 0
    for word in ("sod", "shu_osher", "C6O6", "C2O2", "KD", "DF", "alpha_tc", "eps_df",
                 "s_floor", "n_sph", "dt_mode", "integrator"):
        assert word in out


def test_layers_scene_toml_set(tmp_path):
    from psph.config import load_toml, parse_set, resolve
    from psph.scenes import get_scene
    f = tmp_path / "c.toml"
    f.write_text('kernel = "C6O4"\nalpha = 0.7\nH = 0.03\n')
    cfg = resolve(get_scene("sod"), load_toml(f), parse_set(["alpha=0.9"]))
    assert cfg.kernel == "C6O4" and cfg.alpha == 0.9 and cfg.H == 0.03
    assert resolve(get_scene("sod")).H == 0.02  # scene default
    assert resolve(get_scene("shu_osher")).t_end == 1.8


def test_short_run_writes_outputs(tmp_path, capsys):
    out = tmp_path / "run"
    code, _, err = run_cli(["sod", "--set", "t_end=0.002", "--set", "progress=false",
                            "-o", str(out)], capsys)
    assert code == 0, err
    s = json.loads((out / "summary.json").read_text())
    assert s["steps"] == 20 and s["scene"] == "sod" and s["kernel"] == "C4O4"
    assert s["particle_updates_per_s"] > 0 and "L1_rho" in s["metrics"]
    import h5py
    with h5py.File(out / "snap_0001.h5") as f:
        assert f.attrs["step"] == 20 and abs(f.attrs["time"] - 0.002) < 1e-15
        assert json.loads(f.attrs["config"])["kernel"] == "C4O4"
        n = f["particles/x"].shape[0]
        for name in ("v", "m", "rho", "e", "p", "id"):
            assert f["particles"][name].shape[0] == n
    assert not list(out.glob(".*tmp"))


def test_blowup_stops_with_message_and_snapshot(tmp_path, capsys):
    """A time step far too large for the Sod setup must stop at a named step with the
    particle's values and leave snap_failed.h5."""
    out = tmp_path / "fail"
    code, _, err = run_cli(["sod", "--set", "dt=0.02", "--set", "t_end=0.2",
                            "--set", "progress=false", "-o", str(out)], capsys)
    assert code == 3, err
    assert "run failed at step" in err and "particle id" in err
    assert (out / "snap_failed.h5").exists()
    s = json.loads((out / "summary.json").read_text())
    assert s["failed"].startswith("step ")


def test_module_entry_point():
    r = subprocess.run([sys.executable, "-m", "psph.run", "nosuch"], capture_output=True, text=True)
    assert r.returncode == 2 and "unknown scene 'nosuch'" in r.stderr
    assert "Traceback" not in r.stderr


def test_whole_numbers_in_float_notation_are_ints():
    """--set n_particles=1e6 means 1000000 (as users write it); 1.05e1 is refused above."""
    from psph.config import resolve
    from psph.scenes import get_scene
    cfg = resolve(get_scene("sphere"), {}, {"n_particles": "1e6", "n_ngb": "80"})
    assert cfg.n_particles == 1000000 and isinstance(cfg.n_particles, int)
