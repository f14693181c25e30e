#!/usr/bin/env bash
# Sampling speed at the paper's model sizes (latent 512, 4 layers, 4 heads, ff 1024, L 120):
# frames per second of stage 1, stage 2 and both, on one sequence of the embedded sample,
# for K respaced steps each (the paper reports 17 FPS on one RTX 3090).
#
#   scripts/bench_sample.sh [K ...]        # default: 50 100; needs `manidext prep` first
#   SAMPLERS="ddpm ddim" scripts/bench_sample.sh 50 10 5   # each K with each sampler (ddim at eta 0)
#
# The two runs are trained for one step only (their weights do not change the cost);
# DEVICE=vulkan runs on a GPU (a build with --features vulkan).
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=("$@")
[ ${#STEPS[@]} -gt 0 ] || STEPS=(50 100)
DEVICE=${DEVICE:-flex}
W=target/bench-sample
# BIN= times another build (an older commit's binary, for a before/after)
if [[ -z "${BIN:-}" ]]; then
    cargo build --release
    BIN=target/release/manidext
fi
rm -rf "$W" && mkdir -p "$W/configs"
for stage in 1 2; do
    sed -e 's/^latent = .*/latent = 512/' -e 's/^layers = .*/layers = 4/' -e 's/^feed_forward = .*/feed_forward = 1024/' \
        -e 's/^steps = .*/steps = 1/' -e 's/^checkpoint_every = .*/checkpoint_every = 1/' -e 's/^validate_every = .*/validate_every = 1/' \
        -e 's/^batch_size = .*/batch_size = 2/' -e 's/^validation_windows = .*/validation_windows = 1/' \
        "data/configs/stage$stage.toml" > "$W/configs/stage$stage.toml"
    "$BIN" train "stage$stage" --config "$W/configs/stage$stage.toml" --data out/sample --run "$W/run$stage" --device "$DEVICE" >/dev/null 2>"$W/train$stage.log" || { cat "$W/train$stage.log"; exit 1; }
done
for s in ${SAMPLERS:-ddpm}; do
    for k in "${STEPS[@]}"; do
        echo "$s, K = $k:"
        "$BIN" sample --stage1 "$W/run1" --stage2 "$W/run2" --data out/sample --sequence arctic/s10/box_grab_01 \
            --sampler "$s" --steps "$k" --out "$W/gen-$s-$k" --device "$DEVICE" 2>&1 | grep -E "frames/s|s \(stage 1"
    done
done
