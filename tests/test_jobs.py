"""The SLURM scripts run configurations the results say work.

For every jobs/*.sbatch: the default SCENE and ARGS (the script's own assignment lines,
evaluated by bash with a stand-in SLURM environment) resolve with psph.config.resolve,
and the kernel / scheme / DF variant they select is a known-good one for that scene:
  * in docs/stability.csv, every case run on that scene (the sphere's: vacuum_edge)
    has the row of this kernel, scheme and variant passed and within the suite's
    accuracy bounds (tools/stability_suite.py CASES[...].bounds);
  * in docs/sweep.csv no run of that scene with this kernel and scheme failed;
  * at least one of the two sources has a row for it (no evidence is no pass);
  * h_mode is fixed (where the config declares it): both CSVs hold fixed-H runs only
    (they were made before h_mode existed and have no h_mode column for the stability
    rows; the sweep's h_mode column is its own H scaling, ratio or fixed).
"""
import csv
import importlib.util
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from psph.config import parse_set, resolve
from psph.scenes import get_scene

REPO = Path(__file__).resolve().parents[1]
JOBS = sorted((REPO / "jobs").glob("*.sbatch"))
SLURM_ENV = {"SLURM_JOB_ID": "1", "SLURM_NNODES": "2", "SLURM_NTASKS": "4",
             "SLURM_CPUS_PER_TASK": "4", "PATH": "/usr/bin:/bin"}


def _suite():
    name = "psph_tools_stability_suite"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, REPO / "tools" / "stability_suite.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


def job_command(path):
    """(scene, [--set values]) of the script's default psph.run command."""
    lines = path.read_text().splitlines()
    assigns = [ln for ln in lines if re.match(r"^[A-Z_][A-Z0-9_]*=", ln)]
    run = [ln for ln in lines if "psph.run" in ln and "--restart" not in ln and not ln.startswith("#")]
    assert len(run) == 1, run
    assert '"$SCENE" $ARGS' in run[0], run[0]
    script = "\n".join(assigns) + '\nprintf "%s\\n" "$SCENE"; printf "%s\\n" "$ARGS"\n'
    out = subprocess.run(["bash", "-c", script], env=SLURM_ENV, capture_output=True, text=True,
                         check=True).stdout.splitlines()
    scene, args = out[0], shlex.split(out[1])
    sets = [args[i + 1] for i, a in enumerate(args) if a == "--set"]
    assert len(sets) * 2 == len(args), f"ARGS other than --set: {args}"
    return scene, sets


def test_every_job_is_found():
    assert {p.name for p in JOBS} >= {"gpu_node.sbatch", "cpu.sbatch", "multi_node.sbatch"}


@pytest.mark.parametrize("path", JOBS, ids=[p.name for p in JOBS])
def test_job_runs_a_known_good_configuration(path):
    scene, sets = job_command(path)
    cls = get_scene(scene)
    cfg = resolve(cls, {}, parse_set(sets))  # raises ConfigError on a bad key or value
    assert cfg.get("h_mode", "fixed") == "fixed", (path.name, "results exist for fixed H only")
    s = _suite()
    variant = "default"
    for name, (values, schemes) in s.VARIANTS.items():
        if name != "default" and cfg.scheme in schemes and all(
                str(cfg[k]) == v or cfg[k] == type(cfg[k])(v) for k, v in values.items()):
            variant = name
    rows = list(csv.DictReader(open(REPO / "docs" / "stability.csv")))
    cases = [c for c, case in s.CASES.items() if case.scene == scene]
    evidence = 0
    for case in cases:
        hits = [r for r in rows if (r["case"], r["kernel"], r["scheme"], r["variant"])
                == (case, cfg.kernel, cfg.scheme, variant)]
        assert hits, f"{path.name}: no stability row for {case} {cfg.scheme} {cfg.kernel} {variant}"
        r = hits[-1]
        assert r["status"] == "ok" and r["passed"] == "True", (path.name, case, r["reason"] or r["status"])
        assert not s.inaccuracy(r, s.CASES[case]), (path.name, case, s.inaccuracy(r, s.CASES[case]))
        evidence += 1
    sweep = [r for r in csv.DictReader(open(REPO / "docs" / "sweep.csv"))
             if (r["scene"], r["kernel"], r["scheme"]) == (scene, cfg.kernel, cfg.scheme)]
    failed = [r for r in sweep if r["status"] != "ok"]
    assert not failed, (path.name, failed[0]["status"])
    evidence += len(sweep)
    assert evidence, f"{path.name}: no stored result for {scene} {cfg.scheme} {cfg.kernel}"


def test_a_failing_configuration_is_rejected(tmp_path):
    """The check catches the configuration the GPU script used to run (sphere, DF C6O4:
    vacuum_edge fails with S_a < 0)."""
    bad = tmp_path / "bad.sbatch"
    text = (REPO / "jobs" / "gpu_node.sbatch").read_text()
    bad.write_text(re.sub(r'ARGS=\$\{ARGS:-"[^"]*"\}',
                          'ARGS=${ARGS:-"--set n_particles=16000000 --set kernel=C6O4 --set scheme=DF"}',
                          text))
    with pytest.raises(AssertionError):
        test_job_runs_a_known_good_configuration(bad)
