#!/bin/bash
# psph on several GPU nodes (4 GPUs each): weak-scaling run of the gas sphere, 16M
# particles per GPU, to t = 1; roughly 15-30 minutes. Change NODES in the #SBATCH line
# and n_particles below together (n_particles = 16M x number of GPUs for weak scaling).
# SIGUSR1 before the time limit writes a restart snapshot (see gpu_node.sbatch).
#SBATCH --job-name=psph-multi
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=4
#SBATCH --gpus-per-task=1
#SBATCH --cpus-per-task=4
#SBATCH --time=02:00:00
#SBATCH --signal=USR1@300
#SBATCH --output=psph-multi-%j.out
set -euo pipefail
# Kernel and scheme: KD C4O2, the combination docs/RESULTS.md shows running the sphere
# (1e5 particles: R_sph/R - 1 = -0.19 % on CPU and GPU; the stability suite's vacuum_edge
# row passes); DF C6O4 stops at t = 0.33 with S_a < 0 on the vacuum edge, and DF C4O4
# fails the vacuum_edge case. h_mode = fixed: the stored results are all fixed-H runs (the
# sphere scene defaults to adaptive). tests/test_jobs.py checks this against docs/stability.csv.
SCENE=${SCENE:-sphere}
NGPU=$((SLURM_NNODES * 4))
ARGS=${ARGS:-"--set n_particles=$((16000000 * NGPU)) --set rebalance_every=20 --set kernel=C4O2 --set scheme=KD --set h_mode=fixed"}
OUT=${OUT:-out/${SCENE}_${SLURM_JOB_ID}}
export NUMBA_NUM_THREADS=${SLURM_CPUS_PER_TASK:-1}
srun ${PY:-python} -m psph.run "$SCENE" $ARGS -o "$OUT" --backend gpu
