#!/usr/bin/env bash
# Run the whole test suite: serial tests, the GPU tests on the CPU (tests/cudasim.py),
# then the MPI tests on 2 ranks (CPU, and the simulated GPU) and 3 ranks.
# Sets everything up first (scripts/setup.sh with the test and mpi extras).
# Fails if any tier fails or collects no tests (pytest exit code 5).
set -uo pipefail
cd "$(dirname "$0")/.."
PSPH_EXTRAS=test,mpi bash scripts/setup.sh || exit 1
PY=.venv/bin/python
# h5py built with MPI (collective 'mpio' snapshots); the wheel is cached after one build
bash scripts/install_parallel_h5py.sh $PY || exit 1
export NUMBA_CACHE_DIR=${NUMBA_CACHE_DIR:-$PWD/.numba_cache}
status=0

echo "== serial tests"
$PY -m pytest -q --color=no -p no:cacheprovider tests
rc=$?; [ $rc -ne 0 ] && { echo "serial tests failed (pytest exit $rc)"; status=1; }

echo "== GPU tests on the CPU (tests/cudasim.py: the CUDA sources through g++, no device)"
# the CUDA kernels' logic and launch arguments; not the device's speed, memory or races
command -v g++ >/dev/null || { APT_TAG=test . scripts/apt.sh; apt_install g++; }
PSPH_CUDA_SIM=1 $PY -m pytest -q --color=no -p no:cacheprovider tests/test_gpu.py tests/test_gpu_driver.py \
    tests/test_bench_ceiling.py tests/test_gpu_tools.py
rc=$?; [ $rc -ne 0 ] && { echo "simulated GPU tests failed (pytest exit $rc)"; status=1; }

echo "== MPI tests, 2 ranks (h5py MPI: $($PY -c 'import h5py; print(h5py.get_config().mpi)'))"
export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
export OMPI_MCA_rmaps_base_oversubscribe=1 NUMBA_NUM_THREADS=1
# Each rank runs pytest; rank 0's report is kept, the others go to a log.
timeout -k 10 1200 mpiexec -n 2 bash -c '
  if [ "${OMPI_COMM_WORLD_RANK:-0}" = 0 ]; then
    exec '"$PY"' -m pytest -q --color=no -p no:cacheprovider --with-mpi -m mpi tests
  else
    exec '"$PY"' -m pytest -q --color=no -p no:cacheprovider --with-mpi -m mpi tests > mpi_rank1.log 2>&1
  fi'
rc=$?; [ $rc -ne 0 ] && { echo "MPI tests failed (exit $rc; rank 1 log: mpi_rank1.log)"; status=1; }

echo "== MPI tests, 2 ranks sharing one simulated GPU"
PSPH_CUDA_SIM=1 OMP_NUM_THREADS=1 timeout -k 10 600 mpiexec -n 2 bash -c '
  if [ "${OMPI_COMM_WORLD_RANK:-0}" = 0 ]; then
    exec '"$PY"' -m pytest -q --color=no -p no:cacheprovider --with-mpi -m mpi tests/test_gpu_driver.py
  else
    exec '"$PY"' -m pytest -q --color=no -p no:cacheprovider --with-mpi -m mpi tests/test_gpu_driver.py > mpi_gpu_rank1.log 2>&1
  fi'
rc=$?; [ $rc -ne 0 ] && { echo "simulated GPU MPI tests failed (exit $rc)"; status=1; }

echo "== MPI tests, 3 ranks: runs equal to one rank"
timeout -k 10 900 mpiexec -n 3 bash -c '
  if [ "${OMPI_COMM_WORLD_RANK:-0}" = 0 ]; then
    exec '"$PY"' -m pytest -q --color=no -p no:cacheprovider --with-mpi -m mpi -k ranks_equal tests
  else
    exec '"$PY"' -m pytest -q --color=no -p no:cacheprovider --with-mpi -m mpi -k ranks_equal tests > mpi_rank$OMPI_COMM_WORLD_RANK.log 2>&1
  fi'
rc=$?; [ $rc -ne 0 ] && { echo "3-rank MPI tests failed (exit $rc)"; status=1; }

[ $status -eq 0 ] && echo "all test tiers passed"
exit $status
