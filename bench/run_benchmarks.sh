#!/usr/bin/env bash
# Reproduce BENCHMARKS.md: peers (Python venv), this project's registration with and without
# the refinement, then one table over everything. Run from the repository root.
set -euo pipefail
SRIF=${SRIF:-target/release/srif}
SETTINGS=${SETTINGS:---steps 500 --points 500 --hidden 64}
PEERS=bench/peers/out
if [ ! -d "$PEERS/pyfm" ]; then
  python3 -m venv bench/peers/.venv
  bench/peers/.venv/bin/pip install -r bench/peers/requirements.txt
  bench/peers/.venv/bin/python bench/peers/run_peers.py bench/pairs.txt "$PEERS"
fi
# shellcheck disable=SC2086
"$SRIF" eval bench/pairs.txt --out bench/results/srif $SETTINGS
# shellcheck disable=SC2086
"$SRIF" eval bench/pairs.txt --out bench/results/srif-flow-only --no-refine $SETTINGS
"$SRIF" eval bench/pairs.txt --out bench/results --no-register \
  --maps "srif=bench/results/srif/runs" --maps "srif-flow-only=bench/results/srif-flow-only/runs" \
  --maps "pyfm=$PEERS/pyfm" --maps "cpd=$PEERS/cpd" --maps "nicp=$PEERS/nicp" --maps "nicp-sumner=$PEERS/nicp-sumner"
