#!/usr/bin/env bash
# Reproduce BENCHMARKS.md: the peers (Python, own virtual environment), this project's
# registration with and without the refinement, then one table over everything.
# Run from the repository root after `cargo build --release`.
#   SKIP_PEERS=1   reuse the maps in bench/peers/out
#   PYTHON=...     a Python with bench/peers/requirements.txt installed
#   LONG=1         also the longer-training flow on bench/pairs_long.txt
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
# shellcheck disable=SC2086
"$SRIF" eval bench/pairs.txt --out bench/results/srif $SETTINGS
# shellcheck disable=SC2086
"$SRIF" eval bench/pairs.txt --out bench/results/srif-flow-only --no-refine $SETTINGS
"$SRIF" eval bench/pairs.txt --out bench/results --no-register \
  --maps "srif=bench/results/srif/runs" --maps "srif-flow-only=bench/results/srif-flow-only/runs" \
  --maps "pyfm=$PEERS/pyfm" --maps "cpd=$PEERS/cpd" --maps "nicp=$PEERS/nicp" --maps "nicp-sumner=$PEERS/nicp-sumner"
if [ -n "${LONG:-}" ]; then
  "$SRIF" eval bench/pairs_long.txt --out bench/results/long-flow-only --no-refine --steps 2000 --points 1000 --hidden 128
  "$SRIF" eval bench/pairs_long.txt --out bench/results/long --no-register \
    --maps "srif-2000-flow-only=bench/results/long-flow-only/runs" --maps "srif=bench/results/srif/runs" \
    --maps "srif-flow-only=bench/results/srif-flow-only/runs" --maps "cpd=$PEERS/cpd" --maps "nicp=$PEERS/nicp"
fi
