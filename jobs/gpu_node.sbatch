#!/bin/bash
# psph on one node with 4 GPUs: one MPI rank per GPU, each rank picks its GPU by
# node-local rank. Runs the gas-sphere free expansion (3D) with 16M particles to t = 1;
# roughly 10-20 minutes on 4 H100s (scale the time with n_particles).
# Change the scene or its parameters in SCENE / ARGS below (`python -m psph.run --list`).
# Before the time limit SLURM sends SIGUSR1 (--signal); psph then writes a restart
# snapshot at the end of the current step and exits 0; resubmit with
#   RESTART=out/sphere_16M/snap_restart.h5 sbatch jobs/gpu_node.sbatch
#SBATCH --job-name=psph-gpu
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=4
#SBATCH --gpus-per-task=1
#SBATCH --cpus-per-task=4
#SBATCH --time=01:00:00
#SBATCH --signal=USR1@300
#SBATCH --output=psph-gpu-%j.out
set -euo pipefail
# Kernel and scheme: KD C4O2, the combination docs/RESULTS.md shows running the sphere
# (1e5 particles: R_sph/R - 1 = -0.19 % on CPU and GPU; the stability suite's vacuum_edge
# row passes); DF C6O4 stops at t = 0.33 with S_a < 0 on the vacuum edge, and DF C4O4
# fails the vacuum_edge case. h_mode = fixed: the stored results are all fixed-H runs (the
# sphere scene defaults to adaptive). tests/test_jobs.py checks this against docs/stability.csv.
SCENE=${SCENE:-sphere}
ARGS=${ARGS:-"--set n_particles=16000000 --set kernel=C4O2 --set scheme=KD --set h_mode=fixed"}
OUT=${OUT:-out/${SCENE}_${SLURM_JOB_ID}}
PY=${PY:-python}
export NUMBA_NUM_THREADS=${SLURM_CPUS_PER_TASK:-1}
if [ -n "${RESTART:-}" ]; then
    srun $PY -m psph.run --restart "$RESTART" -o "$OUT" --backend gpu
else
    srun $PY -m psph.run "$SCENE" $ARGS -o "$OUT" --backend gpu
fi
