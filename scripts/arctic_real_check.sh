#!/usr/bin/env bash
# The real-data checks we trust (issue 38), on real ARCTIC as released with the real MANO:
# prep with data/configs/arctic_real.toml, then `manidext verify`:
#   - the stored (canonical) hands, posed from the output alone, against the raw hands the
#     reader poses, mapped into the object frame: every vertex within TOLERANCE (1e-6 m);
#   - the ground truth's own Pen, V-Contact and penetration rate, as `eval` scores them
#     (real captures are not penetration-free: these are the floor a model is compared with).
#
#   scripts/arctic_real_check.sh ARCTIC_ROOT MANO_DIR                       # every sequence
#   scripts/arctic_real_check.sh ARCTIC_ROOT MANO_DIR s01/box_grab_01 ...   # only these
#
# ARCTIC_ROOT holds raw_seqs/ and meta/ (the research-licensed data is read where it is; a
# subset is a folder of symlinks under WORK). Environment: BIN (a manidext binary; default:
# cargo build --release), WORK (default target/arctic_check), TOLERANCE (metres, 1e-6),
# EMBEDDING (a hand_embedding.parquet made with this MANO, to skip its computation), CONFIG
# (another prep config, default data/configs/arctic_real.toml; the test's has a short
# embedding optimisation).
# Prints verify's table, writes $WORK/verify.json, and exits non-zero when a check fails.
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 2 ] || { echo "usage: $0 ARCTIC_ROOT MANO_DIR [sNN/<sequence> ...]" >&2; exit 2; }
root=$(realpath "$1"); mano=$(realpath "$2"); shift 2
WORK=${WORK:-target/arctic_check}
TOLERANCE=${TOLERANCE:-1e-6}
CONFIG=${CONFIG:-data/configs/arctic_real.toml}
if [ -z "${BIN:-}" ]; then
    cargo build --release
    BIN=target/release/manidext
fi
[ -d "$root/raw_seqs" ] || { echo "$root has no raw_seqs/ (give ARCTIC's data folder)" >&2; exit 2; }
rm -rf "$WORK"
mkdir -p "$WORK"
input=$root
if [ $# -gt 0 ]; then
    input=$WORK/arctic
    mkdir -p "$input/raw_seqs"
    ln -s "$root/meta" "$input/meta"
    for s in "$@"; do
        subject=${s%%/*}
        mkdir -p "$input/raw_seqs/$subject"
        for ext in mano.npy object.npy; do
            [ -f "$root/raw_seqs/$s.$ext" ] || { echo "no $root/raw_seqs/$s.$ext" >&2; exit 2; }
            ln -s "$root/raw_seqs/$s.$ext" "$input/raw_seqs/$s.$ext"
        done
    done
fi
embedding=()
[ -n "${EMBEDDING:-}" ] && embedding=(--embedding "$EMBEDDING")
"$BIN" prep --config "$CONFIG" --input "$input" --hand-model "$mano" --out "$WORK/prep" \
    "${embedding[@]}"
"$BIN" verify --data "$WORK/prep" --tolerance "$TOLERANCE" --json "$WORK/verify.json"
