#!/usr/bin/env bash
# The GPU check of issue #29, for the moment a machine with a GPU is lent: the splat
# rasteriser's and the flow's parity tests on the real adapter (the radix sort, the binning,
# forward, every gradient, a short fit against the CPU's; the flow's loss, every gradient and a
# short fit against the CPU sweeps) and the timings (`srif bench --splats --quick`, `srif bench
# --flow --device gpu`: a training step at N 1000 / H 512 and the others beside the CPU's).
# Usage: bench/gpu_check.sh [OUT_DIR]   (run from the repository root; builds in debug)
#        QUICK=1 bench/gpu_check.sh   (the flow bench's N 1000 / H 128 row only: for lavapipe, where
#                                      the wider rows take minutes a step)
set -euo pipefail
out="${1:-${OUT:-gpu_check}}"
mkdir -p "$out"
export SRIF_REQUIRE_GPU=1
cargo build --bin srif 2>&1 | tail -2
cargo test --test splats_gpu -- --nocapture 2>&1 | tee "$out/parity.txt" | grep -E "test result|differ|Gaussians|pairs"
cargo test --test flow_gpu -- --nocapture 2>&1 | tee "$out/flow_parity.txt" | grep -E "test result|loss|ends within"
./target/debug/srif bench --splats --quick 2>&1 | tee "$out/bench.txt" | grep -E "rasteriser|reconstruction"
if [ -n "${QUICK:-}" ]; then rows=(--quick --rounds 1); else rows=(--rounds 2 --row 1000,128 --row 1000,512 --row 2000,512); fi
./target/debug/srif bench --flow --device gpu "${rows[@]}" 2>&1 \
    | tee "$out/flow_bench.txt" | grep -E "==|N ="
echo "wrote $out/parity.txt, $out/flow_parity.txt, $out/bench.txt and $out/flow_bench.txt"
