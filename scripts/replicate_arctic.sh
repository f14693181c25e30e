#!/usr/bin/env bash
# Builds an ARCTIC root holding every sequence of the embedded sample COPIES times under
# new numbers (symlinks; the templates are shared). Usage: scripts/replicate_arctic.sh DEST COPIES
set -euo pipefail
dest="$1"; copies="$2"
sample="$(cd "$(dirname "$0")/.." && pwd)/data/sample/arctic_data/data"
rm -rf "$dest" && mkdir -p "$dest/raw_seqs"
ln -s "$sample/meta" "$dest/meta"
ln -s "$sample/STAND_IN_HAND" "$dest/STAND_IN_HAND"   # made around the stand-in hand, as the sample
for subject in s01 s10; do
  mkdir -p "$dest/raw_seqs/$subject"
  for f in "$sample/raw_seqs/$subject"/*.npy; do
    name="$(basename "$f")"; stem="${name%%.*}"; rest="${name#*.}"
    base="${stem%_*}"; number="${stem##*_}"
    for k in $(seq 0 $((copies - 1))); do
      ln -s "$f" "$dest/raw_seqs/$subject/${base}_$(printf %04d $((10#$number + 100 * k))).$rest"
    done
  done
done
