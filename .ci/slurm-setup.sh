#!/usr/bin/env bash
# A one-node SLURM on this machine for the slow tier's sweep test (tests/test_sweep_stopping.py): Debian's slurm-wlm and
# munge, configured for localhost (this host's name, its cores, memory below what is free) and started as root.
# Idempotent: installs what is missing, rewrites the config, restarts nothing that already answers.
# Usage (as root): .ci/slurm-setup.sh   Without root or apt it says so and exits 0 (the test then skips).
set -uo pipefail
if [ "$(id -u)" != 0 ]; then echo "slurm-setup: not root; skipping (the SLURM test will skip)" >&2; exit 0; fi
if ! command -v slurmctld > /dev/null || ! command -v munged > /dev/null; then
  if ! command -v apt-get > /dev/null; then echo "slurm-setup: no apt-get; skipping" >&2; exit 0; fi
  (apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y slurm-wlm munge) > /tmp/slurm-setup-apt.log 2>&1 \
    || { echo "slurm-setup: apt-get install slurm-wlm munge failed (/tmp/slurm-setup-apt.log); skipping" >&2; exit 0; }
fi
if sinfo -h > /dev/null 2>&1 && scontrol ping 2>/dev/null | grep -q UP; then
  echo "slurm-setup: SLURM already answers" >&2; exit 0
fi
host=$(hostname -s)
cpus=$(nproc)
memory=$(( $(awk '/MemAvailable/ {print $2}' /proc/meminfo) / 1024 * 3 / 4 ))  # MB, below what is free
mkdir -p /etc/slurm /var/spool/slurmctld /var/spool/slurmd /var/log/slurm /run/munge /var/lib/munge /var/log/munge
chown -R slurm:slurm /var/spool/slurmctld /var/log/slurm 2>/dev/null || true
cat > /etc/slurm/slurm.conf <<CONF
ClusterName=sfl-ci
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
SchedulerType=sched/backfill
ReturnToService=2
MpiDefault=none
KillWait=30
MinJobAge=300
JobRequeue=1
NodeName=$host CPUs=$cpus RealMemory=$memory State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP OverSubscribe=NO
CONF
[ -f /etc/munge/munge.key ] || { mkdir -p /etc/munge; dd if=/dev/urandom bs=1 count=1024 of=/etc/munge/munge.key 2>/dev/null; }
chown -R munge:munge /etc/munge /run/munge /var/lib/munge /var/log/munge 2>/dev/null || true
chmod 400 /etc/munge/munge.key
pgrep -x munged > /dev/null || su -s /bin/sh munge -c "/usr/sbin/munged" || /usr/sbin/munged --force
pgrep -x slurmctld > /dev/null || /usr/sbin/slurmctld
pgrep -x slurmd > /dev/null || /usr/sbin/slurmd
for _ in $(seq 30); do
  if scontrol ping 2>/dev/null | grep -q UP && sinfo -h -o %T 2>/dev/null | grep -qE "idle|mix|alloc"; then
    echo "slurm-setup: SLURM up on $host ($cpus CPUs, ${memory} MB)" >&2; exit 0
  fi
  scontrol update nodename="$host" state=resume > /dev/null 2>&1 || true
  sleep 1
done
echo "slurm-setup: SLURM did not come up (see /var/log/slurm/*.log); the SLURM test will skip" >&2
exit 0
