"""numba's cache and the inlined pair functions (psph/schemes/__init__.py).

numba (cache=True) keys a compiled function on its own file, but common.py's pair
functions are inlined into kd.py, df.py and backends/cpu.py. On a copy of the package in
a temporary directory (its own in-tree numba cache): a KD right-hand side on a small
hand-built set; then kernel_f (dW/dr / r) in the copy's common.py is scaled by 2, so
KD's dv (AV and AC off: dv is linear in kernel_f) must double exactly:
  * control: with the stamp forged to match the edited sources, the package's cache
    check deletes nothing and the run gives the OLD dv: numba itself loads stale code
    (this is the bug; if a numba release fixes it, this assertion says so);
  * with the stamp of the unedited sources (what an edit leaves behind) the check
    deletes the cache of kd/df/common/cpu and the run gives 2 x the old dv.
Cost: two compiles of the KD loop, about 20-40 s.
"""
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from psph.schemes import STAMP_NAME, source_stamp

REPO = Path(__file__).resolve().parents[1]

SNIPPET = r"""
import numpy as np
from psph.backends.cpu import CPUBackend
from psph.config import RUN_PARAMS, Config
from psph.kernels import get_kernel
from psph.parallel.comm import SerialComm
from psph.parallel.domain import Domain
from psph.particles import ParticleSet
import psph
assert psph.__file__.startswith(__import__('sys').argv[1]), psph.__file__
vals = {p.name: p.default for p in RUN_PARAMS}
vals.update(gamma=1.4, kernel="C4O2", scheme="KD", H=0.1, av=False, ac=False)
cfg = Config(vals)
x = np.linspace(0.0, 1.0, 41) ** 1.3  # non-uniform spacing: non-zero forces
n = len(x)
ps = ParticleSet(1, x=x, m=np.full(n, 1.0 / n), e=np.linspace(1.0, 2.0, n))
dom = Domain(SerialComm(), 1, np.array([-np.inf]), np.array([np.inf]), (False,), cfg.H)
dom.exchange_halos(ps)
b = CPUBackend(get_kernel("C4O2", 1), cfg)
b.neighbours(ps)
ps.rho[:] = 1.0 + 0.3 * ps.x[:, 0]           # given, not summed: only the rhs loop runs
ps.p[:] = 0.4 * ps.rho * ps.e
ps.c[:] = np.sqrt(1.4 * ps.p / ps.rho)
b.rhs(ps)
print(repr(float(ps.dv[20, 0])))
"""


def _copy_files(root):
    return sorted((root / "psph" / "schemes").glob("*.py")) + [root / "psph" / "backends" / "cpu.py"]


def _run(root):
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "PYTHONPATH")}
    env.update(PYTHONPATH=str(root), NUMBA_NUM_THREADS="1")
    out = subprocess.run([sys.executable, "-c", SNIPPET, str(root)], cwd=root, env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return float(out.stdout.strip().splitlines()[-1])


def _write_stamps(root, stamp):
    for d in (root / "psph" / "schemes" / "__pycache__", root / "psph" / "backends" / "__pycache__"):
        if d.is_dir():
            (d / STAMP_NAME).write_text(stamp + "\n")


def test_editing_common_py_recompiles_the_loops(tmp_path):
    root = tmp_path / "pkg"
    shutil.copytree(REPO / "psph", root / "psph",
                    ignore=shutil.ignore_patterns("__pycache__", "*.nbi", "*.nbc"))
    dv0 = _run(root)
    assert dv0 != 0.0
    cached = list((root / "psph" / "schemes" / "__pycache__").glob("kd.*.nbi"))
    assert cached, "numba wrote no cache for kd.py"
    stamp_file = root / "psph" / "schemes" / "__pycache__" / STAMP_NAME
    assert stamp_file.read_text().strip() == source_stamp(_copy_files(root))

    common = root / "psph" / "schemes" / "common.py"
    src = common.read_text()
    m = re.search(r"def kernel_f\(.*?\n(\s+)return (.*?)\n", src, re.S)
    assert m, "kernel_f's return statement not found"
    edited = src[:m.start(2)] + f"2.0 * ({m.group(2)})" + src[m.end(2):]
    common.write_text(edited)

    # control: a stamp that matches the edited sources -> nothing deleted -> stale code
    _write_stamps(root, source_stamp(_copy_files(root)))
    dv_stale = _run(root)
    assert dv_stale == dv0, ("numba reloaded kd.py's cache after an edit of common.py "
                             "only; the stamp is then unnecessary", dv_stale, dv0)

    # the real case: the stamp is that of the sources before the edit (as the first
    # run left it)
    _write_stamps(root, source_stamp(_copy_files(root)).replace("a", "b") + "-old")
    dv_new = _run(root)
    assert dv_new == pytest.approx(2.0 * dv0, rel=1e-12), (dv_new, dv0)
