#!/usr/bin/env bash
# Submit a sharded `srif eval` as a Slurm job array plus a merge job that runs when every task
# has succeeded (--dependency=afterok).
#
#   bench/slurm/submit.sh PAIRS OUT [srif eval flags...]
#
# Environment: SRIF_BIN (default: srif on PATH), SRIF_TASKS (array size; default: one task per
# pair), SRIF_CPUS (CPUs per task, default 2), SRIF_GPUS (GPUs per task, default none),
# SRIF_PARTITION, SRIF_TIME (per-task time limit, e.g. 02:00:00). Prints the two job ids.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
pairs="$(realpath "$1")"; out="$(realpath -m "$2")"; shift 2
count="$(grep -cvE '^[[:space:]]*(#|$)' "$pairs")"
tasks="${SRIF_TASKS:-$count}"
[ "$tasks" -gt "$count" ] && tasks="$count"
[ "$tasks" -lt 1 ] && { echo "no pairs in $pairs" >&2; exit 1; }
mkdir -p "$out/logs"
opts=(--parsable --array="1-$tasks" --cpus-per-task="${SRIF_CPUS:-2}" --output="$out/logs/task-%a.log")
[ -n "${SRIF_GPUS:-}" ] && opts+=(--gres="gpu:$SRIF_GPUS")
[ -n "${SRIF_PARTITION:-}" ] && opts+=(--partition="$SRIF_PARTITION")
[ -n "${SRIF_TIME:-}" ] && opts+=(--time="$SRIF_TIME")
array_job="$(PAIRS="$pairs" OUT="$out" SRIF_EVAL_ARGS="$*" sbatch "${opts[@]}" --export=ALL "$here/eval.sbatch")"
array_job="${array_job%%;*}"
merge_opts=(--parsable --dependency="afterok:$array_job" --job-name=srif-merge --output="$out/logs/merge.log")
[ -n "${SRIF_PARTITION:-}" ] && merge_opts+=(--partition="$SRIF_PARTITION")
merge_job="$(sbatch "${merge_opts[@]}" --wrap "${SRIF_BIN:-srif} eval --merge '$out'")"
echo "array job ${array_job} ($tasks tasks over $count pairs), merge job ${merge_job%%;*}"
