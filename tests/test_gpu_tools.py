"""The GPU benchmarks of tools/ run (tiny sizes) wherever the GPU tests run: on a GPU, or
on the CPU simulation (PSPH_CUDA_SIM=1; their timings then mean nothing). A tool that
breaks when the backend changes (bench_gpu.py's particle class lacked H until the
simulation ran it) fails here instead of in a device session."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from psph.backends import gpu_available

pytestmark = [pytest.mark.gpu,
              pytest.mark.skipif(not gpu_available(), reason="needs CuPy and a CUDA device")]
ROOT = Path(__file__).resolve().parent.parent


def run_tool(*args, timeout=600):
    env = dict(os.environ)
    path = [str(ROOT)]
    if env.get("PSPH_CUDA_SIM", "") not in ("", "0"):
        path.insert(0, str(ROOT / "tests" / "simsite"))
    env["PYTHONPATH"] = os.pathsep.join(path + [env.get("PYTHONPATH", "")])
    r = subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=timeout)
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-3000:])
    return r.stdout


def test_bench_gpu_runs(tmp_path):
    out = tmp_path / "bench.json"
    run_tool("tools/bench_gpu.py", "--sizes", "1e4", "--no-max", "--nsub", "2",
             "--compact", "0", "--float32-at", "1e4", "--kd-at", "1e4", "--repeats", "1",
             "--warmup", "0", "--json", str(out))
    rows = json.loads(out.read_text())
    assert rows and all(r.get("finite", True) for r in (rows if isinstance(rows, list) else [rows]))


def test_bench_adaptive_with_ceiling_runs(tmp_path):
    out = tmp_path / "ba.json"
    run_tool("tools/bench_adaptive.py", "--n", "1e4", "--ngb", "60", "--t-end", "0.002",
             "--ceiling", "--variants", "adaptive-KD-lists", "adaptive-KD-lists-mixed",
             "fixed-KD", "--out", str(tmp_path / "runs"), "--json", str(out))
    got = json.loads(out.read_text())
    assert set(got["ceiling"]) == {"float64", "mixed"}
    assert [r["variant"] for r in got["variants"]] == ["adaptive-KD-lists",
                                                       "adaptive-KD-lists-mixed", "fixed-KD"]
    assert all(r["failed"] is None and r["of_ceiling"] > 0 for r in got["variants"])
    # the adaptive closure's sub-stages lie within its density stage; fixed H has none
    ms = [r["ms_per_step"] for r in got["variants"]]
    for m in ms[:2]:
        assert 0 < m["closure_first"] + m["closure_rest"] <= m["density"], m
    assert "closure_first" not in ms[2]
