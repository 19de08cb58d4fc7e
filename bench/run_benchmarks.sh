#!/usr/bin/env bash
# Reproduce BENCHMARKS.md: the peers (Python, own virtual environment), this project's
# registration (defaults; the flow alone; the deformation-graph refinement; the reference's
# edge energy instead of ARAP), then one table over everything.
# Run from the repository root after `cargo build --release`.
#   SKIP_PEERS=1   reuse the maps in bench/peers/out
#   PYTHON=...     a Python with bench/peers/requirements.txt installed
#   LONG=1         also the longer-training flow on bench/pairs_long.txt
#   DEFAULTS=1     also srif at the CLI's own defaults (4000 steps; ~35 min here)
set -euo pipefail
SRIF=${SRIF:-target/release/srif}
SETTINGS=${SETTINGS:---steps 500 --points 500 --hidden 64}
PEERS=bench/peers/out
if [ -z "${SKIP_PEERS:-}" ]; then
  if [ -z "${PYTHON:-}" ]; then
    [ -x bench/peers/.venv/bin/python ] || {
      python3 -m venv bench/peers/.venv
      bench/peers/.venv/bin/pip install -r bench/peers/requirements.txt
    }
    PYTHON=bench/peers/.venv/bin/python
  fi
  rm -rf "$PEERS"
  "$PYTHON" bench/peers/run_peers.py bench/pairs.txt "$PEERS"
fi
# Each run starts clean (srif eval refuses a folder that holds another evaluation).
rm -rf bench/results/srif bench/results/srif-flow-only bench/results/srif-graph bench/results/srif-edge
rm -rf bench/results/plan.json bench/results/pairs bench/results/long/plan.json bench/results/long/pairs
# shellcheck disable=SC2086
"$SRIF" eval bench/pairs.txt --out bench/results/srif $SETTINGS
# shellcheck disable=SC2086
"$SRIF" eval bench/pairs.txt --out bench/results/srif-flow-only --no-refine $SETTINGS
# shellcheck disable=SC2086
"$SRIF" eval bench/pairs.txt --out bench/results/srif-graph --refine-method graph $SETTINGS
# shellcheck disable=SC2086
"$SRIF" eval bench/pairs.txt --out bench/results/srif-edge --regulariser edge $SETTINGS
"$SRIF" eval bench/pairs.txt --out bench/results --no-register \
  --maps "srif=bench/results/srif/runs" --maps "srif-flow-only=bench/results/srif-flow-only/runs" \
  --maps "srif-graph=bench/results/srif-graph/runs" --maps "srif-edge=bench/results/srif-edge/runs" \
  --maps "pyfm=$PEERS/pyfm" --maps "cpd=$PEERS/cpd" --maps "nicp=$PEERS/nicp" --maps "nicp-sumner=$PEERS/nicp-sumner"
if [ -n "${DEFAULTS:-}" ]; then
  rm -rf bench/results/srif-defaults
  "$SRIF" eval bench/pairs.txt --out bench/results/srif-defaults
fi
if [ -n "${LONG:-}" ]; then
  rm -rf bench/results/long-flow-only
  "$SRIF" eval bench/pairs_long.txt --out bench/results/long-flow-only --no-refine --steps 2000 --points 1000 --hidden 128
  "$SRIF" eval bench/pairs_long.txt --out bench/results/long --no-register \
    --maps "srif-2000-flow-only=bench/results/long-flow-only/runs" --maps "srif=bench/results/srif/runs" \
    --maps "srif-flow-only=bench/results/srif-flow-only/runs" --maps "cpd=$PEERS/cpd" --maps "nicp=$PEERS/nicp"
fi
