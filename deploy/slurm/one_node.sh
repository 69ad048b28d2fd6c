#!/usr/bin/env bash
# A throwaway SLURM cluster on this one machine, to run deploy/slurm/coop.sbatch on a real scheduler (the test:
# tests/e2e/test_slurm.py; deploy/README.md, "SLURM on one machine"). As root, with Debian's slurm-wlm and munge:
#
#   deploy/slurm/one_node.sh start DIR     # writes DIR/slurm.conf, starts munged, slurmctld and two slurmd
#   export SLURM_CONF=DIR/slurm.conf       # what sbatch, squeue, sinfo, scontrol read
#   deploy/slurm/one_node.sh stop DIR      # stops the daemons it started (their pid files are in DIR)
#
# Two SLURM nodes on this host, one slurmd each: gpu0 in partition gpu (a fake GPU: gres gpu:1 on /dev/null, for
# the recipe's --gres=gpu:1; run with COOP_DEVICE=cpu) and cpu0 in partition cpu. Two, because the components of a
# heterogeneous job never share a node (the backfill scheduler, the only one that starts hetjobs, places each
# component on nodes the earlier ones do not use). Each node has this host's CPUs and memory (what `slurmd -C`
# reports: slurmd drains a node configured with more): the job's sizes must fit them, e.g.
#   sbatch --cpus-per-task=2 --mem-per-cpu=1G : --nodes=1 --ntasks-per-node=1 --mem-per-cpu=1G deploy/slurm/coop.sbatch
# No cgroups (ProctrackType=proctrack/linuxproc, TaskPlugin=task/none), no accounting database (sacct has nothing:
# `scontrol show job` keeps a finished job for MinJobAge). Everything (state, spool, logs, munge key and socket) is
# under DIR. COOP_SLURM_PORT (default 6817) is slurmctld's port; the two slurmd take the next two.
set -euo pipefail
if [[ $# -ne 2 || ! $1 =~ ^(start|stop)$ ]]; then
  echo "usage: $0 start|stop DIR" >&2
  exit 2
fi
action=$1
dir=$(realpath -m "$2")
nodes=(gpu0 cpu0)

# A daemon's pid from its pid file, if it is running.
running_pid() { [[ -f $1 ]] && kill -0 "$(cat "$1")" 2>/dev/null && cat "$1"; }

stop() {
  local pidfile pid i
  for pidfile in "${nodes[@]/#/$dir/slurmd-}" "$dir/slurmctld" "$dir/munged"; do
    pid=$(running_pid "$pidfile.pid") || continue
    kill -TERM "$pid"
    for ((i = 0; i < 100; i++)); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    kill -0 "$pid" 2>/dev/null && { echo "$0: $pidfile.pid ($pid) did not stop" >&2; return 1; }
  done
  return 0
}

if [[ $action == stop ]]; then
  stop
  exit
fi

if [[ $EUID -ne 0 ]]; then
  echo "$0: run as root (the daemons run as root, SlurmUser=root)" >&2
  exit 1
fi
for tool in munged slurmctld slurmd sinfo; do
  command -v "$tool" >/dev/null || { echo "$0: $tool not found (apt-get install slurm-wlm munge)" >&2; exit 1; }
done
port=${COOP_SLURM_PORT:-6817}
mkdir -p "$dir/state" "${nodes[@]/#/$dir/spool-}"
# This host as slurmd sees it, e.g. "CPUs=2 Boards=1 SocketsPerBoard=1 CoresPerSocket=2 ThreadsPerCore=1
# RealMemory=24102": each node is configured with exactly that.
hardware=$(slurmd -C | head -n1 | sed 's/^NodeName=[^ ]* //')

(umask 077 && [[ -f $dir/munge.key ]] || dd if=/dev/urandom of="$dir/munge.key" bs=1024 count=1 status=none)
chmod 400 "$dir/munge.key"
cat >"$dir/slurm.conf" <<EOF
# Written by deploy/slurm/one_node.sh: one host, two nodes (gpu0, cpu0), everything under $dir.
ClusterName=coop-one-node
SlurmctldHost=$(hostname)(127.0.0.1)
SlurmctldPort=$port
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$dir/munge.socket
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool-%n
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd-%n.pid
SlurmctldLogFile=$dir/slurmctld.log
SlurmdLogFile=$dir/slurmd-%n.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
MailProg=/bin/true
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
SchedulerType=sched/backfill
# Only the backfill scheduler starts heterogeneous jobs: look every second, not every 30.
SchedulerParameters=bf_interval=1
ReturnToService=2
MinJobAge=3600
GresTypes=gpu
NodeName=gpu0 NodeHostname=$(hostname) NodeAddr=127.0.0.1 Port=$((port + 1)) $hardware Gres=gpu:1 State=UNKNOWN
NodeName=cpu0 NodeHostname=$(hostname) NodeAddr=127.0.0.1 Port=$((port + 2)) $hardware State=UNKNOWN
PartitionName=gpu Nodes=gpu0 Default=YES MaxTime=INFINITE State=UP
PartitionName=cpu Nodes=cpu0 MaxTime=INFINITE State=UP
EOF
# A GPU that is not there: the scheduler counts it, nothing opens it (no cgroup device constraint).
echo "NodeName=gpu0 Name=gpu Count=1 File=/dev/null" >"$dir/gres.conf"

# --force: munged refuses a socket whose directory others cannot traverse (DIR may be a private temp dir); only
# root's daemons and root's commands use this socket.
running_pid "$dir/munged.pid" >/dev/null || munged --force --key-file="$dir/munge.key" --socket="$dir/munge.socket" \
  --pid-file="$dir/munged.pid" --log-file="$dir/munged.log" --seed-file="$dir/munged.seed"
running_pid "$dir/slurmctld.pid" >/dev/null || slurmctld -f "$dir/slurm.conf"
for node in "${nodes[@]}"; do
  running_pid "$dir/slurmd-$node.pid" >/dev/null || slurmd -f "$dir/slurm.conf" -N "$node"
done

export SLURM_CONF=$dir/slurm.conf
for ((i = 0; i < 120; i++)); do  # both nodes registered and idle: at most a minute
  states=$(sinfo -h -N -o '%N %t' 2>/dev/null | sort -u | awk '{print $2}' | sort -u | tr '\n' ' ')
  [[ $states == "idle " ]] && [[ $(sinfo -h -N -o '%N' | sort -u | wc -l) -eq ${#nodes[@]} ]] && break
  sleep 0.5
done
if [[ $states != "idle " ]]; then
  echo "$0: the nodes are not idle after a minute (sinfo: ${states:-nothing}); logs in $dir" >&2
  sinfo -N -l >&2 || true
  exit 1
fi
echo "$0: ${nodes[*]} idle; export SLURM_CONF=$dir/slurm.conf"
