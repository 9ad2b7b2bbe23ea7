#!/bin/bash
# Start a single-node SLURM cluster on this machine (localhost), for tests/test_benchmark.py.
#
#   sudo bash tests/slurm/start_slurm.sh            # needs Debian's slurm-wlm and munge
#   export SLURM_CONF=/tmp/bench-slurm/slurm.conf   # what it prints last: sbatch, squeue ... use it
#
# It runs munged, slurmctld and slurmd as root with a minimal slurm.conf in $BENCH_SLURM_DIR
# (default /tmp/bench-slurm): one node (this host, all its cores), one partition "debug", no
# cgroups and no accounting database, so it also works inside a container. /etc/slurm is not
# touched. Running it again while the cluster is up does nothing. Stop it with
# `bash tests/slurm/start_slurm.sh --stop`.
# Install the packages first:  apt-get install -y slurm-wlm munge
set -euo pipefail

dir=${BENCH_SLURM_DIR:-/tmp/bench-slurm}
conf=$dir/slurm.conf
export SLURM_CONF=$conf

# Stop the daemons of an earlier start: each pid file's process, if it still is that daemon.
stop() {
    local name pidfile pid
    for name in slurmd slurmctld munged; do
        pidfile=$dir/$name.pid
        [[ $name == munged ]] && pidfile=/run/munge/munged.pid
        pid=$(cat "$pidfile" 2>/dev/null) || continue
        if [[ $(cat "/proc/$pid/comm" 2>/dev/null) == "$name" ]]; then
            kill "$pid"
            for _ in $(seq 50); do [[ -e /proc/$pid ]] || break; sleep 0.2; done
        fi
        rm -f "$pidfile"
    done
}
if [[ ${1:-} == --stop ]]; then stop; exit 0; fi

fail() { echo "start_slurm.sh: $*" >&2; exit 1; }
[[ $(id -u) == 0 ]] || fail "needs root (slurmctld and slurmd run as root here)"
for cmd in munged slurmctld slurmd sbatch sinfo; do
    command -v "$cmd" >/dev/null || [[ -x /usr/sbin/$cmd ]] || fail "$cmd not found: apt-get install -y slurm-wlm munge"
done
export PATH=$PATH:/usr/sbin

if [[ -f $conf ]] && timeout 5 sinfo -h >/dev/null 2>&1; then
    echo "SLURM is already running"; echo "export SLURM_CONF=$conf"; exit 0
fi
stop

mkdir -p "$dir/spool/ctld" "$dir/spool/d" "$dir/log"

# munge: authentication between the SLURM daemons and clients. Debian's package makes the key.
[[ -f /etc/munge/munge.key ]] || mungekey --create --keyfile=/etc/munge/munge.key 2>/dev/null \
    || dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
chown munge:munge /etc/munge/munge.key && chmod 400 /etc/munge/munge.key
mkdir -p /run/munge /var/lib/munge /var/log/munge && chown munge:munge /run/munge /var/lib/munge /var/log/munge
if ! munge -n 2>/dev/null | unmunge >/dev/null 2>&1; then
    runuser -u munge -- munged || fail "munged did not start"
fi

host=$(hostname -s)
cpus=$(nproc)
mem_mb=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 - 512 ))
cat > "$conf" <<CONF
# Minimal single-node SLURM cluster for tests (written by tests/slurm/start_slurm.sh)
ClusterName=bench
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=$dir/spool/ctld
SlurmdSpoolDir=$dir/spool/d
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
SlurmctldPort=6817
SlurmdPort=6818
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/backfill
ReturnToService=2
MpiDefault=none
NodeName=$host NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
CONF

slurmctld -f "$conf" || fail "slurmctld did not start; see $dir/log/slurmctld.log"
slurmd -f "$conf" || fail "slurmd did not start; see $dir/log/slurmd.log"

# wait until the node is up and takes jobs
for _ in $(seq 60); do
    state=$(sinfo -h -N -o %T 2>/dev/null | head -1 || true)
    [[ $state == idle* || $state == mix* || $state == alloc* ]] && break
    sleep 0.5
done
[[ $state == idle* || $state == mix* || $state == alloc* ]] \
    || fail "the node did not come up (state: ${state:-none}); see $dir/log/"
echo "SLURM is running: node $host, $cpus CPUs, partition debug"
echo "export SLURM_CONF=$conf"
