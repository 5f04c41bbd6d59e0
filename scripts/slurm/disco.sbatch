#!/usr/bin/env bash
# One `disco` command as a Slurm job: `sbatch [OPTIONS] scripts/slurm/disco.sbatch COMMAND ARGS...`
# (scripts/slurm/submit.sh wires the jobs of a sweep; see docs/cluster.md).
#
# Submitted as a job array, task i runs `disco COMMAND ARGS... --shard i/n`, n being
# DISCO_SHARDS (submit.sh sets it) or else the array's size: the array index is the shard, so
# array tasks never train or write the same stage, and any of them can be resubmitted alone
# (`DISCO_SHARDS=n sbatch --array=K ...`; without DISCO_SHARDS a one-task array would be shard
# K of 1). Submitted plain, it runs the command as given (a shared stage, a report, an
# unsharded rerun).
#
# Environment: DISCO_BIN, the binary (default target/release/disco; a `--features cuda` build
# for GPU jobs, which submit.sh --gpu submits with DISCO_DEVICE=cuda and --gres=gpu:1).
# The job runs in the directory it was submitted from, so relative paths in ARGS hold.
#SBATCH --job-name=disco
#SBATCH --cpus-per-task=2
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-.}"
# Rayon sizes its pool from the CPUs it sees; on a node shared by several jobs it must be the
# job's own CPUs, not the node's.
export RAYON_NUM_THREADS=${SLURM_CPUS_PER_TASK:-${RAYON_NUM_THREADS:-}}
[ -n "$RAYON_NUM_THREADS" ] || unset RAYON_NUM_THREADS
shard=()
if [ -n "${SLURM_ARRAY_TASK_ID:-}" ]; then
  shard=(--shard "$SLURM_ARRAY_TASK_ID/${DISCO_SHARDS:-$SLURM_ARRAY_TASK_COUNT}")
fi
what="disco $*${shard[*]:+ ${shard[*]}}"
echo "job ${SLURM_JOB_ID:-?} on $(hostname -s): $what (device ${DISCO_DEVICE:-cpu}, ${RAYON_NUM_THREADS:-all} threads)"
start=$(date +%s)
"${DISCO_BIN:-target/release/disco}" "$@" "${shard[@]}"
echo "job ${SLURM_JOB_ID:-?} done: $what: wall $(($(date +%s) - start)) s"
