#!/bin/bash
# psph on CPUs only: MPI ranks with numba threads each. Runs the gas sphere with 2e5
# particles to t = 1 on 2 ranks; about 5-10 minutes on 2 cores (much less with more).
# Change the scene in SCENE / ARGS; the rank count in --ntasks.
#SBATCH --job-name=psph-cpu
#SBATCH --ntasks=2
#SBATCH --cpus-per-task=1
#SBATCH --time=00:30:00
#SBATCH --signal=USR1@120
#SBATCH --output=psph-cpu-%j.out
set -euo pipefail
# Kernel and scheme: KD C4O2, the combination docs/RESULTS.md shows running the sphere
# (1e5 particles: R_sph/R - 1 = -0.19 % on CPU and GPU; the stability suite's vacuum_edge
# row passes); DF C6O4 stops at t = 0.33 with S_a < 0 on the vacuum edge, and DF C4O4
# fails the vacuum_edge case. h_mode = fixed: the stored results are all fixed-H runs (the
# sphere scene defaults to adaptive). tests/test_jobs.py checks this against docs/stability.csv.
SCENE=${SCENE:-sphere}
ARGS=${ARGS:-"--set n_particles=200000 --set rebalance_every=10 --set kernel=C4O2 --set scheme=KD --set h_mode=fixed"}
OUT=${OUT:-out/${SCENE}_${SLURM_JOB_ID}}
export NUMBA_NUM_THREADS=${SLURM_CPUS_PER_TASK:-1}
MPIRUN=${MPIRUN:-mpirun}
$MPIRUN -n "$SLURM_NTASKS" ${PY:-python} -m psph.run "$SCENE" $ARGS -o "$OUT" --backend cpu
