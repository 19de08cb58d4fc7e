#!/usr/bin/env bash
# One array task of a sharded `srif eval`: runs the pairs of shard SLURM_ARRAY_TASK_ID of
# SLURM_ARRAY_TASK_COUNT (`--shard slurm`) into OUT, one result file per pair. Submit it with
# bench/slurm/submit.sh, which sizes the array, sets the resources and queues the merge.
#SBATCH --job-name=srif-eval
#SBATCH --cpus-per-task=2
set -euo pipefail
: "${PAIRS:?set PAIRS to the pair list}"
: "${OUT:?set OUT to the evaluation folder}"
SRIF_BIN="${SRIF_BIN:-srif}"
echo "task ${SLURM_ARRAY_TASK_ID:-?} of ${SLURM_ARRAY_TASK_COUNT:-?} on $(hostname) with ${SLURM_CPUS_PER_TASK:-?} CPUs"
# Each task uses the CPUs it was given (rayon's pool).
export RAYON_NUM_THREADS="${SLURM_CPUS_PER_TASK:-2}"
# shellcheck disable=SC2086  # SRIF_EVAL_ARGS is a list of flags
exec "$SRIF_BIN" eval "$PAIRS" --out "$OUT" --shard slurm ${SRIF_EVAL_ARGS:-}
