"""The README's shell commands run as written, on a temporary copy of the repository.

Every line of every ```bash block of README.md and docs/API.md, in order, runs through
``bash -c`` in one temporary copy (tracked files plus numba's __pycache__, with .venv a
link to this checkout's), so a command may use what an earlier one wrote (the restart
of out/sod/snap_0001.h5). Each must exit 0. The ```python blocks of docs/API.md run too.

The rules, and nothing else is changed:

* SKIP: commands that set up or test the environment itself or need what this machine
  lacks: ``bash scripts/setup.sh`` (the venv exists; a second pip install -e from the
  copy would re-point the shared editable install at it), ``bash scripts/test.sh`` (the
  whole suite, which includes this test), ``sbatch ...`` (no SLURM) and
  ``bash tools/slurm_local.sh`` (installs SLURM). In ``A && B`` a skipped part is
  dropped and the rest runs.
* LONG: commands known to take minutes on their defaults get extra ``--set`` keys
  appended (before any trailing comment), listed in LONG below: a shorter t_end or fewer
  particles, the same code path.
* MPI: ``mpirun -n N`` becomes ``mpirun -n 2``; without ``mpirun`` on PATH such lines
  are skipped. The environment has the container variables the README gives
  (OMPI_ALLOW_RUN_AS_ROOT, ..., oversubscribe) and NUMBA_NUM_THREADS=1.

Budget: under 3 minutes on 2 cores (each command also has a timeout).
"""
import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "docs" / "API.md"]

SKIP = (re.compile(r"^bash scripts/setup\.sh\b"), re.compile(r"^bash scripts/test\.sh\b"),
        re.compile(r"^sbatch\b"), re.compile(r"^bash tools/slurm_local\.sh\b"))
#: (pattern in the command, extra arguments): the commands known to be long
LONG = (
    (re.compile(r"psph\.run shu_osher\b"), "--set t_end=0.01"),
    (re.compile(r"psph\.run sphere\b"), "--set n_particles=2000 --set t_end=0.02"),
    (re.compile(r"psph\.run sod_spherical\b"), "--set n_sph=12 --set t_end=0.01"),
)
TIMEOUT_S = 400  # per command: a hang guard, not a speed target (timings are printed)


def blocks(path: Path, lang: str):
    """The fenced ```lang blocks of a Markdown file, as lists of lines."""
    out, cur = [], None
    for line in path.read_text().splitlines():
        if cur is None and line.strip() == f"```{lang}":
            cur = []
        elif cur is not None and line.strip() == "```":
            out.append(cur)
            cur = None
        elif cur is not None:
            cur.append(line)
    return out


def split_comment(line: str):
    """(command, trailing comment) for a README line (a '#' after whitespace, outside
    quotes, starts the comment)."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip(), line[i:]
    return line.rstrip(), ""


def rewrite(line: str, have_mpi: bool):
    """The command to run for one README line (the rules of the module doc), or None."""
    cmd, _ = split_comment(line)
    if not cmd.strip():
        return None
    parts = [p.strip() for p in cmd.split("&&")]
    parts = [p for p in parts if not any(r.search(p) for r in SKIP)]
    if not parts:
        return None
    out = []
    for p in parts:
        if re.match(r"^(mpirun|mpiexec)\b", p):
            if not have_mpi:
                return None
            p = re.sub(r"^(mpirun|mpiexec)\s+-n\s+\d+", r"\1 -n 2", p)
        for pat, extra in LONG:
            if pat.search(p):
                p = f"{p} {extra}"
        out.append(p)
    return " && ".join(out)


def commands(have_mpi: bool):
    for doc in DOCS:
        for block in blocks(doc, "bash"):
            for line in block:
                cmd = rewrite(line, have_mpi)
                if cmd:
                    yield doc.name, line, cmd


def test_rules_on_known_lines():
    assert rewrite("bash scripts/setup.sh && .venv/bin/python -m psph.run sod", True) == \
        ".venv/bin/python -m psph.run sod"
    assert rewrite("bash scripts/test.sh", True) is None
    assert rewrite("sbatch jobs/cpu.sbatch        # CPUs only", True) is None
    assert rewrite("mpirun -n 4 .venv/bin/python -m psph.run sphere --set a=1   # x", True) == \
        "mpirun -n 2 .venv/bin/python -m psph.run sphere --set a=1 " \
        "--set n_particles=2000 --set t_end=0.02"
    assert rewrite("mpirun -n 4 python -m psph.run sod", False) is None
    assert rewrite("printf 'a # b\\n' > f   # comment", True) == "printf 'a # b\\n' > f"


def _copy_repo(dst: Path) -> None:
    r = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT,
                       capture_output=True, text=True)
    if r.returncode == 0:
        files = r.stdout.split()
    else:  # not a git checkout (an unpacked archive): everything but outputs and caches
        skip = {".git", ".venv", "out", "__pycache__", ".numba_cache"}
        files = [str(p.relative_to(ROOT)) for p in ROOT.rglob("*")
                 if p.is_file() and not skip & set(p.relative_to(ROOT).parts)]
    for rel in files:
        src = ROOT / rel
        if src.is_file():
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / rel)
    for cache in (ROOT / "psph").rglob("__pycache__"):  # numba's compiled functions
        target = dst / cache.relative_to(ROOT)
        if not target.exists():
            shutil.copytree(cache, target)
    (dst / ".venv").symlink_to(ROOT / ".venv")


@pytest.mark.skipif(not (ROOT / ".venv" / "bin" / "python").exists(),
                    reason="needs the .venv made by scripts/setup.sh")
def test_readme_commands_run_as_written(tmp_path):
    work = tmp_path / "repo"
    work.mkdir()
    _copy_repo(work)
    have_mpi = shutil.which("mpirun") is not None
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("OMPI_COMM_WORLD", "PMI", "PMIX", "SLURM_"))}
    env.update(NUMBA_NUM_THREADS="1", OMPI_ALLOW_RUN_AS_ROOT="1",
               OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1", OMPI_MCA_rmaps_base_oversubscribe="1",
               PYTHONPATH=str(work))
    t0 = time.perf_counter()
    ran = []
    for doc, line, cmd in commands(have_mpi):
        t = time.perf_counter()
        r = subprocess.run(["bash", "-c", cmd], cwd=work, env=env, capture_output=True,
                           text=True, timeout=TIMEOUT_S)
        ran.append((round(time.perf_counter() - t, 1), cmd))
        assert r.returncode == 0, f"{doc}: {line!r} ran as {cmd!r}: exit {r.returncode}\n{r.stderr[-3000:]}"
        assert "Traceback" not in r.stderr, f"{doc}: {cmd!r}\n{r.stderr[-3000:]}"
    for block in blocks(ROOT / "docs" / "API.md", "python"):
        if not any(line.startswith("import psph") for line in block):
            continue  # an outline (the scene class), not a program
        t = time.perf_counter()
        r = subprocess.run([str(work / ".venv" / "bin" / "python"), "-c", "\n".join(block)],
                           cwd=work, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)
        ran.append((round(time.perf_counter() - t, 1), "docs/API.md python block"))
        assert r.returncode == 0, r.stderr[-3000:]
    total = time.perf_counter() - t0
    print("\n".join(f"{s:6.1f} s  {c}" for s, c in ran))
    assert len(ran) >= 10
    assert (work / "out" / "sod" / "restart_1" / "summary.json").is_file()
    assert (work / "sod.png").is_file()
    print(f"README commands: {total:.0f} s in all")
