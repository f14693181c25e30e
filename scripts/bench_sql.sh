#!/usr/bin/env bash
# SQL benchmark: prep the embedded sample replicated to >= 100,000 frames (ARCTIC and GRAB
# sequences symlinked under new names, HOI4D once), then run the `manidext stats` queries
# with DataFusion and DuckDB on the same files (scripts/bench_sql.py).
# Usage: scripts/bench_sql.sh [ARCTIC_COPIES] [GRAB_COPIES]   (defaults 400, 450: about 103,000 frames)
# Needs: pip install duckdb (PYTHON: the interpreter that has it; default python3). BIN: another
# manidext binary (default: cargo build --release), to compare two builds on the same files.
set -euo pipefail
cd "$(dirname "$0")/.."
arctic_copies="${1:-400}"
grab_copies="${2:-450}"
if [ -z "${BIN:-}" ]; then
  cargo build --release --quiet
  BIN=target/release/manidext
fi
bin=$BIN
work="${BENCH_DIR:-$(mktemp -d)}"
sample="$PWD/data/sample"
# ARCTIC: every sequence under new numbers
root="$work/arctic"
scripts/replicate_arctic.sh "$root" "$arctic_copies"
# GRAB: <object>_<intent>_<k>.npz
groot="$work/grab"
rm -rf "$groot" && mkdir -p "$groot/grab"
ln -s "$sample/grab/tools" "$groot/tools"
ln -s "$sample/grab/STAND_IN_HAND" "$groot/STAND_IN_HAND"   # made around the stand-in hand, as the sample
for subject in s1 s10; do
  mkdir -p "$groot/grab/$subject"
  for f in "$sample/grab/grab/$subject"/*.npz; do
    stem="$(basename "$f" .npz)"; base="${stem%_[0-9]*}"
    for k in $(seq 0 $((grab_copies - 1))); do
      ln -s "$f" "$groot/grab/$subject/${base}_$((k + 2)).npz"
    done
  done
done
cat > "$work/bench.toml" <<TOML
out = "$work/out"
hand_model = "$PWD/data/hand_model"
[[dataset]]
name = "arctic"
root = "$root"
bps_radius = 0.3
[[dataset]]
name = "grab"
root = "$groot"
bps_radius = 0.1
[[dataset]]
name = "hoi4d"
root = "$sample/hoi4d"
bps_radius = 0.1
TOML
if [ ! -f "$work/out/manifest.json" ]; then
  mkdir -p "$work/out"
  if [ -f out/sample/hand_embedding.parquet ]; then cp out/sample/hand_embedding.parquet "$work/out/"; fi
  start=$(date +%s.%N)
  $bin prep --config "$work/bench.toml" 2>/dev/null
  end=$(date +%s.%N)
  echo "prep: $(python3 -c "print(round($end-$start,1))") s"
fi
"${PYTHON:-python3}" scripts/bench_sql.py "$work/out" --bin "$bin"
echo "(output kept in $work; BENCH_DIR=$work reuses it)"
