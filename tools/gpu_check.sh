#!/usr/bin/env bash
# Every GPU check in one call, ending with one table (tier, passed / failed / skipped,
# the largest relative difference GPU vs CPU measured in float64, float32 and mixed):
#   unit     tests/test_gpu.py: NVRTC compiles every specialisation; single evaluations
#            (density, EOS, KD/DF right-hand sides) against numba, every kernel/dim;
#            tests/test_bench_ceiling.py (the ceiling loops are psph's); the benchmarks'
#            smoke test (tests/test_gpu_tools.py) is left to CI's simulated GPU, as the
#            device call runs the benchmarks themselves
#   driver   tests/test_gpu_driver.py: whole runs (sod, small sphere, restart, float32)
#   mpi      the 2-rank GPU test of tests/test_gpu_driver.py under mpiexec -n 2 (both
#            ranks share the GPU)
#   compare  sod and a small sphere through `python -m psph.run` on --backend cpu and
#            gpu, particles matched by id (tools/compare_runs.py, as tools/gpu_validate.sh)
# Without a GPU everything that needs one is reported as skipped (NVRTC compile tests
# still run where CuPy and NVRTC are installed).
# Usage (repo root): [PY=python3] [OUT=/tmp/gpu_check] bash tools/gpu_check.sh
# On a machine without a GPU, PSPH_CUDA_SIM=1 PYTHONPATH=$PWD/tests/simsite runs it all on
# the CPU simulation of tests/cudasim.py (the kernels' logic, not the device); the
# table then says SIMULATED.
# Uses the python in $PY as it is (cupy, numba, h5py, mpi4py, pytest); installs nothing.
set -uo pipefail
PY=${PY:-python3}
OUT=${OUT:-/tmp/gpu_check}
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
rm -rf "$OUT"; mkdir -p "$OUT"
export PSPH_GPU_REPORT=$OUT/unit_report.json PSPH_GPU_REPORT_DRIVER=$OUT/driver_report.json

if $PY -c "from psph.backends import gpu_available; import sys; sys.exit(0 if gpu_available() else 1)"; then
    HAVE_GPU=1
    command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
else
    HAVE_GPU=0
    echo "gpu_check: no usable GPU (CuPy + CUDA device); GPU tiers report skips"
fi

echo "== unit: tests/test_gpu.py, test_bench_ceiling.py"
$PY -m pytest -q -rs -p no:cacheprovider tests/test_gpu.py tests/test_bench_ceiling.py --junitxml="$OUT/unit.xml" 2>&1 | tail -15
echo "== driver: tests/test_gpu_driver.py"
$PY -m pytest -q -rs -p no:cacheprovider tests/test_gpu_driver.py --junitxml="$OUT/driver.xml" 2>&1 | tail -15

echo "== mpi: 2 ranks sharing one GPU"
if ! command -v mpiexec >/dev/null; then
    echo "mpi: no mpiexec" > "$OUT/mpi.skip"
elif ! $PY -c "import mpi4py" 2>/dev/null; then
    echo "mpi: no mpi4py" > "$OUT/mpi.skip"
elif [ "$HAVE_GPU" = 0 ]; then
    echo "mpi: no GPU" > "$OUT/mpi.skip"
else
    # pytest-mpi, where installed, adds --with-mpi; the test itself needs only mpi4py
    WITH=""; $PY -c "import pytest_mpi" 2>/dev/null && WITH="--with-mpi"
    mpiexec -n 2 bash -c "$PY -m pytest -q -p no:cacheprovider $WITH -m mpi tests/test_gpu_driver.py \
        --junitxml=$OUT/mpi_rank\${OMPI_COMM_WORLD_RANK:-\${PMI_RANK:-0}}.xml" 2>&1 | tail -15
    [ -f "$OUT/mpi_rank0.xml" ] && cp "$OUT/mpi_rank0.xml" "$OUT/mpi.xml"
fi
[ -f "$OUT/mpi.skip" ] && cat "$OUT/mpi.skip"

echo "== compare: psph.run on cpu and gpu (tools/compare_runs.py)"
: > "$OUT/compare.txt"
if [ "$HAVE_GPU" = 1 ]; then
    W=$OUT/runs
    # mood = false on both: the a posteriori fallback is the CPU backend's only
    SPH="--set n_particles=20000 --set kernel=C4O2 --set scheme=KD --set t_end=0.3 --set progress=false --set mood=false"
    for b in cpu gpu; do
        $PY -m psph.run sod --backend $b --set progress=false --set mood=false -o "$W/sod_$b" > "$W.sod_$b.log" 2>&1 \
            || echo "run sod $b: FAILED (see $W.sod_$b.log)" >> "$OUT/compare.txt"
        $PY -m psph.run sphere --backend $b $SPH -o "$W/sph_$b" > "$W.sph_$b.log" 2>&1 \
            || echo "run sphere $b: FAILED (see $W.sph_$b.log)" >> "$OUT/compare.txt"
    done
    for name in sod sph; do
        a=$(ls "$W/${name}_cpu"/snap_*.h5 2>/dev/null | tail -1); g=$(ls "$W/${name}_gpu"/snap_*.h5 2>/dev/null | tail -1)
        if [ -n "$a" ] && [ -n "$g" ]; then
            echo "## $name" >> "$OUT/compare.txt"
            $PY tools/compare_runs.py "$g" "$a" >> "$OUT/compare.txt" 2>&1 || echo "compare $name: FAILED" >> "$OUT/compare.txt"
        else
            echo "compare $name: FAILED (no final snapshot)" >> "$OUT/compare.txt"
        fi
    done
    cat "$OUT/compare.txt"
