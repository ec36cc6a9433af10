#!/usr/bin/env bash
# Set up psph in ./.venv on a Debian machine with Python >= 3.11.
#   bash scripts/setup.sh            the package, its runtime dependencies (CPU) and
#                                    matplotlib (extra 'plot', for tools/plot_*.py)
#   PSPH_EXTRAS=test,mpi bash scripts/setup.sh   plus test tools and MPI (Open MPI)
#   PSPH_NO_PLOT=1 bash scripts/setup.sh         without matplotlib
# Idempotent: a second run only checks.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

APT_TAG=setup
. scripts/apt.sh  # cwd is the repo root here

if [ ! -x .venv/bin/python ]; then
    if ! "$PY" -m venv .venv 2>/dev/null; then
        rm -rf .venv
        apt_install python3-venv
        "$PY" -m venv .venv
    fi
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null

extras=${PSPH_EXTRAS:-}
if [ -z "${PSPH_NO_PLOT:-}" ]; then
    extras="plot${extras:+,$extras}"
fi
if [[ ",$extras," == *",mpi,"* ]]; then
    # MPI from Debian; the PyPI mpi4py wheel loads Debian's libmpi.so.40 (Open MPI).
    command -v mpiexec >/dev/null || apt_install openmpi-bin libopenmpi-dev
fi
spec="."
[ -n "$extras" ] && spec=".[$extras]"
.venv/bin/python -m pip install -q -e "$spec"
echo "setup: psph installed in .venv ($(.venv/bin/python --version); extras: ${extras:-none});" \
     "run it as .venv/bin/python -m psph.run or .venv/bin/psph"
