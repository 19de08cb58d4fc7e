#!/bin/bash
# The lifted-landmark ablation of BENCHMARKS.md ("Matches lifted from the views"): per pair of
# bench/semantic/pairs.txt, srif run's views (16 at 256²) and srif run's flow + refinement with
# the register flags given (none: the flow alone), then every map scored against the landmarks.
#   bench/tools/semantic_lift.sh OUT TAG [srif register flags...]
#   e.g. bench/tools/semantic_lift.sh /tmp/lift strict --lift-landmarks 200 --lift-min-views 4
set -euo pipefail
out=$(realpath -m "$1"); tag=$2; shift 2
srif=${SRIF:-$(dirname "$0")/../../target/release/srif}
srif=$(realpath "$srif")
cd "$(dirname "$0")/../semantic"
grep -v '^#' pairs.txt | while read -r src tgt _; do
  [ -z "$src" ] && continue
  name=$(basename "$src" .obj)__$(basename "$tgt" .obj)
  views=$out/views/$name; run=$out/runs_$tag/$name
  [ -f "$views/cameras.json" ] || "$srif" render "$src" "$tgt" --out "$views" > /dev/null
  [ -f "$run/s2t.txt" ] || "$srif" register "$src" "$tgt" --out "$run" --views "$views" --steps 800 "$@" > /dev/null
  for kind in "" _flow _lift; do
    [ -f "$run/s2t$kind.txt" ] || continue
    mkdir -p "$out/maps/$tag$kind/$name"
    cp "$run/s2t$kind.txt" "$out/maps/$tag$kind/$name/s2t.txt"
    if [ -f "$run/t2s$kind.txt" ]; then cp "$run/t2s$kind.txt" "$out/maps/$tag$kind/$name/t2s.txt"; fi
  done
  echo "$name done"
done
maps=()
for m in "$out"/maps/"$tag"*; do maps+=(--maps "$(basename "$m")=$m"); done
"$srif" eval pairs.txt --no-register "${maps[@]}" --maps cpd=peers/cpd --out "$out/eval_$tag"
