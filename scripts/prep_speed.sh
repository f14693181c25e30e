#!/usr/bin/env bash
# Whole-job prep speed (reading, stages, Parquet writing): the ARCTIC sample replicated
# COPIES times (symlinks), run RUNS times each on one pinned core (`taskset -c 0 --jobs 1`:
# the reader and writer threads share that core) and on two cores (`--jobs 2`),
# interleaved so that both see the same machine. Prints every run, then the median and
# best frames/s (frames in, per wall second) and the two-core speed-up of the medians
# and of each pair. Usage: scripts/prep_speed.sh [COPIES=20] [RUNS=9]
set -euo pipefail
cd "$(dirname "$0")/.."
copies="${1:-20}"; runs="${2:-9}"
command -v taskset >/dev/null || { echo "needs taskset (util-linux)" >&2; exit 2; }
cargo build --release --quiet
bin=target/release/manidext
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
scripts/replicate_arctic.sh "$work/arctic" "$copies"
# the embedding once, so that only prep itself is timed
$bin prep --dataset arctic --out "$work/warm" >/dev/null 2>&1
emb="$work/warm/hand_embedding.parquet"
frames=$($bin prep --dataset arctic --input "$work/arctic" --out "$work/o" --embedding "$emb" 2>&1 \
  | sed -n 's/.*; \([0-9]*\) frames in,.*/\1/p')
wall() { /usr/bin/time -f "%e" -o "$work/t" "$@" >/dev/null 2>&1; cat "$work/t"; }
echo "frames in: $frames (ARCTIC sample x$copies)"
echo "run  1-core-s  2-core-s  speed-up"
for i in $(seq "$runs"); do
  one=$(wall taskset -c 0 $bin prep --dataset arctic --input "$work/arctic" --out "$work/o" --embedding "$emb" --jobs 1)
  two=$(wall $bin prep --dataset arctic --input "$work/arctic" --out "$work/o" --embedding "$emb" --jobs 2)
  echo "$i $one $two"
done | tee "$work/runs" | awk '{printf "%3d  %8.2f  %8.2f  %8.2f\n", $1, $2, $3, $2 / $3}'
python3 - "$work/runs" "$frames" <<'PY'
import statistics, sys
rows = [list(map(float, l.split()[1:])) for l in open(sys.argv[1])]
frames = int(sys.argv[2])
one, two = [r[0] for r in rows], [r[1] for r in rows]
m1, m2 = statistics.median(one), statistics.median(two)
pairs = sorted(a / b for a, b in rows)
print(f"one core : median {frames / m1:7.0f} frames/s, best {frames / min(one):7.0f}")
print(f"two cores: median {frames / m2:7.0f} frames/s, best {frames / min(two):7.0f}")
print(f"speed-up : medians {m1 / m2:.2f}x, best runs {min(one) / min(two):.2f}x, pairs {pairs[0]:.2f}-{pairs[-1]:.2f}x (median {statistics.median(pairs):.2f}x)")
PY
