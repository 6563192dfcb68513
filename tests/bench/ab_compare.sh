#!/usr/bin/env bash
# Interleaved A/B timing of two benchmark commands on a noisy machine: both run every round, in an order that
# alternates, ROUNDS times, and the median of the per-round ratios is printed. KEY is the field of the JSON line
# to compare (e.g. encoder_step_ms_b64 of bench_encoder).
#   tests/bench/ab_compare.sh 8 encoder_step_ms_b64 \
#       "build-old/tests/bench_encoder --batches 64 --iters 10" "build/tests/bench_encoder --batches 64 --iters 10"
set -euo pipefail
if [[ $# -ne 4 || $1 == --help || $1 == -h ]]; then
  sed -n '2,6p' "$0" | sed 's/^# \{0,1\}//'
  [[ $# -eq 4 || ${1:-} == --help || ${1:-} == -h ]] && exit 0 || exit 2
fi
rounds=$1 key=$2 A=$3 B=$4
get() {
  local out
  out=$(eval "$1" | grep '^{' | tail -1) || { echo "ab_compare: '$1' printed no JSON line" >&2; exit 1; }
  python3 -c "import json,sys; print(json.loads(sys.argv[1])[sys.argv[2]])" "$out" "$key"
}
for ((r = 1; r <= rounds; ++r)); do
  if ((r % 2)); then a=$(get "$A"); b=$(get "$B"); else b=$(get "$B"); a=$(get "$A"); fi
  echo "$a $b"
done | python3 -c '
import statistics as st, sys
rows = [tuple(map(float, l.split())) for l in sys.stdin if l.strip()]
print("| round | A | B | B/A |")
print("|---:|---:|---:|---:|")
for i, (a, b) in enumerate(rows, 1):
    print(f"| {i} | {a:.2f} | {b:.2f} | {b / a:.3f} |")
print(f"| median | {st.median(r[0] for r in rows):.2f} | {st.median(r[1] for r in rows):.2f} | "
      f"**{st.median(r[1] / r[0] for r in rows):.3f}** |")'
