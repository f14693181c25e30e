#!/usr/bin/env bash
# Peak resident memory of `manidext prep` on the embedded ARCTIC sample and on the sample
# replicated N times (symlinked sequences under new names): it must not grow with the
# dataset. Usage: scripts/prep_rss.sh [N]   (default 20; needs GNU time at /usr/bin/time)
set -euo pipefail
cd "$(dirname "$0")/.."
copies="${1:-20}"
cargo build --release --quiet
bin=target/release/manidext
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
root="$work/arctic"
scripts/replicate_arctic.sh "$root" "$copies"
# one embedding for both runs, so that only prep itself is measured
mkdir -p "$work/one" "$work/many"
$bin prep --dataset arctic --out "$work/one" >/dev/null 2>&1
cp "$work/one/hand_embedding.parquet" "$work/many/"
rss() { /usr/bin/time -f "%M" "$@" 2>&1 >/dev/null | tail -n 1; }
one=$(rss $bin prep --dataset arctic --out "$work/one2" --embedding "$work/one/hand_embedding.parquet")
start=$(date +%s.%N)
many=$(rss $bin prep --dataset arctic --input "$root" --out "$work/many" --embedding "$work/one/hand_embedding.parquet")
end=$(date +%s.%N)
frames=$(python3 -c "import json;print(json.load(open('$work/many/manifest.json'))['frames'])")
echo "peak RSS, sample (3 sequences): ${one} KiB"
echo "peak RSS, sample x${copies} ($((3 * copies)) sequences, ${frames} frames out): ${many} KiB ($(python3 -c "print(round($end-$start,2))") s)"
# the writer buffers one open row group per (dataset, split) (row_group_mb of Arrow data):
# memory stops growing once it is full; smaller row groups lower the plateau

sed -e 's/^row_group_mb = .*/row_group_mb = 16.0/' -e 's/^shard_target_mb = .*/shard_target_mb = 32.0/' \
    -e "s|^root = .*|root = \"$root\"|" -e "s|^hand_model = .*|hand_model = \"$PWD/data/hand_model\"|" \
    data/configs/sample.toml > "$work/small.toml"
small=$(rss $bin prep --config "$work/small.toml" --dataset arctic --out "$work/small" --embedding "$work/one/hand_embedding.parquet")
echo "peak RSS, sample x${copies} with 16 MB row groups, 32 MB shards: ${small} KiB"
