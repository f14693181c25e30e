#!/usr/bin/env bash
# Writes views of the embedded sample (every prepared sequence, and the generated
# sequences of out/generated when present) and decodes every message with the MCAP
# project's Python packages (scripts/check_mcap.py). Not needed by CI.
#
#   scripts/check_mcap.sh            # after `manidext prep` (and optionally `manidext sample`)
set -euo pipefail
cd "$(dirname "$0")/.."
V=target/mcap-venv
if [ ! -x "$V/bin/python" ]; then
    python3 -m venv "$V"
    "$V/bin/pip" install --quiet "mcap==1.2.*" "mcap-protobuf-support==0.5.*"
fi
cargo build --release
BIN=target/release/manidext
W=target/mcap-check
rm -rf "$W" && mkdir -p "$W"
files=()
for id in $("$BIN" sql "select sequence_id from sequences order by sequence_id" --format csv 2>/dev/null | tail -n +2); do
    out="$W/$(echo "$id" | tr '/' '_').mcap"
    "$BIN" view --sequence "$id" --out "$out" 2>/dev/null
    files+=("$out")
done
if [ -f out/generated/generated.json ]; then
    for id in $("$BIN" sql "select distinct sequence_id from generated order by sequence_id" --data out/generated --format csv 2>/dev/null | tail -n +2); do
        out="$W/generated_$(echo "$id" | tr '/' '_').mcap"
        "$BIN" view --sequence "$id" --generated out/generated --out "$out" 2>/dev/null
        files+=("$out")
    done
fi
"$V/bin/python" scripts/check_mcap.py "${files[@]}"
