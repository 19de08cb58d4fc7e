#!/usr/bin/env bash
# The GPU check of issue #29, for the moment a machine with a GPU is lent: the splat
# rasteriser's parity tests on the real adapter (the radix sort, the binning, forward, every
# gradient, a short fit against the CPU's) and the timings of both rasterisers
# (`srif bench --splats --quick`).
# Usage: bench/gpu_check.sh [OUT_DIR]   (run from the repository root; builds in debug)
set -euo pipefail
out="${1:-${OUT:-gpu_check}}"
mkdir -p "$out"
export SRIF_REQUIRE_GPU=1
cargo build --bin srif 2>&1 | tail -2
cargo test --test splats_gpu -- --nocapture 2>&1 | tee "$out/parity.txt" | grep -E "test result|differ|Gaussians|pairs"
./target/debug/srif bench --splats --quick 2>&1 | tee "$out/bench.txt" | grep -E "rasteriser|reconstruction"
echo "wrote $out/parity.txt and $out/bench.txt"
