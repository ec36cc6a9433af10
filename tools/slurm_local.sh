#!/usr/bin/env bash
# Run psph's SLURM job scripts for real on a one-node SLURM on this machine
# (Debian's slurm-wlm): configures and starts munge, slurmctld and slurmd, submits
# jobs/cpu.sbatch with a small scene, waits, and checks its output and summary.
#   bash tools/slurm_local.sh [JOB_SCRIPT] [ARGS...]
# Needs root. Leaves the daemons running (stop: pkill slurmd slurmctld munged).
set -euo pipefail
cd "$(dirname "$0")/.."
JOB=${1:-jobs/cpu.sbatch}
command -v slurmctld >/dev/null || {
    apt-get update -qq; DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm >/dev/null; }
HOST=$(hostname -s)
CPUS=$(nproc)
MEM=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 - 1024 ))
mkdir -p /etc/slurm /var/spool/slurmctld /var/spool/slurmd /var/log/slurm /run/munge
cat > /etc/slurm/slurm.conf <<CONF
ClusterName=psphlocal
SlurmctldHost=$HOST
SlurmUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
MpiDefault=none
ReturnToService=2
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
NodeName=$HOST CPUs=$CPUS RealMemory=$MEM State=UNKNOWN
PartitionName=debug Nodes=$HOST Default=YES MaxTime=INFINITE State=UP OverSubscribe=YES
CONF
[ -s /etc/munge/munge.key ] || { mkdir -p /etc/munge; dd if=/dev/urandom bs=1 count=1024 of=/etc/munge/munge.key 2>/dev/null; }
chown -R munge:munge /etc/munge /run/munge 2>/dev/null || true
chmod 400 /etc/munge/munge.key
pgrep -x munged >/dev/null || su -s /bin/sh munge -c "/usr/sbin/munged" 2>/dev/null || /usr/sbin/munged --force
pgrep -x slurmctld >/dev/null || slurmctld
pgrep -x slurmd >/dev/null || slurmd
for _ in $(seq 30); do sinfo -h -o %t 2>/dev/null | grep -qE "idle|mix|alloc" && break; sleep 1; done
sinfo
export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1 OMPI_MCA_rmaps_base_oversubscribe=1
OUT=$(mktemp -d /tmp/psph-slurm-XXXX)
shift || true
ARGS=${*:-"--set scheme=KD --set n_sph=500 --set H=0.06 --set dt=4e-4 --set t_end=0.05 --set rebalance_every=10"}
ROOT=$PWD
jobid=$(cd "$OUT" && SCENE=${SCENE:-sod} ARGS="$ARGS" OUT="$OUT/run" PY="$(command -v python3)" \
        sbatch --parsable --chdir="$OUT" "$ROOT/$JOB")
echo "submitted job $jobid ($JOB), output in $OUT"
for _ in $(seq 600); do
    state=$(sacct -n -X -j "$jobid" -o State 2>/dev/null | head -1 | tr -d ' ' || true)
    squeue -h -j "$jobid" 2>/dev/null | grep -q . || break
    sleep 1
done
cat "$OUT"/psph-*-"$jobid".out
test -s "$OUT/run/summary.json" && python3 -c "import json,sys; s=json.load(open('$OUT/run/summary.json')); print('summary: ranks', s['n_ranks'], 'steps', s['steps'], 'failed', s['failed'])"
