#!/usr/bin/env bash
# The tiny sharded pipeline on a real one-node Slurm on this machine (Debian 12, as root):
# installs slurm-wlm and munge, starts munged, slurmctld and slurmd (the node's CPUs), runs
# configs/shards.toml unsharded as the reference, submits it sharded in 3 through
# scripts/slurm/submit.sh (shared stages, a 3-task array, the report, wired with afterok),
# waits, and checks the sharded cells and report tables against the reference
# (compare_runs.py). Everything goes to ${DISCO_RUNS:-runs}/slurm-test; the daemons are
# stopped at the end (KEEP_SLURM=1 leaves them running).
#
# Usage: scripts/slurm/one_node_test.sh   (from the repository root; DISCO_BIN: the binary,
# default the dev build, built when missing; SHARD_CPUS: CPUs per job, default 1 so two
# shards share the 2-core node at once)
set -euo pipefail
cd "$(dirname "$0")/../.."
[ "$(id -u)" = 0 ] || { echo "one_node_test.sh: run as root (it installs and starts Slurm)" >&2; exit 1; }
if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
  apt-get install -y -qq slurm-wlm munge >/dev/null \
    || { apt-get update -qq && apt-get install -y -qq slurm-wlm munge >/dev/null; }
fi
disco=${DISCO_BIN:-${CARGO_TARGET_DIR:-target}/debug/disco}
[ -x "$disco" ] || cargo build -p disco --locked
work=${DISCO_RUNS:-runs}/slurm-test
rm -rf "$work"
mkdir -p "$work"/{etc,spool/ctld,spool/d,log,logs}
abs=$(cd "$work" && pwd)
host=$(hostname -s)

# Munge: the key the package made (or a new one), the daemon unless one runs already.
[ -s /etc/munge/munge.key ] || mungekey --create
mkdir -p /run/munge && chown munge:munge /run/munge 2>/dev/null || true
munge_pid=""
if ! pgrep -x munged >/dev/null; then
  runuser -u munge -- munged
  munge_pid=$(cat /run/munge/munged.pid)
fi

# slurm.conf for one node with this machine's CPUs and memory (slurmd -C), no cgroups, no
# accounting: what a container without systemd can run.
export SLURM_CONF=$abs/etc/slurm.conf
{
  echo "ClusterName=disco-test"
  echo "SlurmctldHost=$host"
  echo "AuthType=auth/munge"
  echo "SlurmUser=root"
  echo "ProctrackType=proctrack/linuxproc"
  echo "TaskPlugin=task/none"
  echo "SelectType=select/cons_tres"
  echo "SelectTypeParameters=CR_CPU"
  echo "SchedulerType=sched/backfill"
  echo "ReturnToService=2"
  echo "MinJobAge=3600"
  echo "AccountingStorageType=accounting_storage/none"
  echo "JobAcctGatherType=jobacct_gather/none"
  echo "JobCompType=jobcomp/none"
  echo "MpiDefault=none"
  echo "StateSaveLocation=$abs/spool/ctld"
  echo "SlurmdSpoolDir=$abs/spool/d"
  echo "SlurmctldPidFile=$abs/slurmctld.pid"
  echo "SlurmdPidFile=$abs/slurmd.pid"
  echo "SlurmctldLogFile=$abs/log/slurmctld.log"
  echo "SlurmdLogFile=$abs/log/slurmd.log"
  slurmd -C | head -1 | sed 's/ UpTime=.*//'
  echo "PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP"
} >"$SLURM_CONF"
# Stops what this script started: the Slurm daemons, and munged unless it was running.
stop() {
  [ "${KEEP_SLURM:-0}" = 1 ] && return
  scontrol shutdown >/dev/null 2>&1 || true
  [ -z "$munge_pid" ] || kill "$munge_pid" 2>/dev/null || true
}
trap stop EXIT
slurmctld
slurmd
for _ in $(seq 60); do
  sinfo -h -o %T 2>/dev/null | grep -qx idle && break
  sleep 1
done
echo "== cluster"
sinfo -o "%P %D %c %m %T %N"
cpu=$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ *//')
tree=$(git status --porcelain | grep -q . && echo "with uncommitted changes" || echo clean)
echo "$(sinfo -V); $cpu, $(nproc) CPUs; commit $(git rev-parse --short HEAD) ($tree)"

echo "== unsharded reference (direct, not through Slurm)"
start=$(date +%s)
"$disco" pipeline --config configs/shards.toml --out "$work/whole" >"$work/logs/whole.out" 2>&1
echo "unsharded pipeline: wall $(($(date +%s) - start)) s"

echo "== submitted"
start=$(date +%s)
report=$(DISCO_BIN=$disco DISCO_SLURM_LOGS=$work/logs scripts/slurm/submit.sh \
  --shards 3 --cpus "${SHARD_CPUS:-1}" pipeline --config configs/shards.toml --out "$work/sharded" \
  2> >(tee "$work/submitted.txt" >&2))
sleep 1
echo "== queue while it runs (whenever a job changes state)"
last=""
for _ in $(seq 1800); do
  now=$(squeue -h -o "%i %j %T %r" | sort)
  [ "$now" = "$last" ] || { echo "[$(($(date +%s) - start)) s]"; echo "${now:-(empty)}"; last=$now; }
  [ -n "$now" ] || break
  sleep 1
done
echo "sharded pipeline through Slurm: wall $(($(date +%s) - start)) s"

echo "== jobs"
ok=1
for id in $(awk '{print $2}' "$work/submitted.txt"); do
  scontrol -o show job "$id" | tr ' ' '\n' | grep -E '^(JobId|ArrayTaskId|JobName|JobState|ExitCode|RunTime|Dependency)=' \
    | paste -sd' ' | sed 's/ JobId=/\nJobId=/g'
  scontrol -o show job "$id" | grep -v 'JobState=COMPLETED' >/dev/null && ok=0
done
echo "== what each job said"
for f in "$work"/logs/disco-*.out; do
  echo "--- $(basename "$f")"
  grep -E '^job |^== |shard .* done|^report:|^error' "$f"
done
echo "== sharded against unsharded"
python3 scripts/slurm/compare_runs.py "$work/whole" "$work/sharded" || ok=0
[ "$ok" = 1 ] && echo "one-node Slurm test passed (report job $report)" || { echo "one-node Slurm test FAILED" >&2; exit 1; }
