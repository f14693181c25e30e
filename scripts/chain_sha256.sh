#!/usr/bin/env bash
# Runs the README's chain on the embedded sample (prep, train stage1, train stage2, sample,
# eval, view) into one folder and prints the sha256 of everything it wrote that must not
# change when code moves: the prep shards and tables, the loss columns of both runs'
# metrics.parquet (wall time and steps/s are left out: they are clocks), the generated
# shards, `eval --format json`, the MCAP and PNG of `view`, and both runs' weights
# (`model.safetensors`). Two commits that print the same lines behave the same on this CPU
# model (training bits are the same only on one CPU model: flex picks its SIMD kernels at
# run time). Up to commit 4464bd7 the weights' bytes and the generated shards (which record
# the model's sha256, then of `model.bpk` with burn's per-process random parameter ids)
# changed from one training process to the next; compare those lines only from later commits.
#
#   scripts/chain_sha256.sh                 # builds and runs this checkout
#   BIN=/path/to/manidext scripts/chain_sha256.sh   # another build (e.g. an older commit)
#   W=target/chain-old scripts/chain_sha256.sh      # another work folder
#   HASH_ONLY=1 scripts/chain_sha256.sh             # only hash what a run left in the folder
set -euo pipefail
cd "$(dirname "$0")/.."
W=${W:-target/chain}
if [ -z "${BIN:-}" ]; then
    cargo build --release --quiet
    BIN=target/release/manidext
fi
log="$W/log.txt"
step() { "$BIN" "$@" >>"$log" 2>&1 || { echo "failed: manidext $*" >&2; tail -20 "$log" >&2; exit 1; }; }

if [ -z "${HASH_ONLY:-}" ]; then
rm -rf "$W" && mkdir -p "$W"
step prep --out "$W/sample"
step train stage1 --data "$W/sample" --run "$W/run1" --steps 40
step train stage2 --data "$W/sample" --run "$W/run2" --steps 30
step sample --stage1 "$W/run1" --stage2 "$W/run2" --data "$W/sample" --samples 2 --out "$W/generated"
step sample --stage1 "$W/run1" --stage2 "$W/run2" --data "$W/sample" --gt-contact --out "$W/generated-gt"
"$BIN" eval --generated "$W/generated" --format json >"$W/eval.json" 2>>"$log"
"$BIN" eval --generated "$W/generated-gt" --format json >"$W/eval-gt.json" 2>>"$log"
step view --sequence arctic/s10/box_grab_01 --data "$W/sample" --out "$W/view.mcap" --png "$W/view.png"
step view --sequence arctic/s10/box_grab_01 --generated "$W/generated" --out "$W/view-generated.mcap"
fi

for run in run1 run2; do
    cols=$("$BIN" sql "SELECT * FROM metrics LIMIT 1" --data "$W/$run" --format csv | sed -n 1p | tr ',' '\n' |
        grep -E '^(step|loss.*|validation_loss|learning_rate|gradient_norm)$' | paste -sd, -)
    "$BIN" sql "SELECT $cols FROM metrics ORDER BY step" --data "$W/$run" --format csv >"$W/$run-losses.csv"
done

cd "$W"
{
    find sample -type f -name '*.parquet' | sort
    find generated generated-gt -type f -name '*.parquet' | sort
    find run1 run2 -type f -name model.safetensors | sort
    echo run1-losses.csv run2-losses.csv eval.json eval-gt.json view.mcap view.png view-generated.mcap | tr ' ' '\n'
} | xargs sha256sum
