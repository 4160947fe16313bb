#!/usr/bin/env bash
# Start a single-node Slurm cluster on this machine (Debian's slurm-wlm and munge), as root.
# Idempotent: a running munged / slurmctld / slurmd is left alone. No systemd and no cgroups are
# needed (linuxproc process tracking, no task plugin), so it also runs in containers and VMs.
# Usage: bash .ci/slurm/start.sh   (installs the packages with apt-get when they are missing)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"

if ! command -v slurmctld >/dev/null 2>&1 || ! command -v munged >/dev/null 2>&1; then
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm munge >/dev/null
fi

# munge: a key readable only by the munge user, then the daemon
if [ ! -s /etc/munge/munge.key ]; then
  dd if=/dev/urandom bs=1 count=1024 of=/etc/munge/munge.key status=none
fi
chown munge:munge /etc/munge/munge.key && chmod 400 /etc/munge/munge.key
mkdir -p /run/munge /var/log/munge /var/lib/munge && chown munge:munge /run/munge /var/log/munge /var/lib/munge
if ! pgrep -x munged >/dev/null; then
  runuser -u munge -- /usr/sbin/munged
fi

# slurm.conf for this host: its name, CPU count and memory (less 1 GiB for the system)
host="$(hostname -s)"
cpus="$(nproc)"
mem_mb=$(( $(awk '/MemTotal/ {print int($2 / 1024)}' /proc/meminfo) - 1024 ))
mkdir -p /etc/slurm /var/spool/slurmctld /var/spool/slurmd /var/log/slurm
sed -e "s/@HOST@/${host}/g" -e "s/@CPUS@/${cpus}/g" -e "s/@MEM_MB@/${mem_mb}/g" \
  "${here}/slurm.conf.in" > /etc/slurm/slurm.conf.new
if ! cmp -s /etc/slurm/slurm.conf.new /etc/slurm/slurm.conf; then
  mv /etc/slurm/slurm.conf.new /etc/slurm/slurm.conf
  # daemons running on another configuration: stop them (both), they start again below
  if pgrep -x slurmctld >/dev/null || pgrep -x slurmd >/dev/null; then
    scontrol shutdown >/dev/null 2>&1 || true
    for _ in $(seq 1 30); do
      pgrep -x slurmctld >/dev/null || pgrep -x slurmd >/dev/null || break
      sleep 1
    done
  fi
else
  rm -f /etc/slurm/slurm.conf.new
fi
chown -R slurm:slurm /var/spool/slurmctld /var/log/slurm 2>/dev/null || true

if ! pgrep -x slurmctld >/dev/null; then
  /usr/sbin/slurmctld
fi
if ! pgrep -x slurmd >/dev/null; then
  /usr/sbin/slurmd
fi

# wait until the node takes jobs
for _ in $(seq 1 60); do
  if sinfo -h -o '%T' 2>/dev/null | grep -qE '^(idle|mixed|allocated)'; then
    sinfo
    exit 0
  fi
  sleep 1
done
echo "slurm did not come up; sinfo says:" >&2
sinfo >&2 || true
tail -n 20 /var/log/slurm/slurmctld.log /var/log/slurm/slurmd.log >&2 || true
exit 1