fi

$PY - "$OUT" "$HAVE_GPU" <<'PY'
import json, re, sys
import xml.etree.ElementTree as ET
from pathlib import Path
out, have_gpu = Path(sys.argv[1]), sys.argv[2] == "1"


def counts(xml):
    if not xml.exists():
        return None
    root = ET.parse(xml).getroot()
    suites = [root] if root.tag == "testsuite" else list(root.iter("testsuite"))
    tot = {k: sum(int(s.get(k, 0)) for s in suites) for k in ("tests", "failures", "errors", "skipped")}
    return tot["tests"] - tot["failures"] - tot["errors"] - tot["skipped"], tot["failures"] + tot["errors"], tot["skipped"]


def walk(obj, key=""):
    """(key path, number) of every number in a nested report."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from walk(v, f"{key} {k}")
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        yield key, float(obj)


def max_rel(report_path):
    """(float64, float32, mixed) maxima over a JSON report; '_plain' fields (DF before
    the S_a normalisation, see tests/test_gpu.py), absolute restart differences and the
    simulated host-read counts left out."""
    if not report_path.exists():
        return None, None, None
    best = {"float64": None, "float32": None, "mixed": None}
    for k, v in walk(json.loads(report_path.read_text())):
        if k.endswith("_plain") or "max_abs_diff" in k or "host reads" in k:
            continue
        kind = "float32" if "float32" in k else "mixed" if "mixed" in k else "float64"
        best[kind] = v if best[kind] is None else max(best[kind], v)
    return best["float64"], best["float32"], best["mixed"]


def fmt(v):
    return "" if v is None else f"{v:.2e}"


rows = []
for tier, xml, rep in (("unit (test_gpu, test_bench_ceiling)", "unit.xml", "unit_report.json"),
                       ("driver (tests/test_gpu_driver.py)", "driver.xml", "driver_report.json"),
                       ("mpi: 2 ranks, one GPU", "mpi.xml", None)):
    c = counts(out / xml)
    f64, f32, fmx = max_rel(out / rep) if rep else (None, None, None)
    if c is None:
        skip = (out / "mpi.skip").read_text().strip() if (out / "mpi.skip").exists() else "did not run"
        rows.append((tier, "", "", f"all ({skip})", "", "", ""))
    else:
        rows.append((tier, *map(str, c), fmt(f64), fmt(f32), fmt(fmx)))
cmp_txt = (out / "compare.txt").read_text() if (out / "compare.txt").exists() else ""
if not have_gpu:
    rows.append(("compare (psph.run cpu vs gpu)", "", "", "all (no GPU)", "", "", ""))
else:
    # a compared run passes when every field agrees to 1e-9 of its largest value (the
    # driver tests' F64_PARTICLE_TOL: float64 rounding grown over a run)
    n_ok = n_fail = 0
    diffs = []
    for block in re.split(r"^## ", cmp_txt, flags=re.M)[1:]:
        d = [float(x) for x in re.findall(r"max \|diff\| / max \|f\| = (\S+)", block)]
        diffs += d
        if d and max(d) < 1e-9 and "FAILED" not in block:
            n_ok += 1
        else:
            n_fail += 1
    n_fail += len(re.findall(r"^run .*FAILED", cmp_txt, re.M))
    rows.append(("compare (psph.run cpu vs gpu, < 1e-9)", str(n_ok), str(n_fail), "0",
                 fmt(max(diffs) if diffs else None), "", ""))
head = ("tier", "passed", "failed", "skipped", "max rel diff float64", "float32", "mixed")
import os
if os.environ.get("PSPH_CUDA_SIM", "") not in ("", "0"):
    print("\nSIMULATED GPU (tests/cudasim.py: the CUDA sources compiled by g++ and run on "
          "the CPU): not a device result")
print("\n| " + " | ".join(head) + " |\n|" + "---|" * len(head))
for r in rows:
    print("| " + " | ".join(r) + " |")
failed = sum(int(r[2]) for r in rows if r[2].isdigit())
sys.exit(1 if failed else 0)
PY
