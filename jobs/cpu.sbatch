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
SCENE=${SCENE:-sphere}
ARGS=${ARGS:-"--set n_particles=200000 --set rebalance_every=10"}
OUT=${OUT:-out/${SCENE}_${SLURM_JOB_ID}}
export NUMBA_NUM_THREADS=${SLURM_CPUS_PER_TASK:-1}
MPIRUN=${MPIRUN:-mpirun}
$MPIRUN -n "$SLURM_NTASKS" ${PY:-python} -m psph.run "$SCENE" $ARGS -o "$OUT" --backend cpu
