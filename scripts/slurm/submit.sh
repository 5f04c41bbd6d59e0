#!/usr/bin/env bash
# Submits one sharded sweep as Slurm jobs wired with --dependency=afterok (docs/cluster.md):
#
#   scripts/slurm/submit.sh [--shards N] [--cpus C] [--gpu] [--after JOB] SWEEP ARGS...
#
# SWEEP ARGS... is the disco command as it would run unsharded:
#   pipeline ARGS     a job for the shared stages (--stage shared), an array of N shards after
#                     it, the goal-conditioned students (--stage goals) after every shard, and
#                     the report (--stage report) after them;
#   continual ARGS    an array of N shards, then an unsharded rerun that finds every ordering
#   multitask ARGS    or student done and writes the report;
#   eval ARGS         an array of N shards of the cells, then `disco report` over --out.
# --shards N  array size (default 4); each task runs `disco SWEEP ARGS --shard i/N`.
# --cpus C    CPUs per job (default 2; the binary uses that many threads).
# --gpu       the array and the shared stages on a GPU each (--gres=gpu:1, DISCO_DEVICE=cuda;
#             DISCO_BIN must be a `--features cuda` build); the report job stays on a CPU.
# --after JOB the first jobs wait for JOB (say, the pipeline's report job before a continual
#             run on it).
# Partition, account, time limit: sbatch's own SBATCH_PARTITION, SBATCH_ACCOUNT and
# SBATCH_TIMELIMIT environment variables; job logs go to DISCO_SLURM_LOGS (default: the
# current directory), one file per job and array task. Prints each job as it is submitted (stderr) and
# the last job's id alone on stdout, for the next --after.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
logs=${DISCO_SLURM_LOGS:-.}
mkdir -p "$logs"
shards=4 cpus=2 after="" gpu=() device=""
while [ $# -gt 0 ]; do
  case "$1" in
    --shards) shards=$2; shift 2 ;;
    --cpus) cpus=$2; shift 2 ;;
    --gpu) gpu=(--gres=gpu:1); device=,DISCO_DEVICE=cuda; shift ;;
    --after) after=$2; shift 2 ;;
    -*) echo "submit.sh: unknown option $1" >&2; exit 2 ;;
    *) break ;;
  esac
done
sweep=${1:?"usage: submit.sh [--shards N] [--cpus C] [--gpu] [--after JOB] SWEEP ARGS..."}
shift
case "$shards" in '' | *[!0-9]* | 0) echo "submit.sh: --shards $shards: expected a count of at least 1" >&2; exit 2 ;; esac

# sbatch NAME [OPTIONS] -- DISCO ARGS: submits one job, prints it, echoes its id.
job() {
  local name=$1
  shift
  local opts=()
  while [ "$1" != "--" ]; do opts+=("$1"); shift; done
  shift
  local log="$logs/disco-$sweep-$name-%j.out" id
  case " ${opts[*]} " in *" --array="*) log="$logs/disco-$sweep-$name-%A_%a.out" ;; esac
  id=$(sbatch --parsable --job-name="disco-$sweep-$name" --cpus-per-task="$cpus" --output="$log" \
    "${opts[@]}" "$here/disco.sbatch" "$@")
  id=${id%%;*}
  echo "submitted $id disco-$sweep-$name:${opts[*]:+ ${opts[*]}} disco $*" >&2
  echo "$id"
}
first=()
[ -z "$after" ] || first=(--dependency="afterok:$after")
# The shard count travels with the array (a resubmitted task keeps it); --gpu jobs get the
# device, the report job does not.
single=("${gpu[@]}" --export="ALL$device")
array=("${gpu[@]}" --array="0-$((shards - 1))" --export="ALL,DISCO_SHARDS=$shards$device")

case "$sweep" in
  pipeline)
    shared=$(job shared "${single[@]}" "${first[@]}" -- pipeline "$@" --stage shared)
    shards_job=$(job shards "${array[@]}" --dependency="afterok:$shared" -- pipeline "$@")
    # The goal-conditioned students train on every shard's teachers (a no-op without
    # [goal_student]).
    goals=$(job goals "${single[@]}" --dependency="afterok:$shards_job" -- pipeline "$@" --stage goals)
    last=$(job report --dependency="afterok:$goals" -- pipeline "$@" --stage report)
    ;;
  continual | multitask)
    shards_job=$(job shards "${array[@]}" "${first[@]}" -- "$sweep" "$@")
    last=$(job report --dependency="afterok:$shards_job" -- "$sweep" "$@")
    ;;
  eval)
    out=""
    for ((i = 1; i <= $#; i++)); do
      case "${!i}" in
        --out) j=$((i + 1)); out=${!j} ;;
        --out=*) out=${!i#--out=} ;;
      esac
    done
    [ -n "$out" ] || { echo "submit.sh: eval needs --out DIR (the shards' cells, then the report)" >&2; exit 2; }
    shards_job=$(job shards "${array[@]}" "${first[@]}" -- eval "$@")
    last=$(job report --dependency="afterok:$shards_job" -- report "$out" --out "$out/report")
    ;;
  *) echo "submit.sh: unknown sweep $sweep (pipeline, continual, multitask or eval)" >&2; exit 2 ;;
esac
echo "$last"
