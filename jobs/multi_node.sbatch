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
SCENE=${SCENE:-sphere}
NGPU=$((SLURM_NNODES * 4))
ARGS=${ARGS:-"--set n_particles=$((16000000 * NGPU)) --set rebalance_every=20"}
OUT=${OUT:-out/${SCENE}_${SLURM_JOB_ID}}
export NUMBA_NUM_THREADS=${SLURM_CPUS_PER_TASK:-1}
srun ${PY:-python} -m psph.run "$SCENE" $ARGS -o "$OUT" --backend gpu
