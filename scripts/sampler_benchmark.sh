#!/usr/bin/env bash
# Few-step sampling on the learning benchmark (issue 39): the trained stage 1 and ManiDext
# stage 2 of scripts/synthetic_benchmark.sh, sampled on its test split with each sampler
# (ddpm, ddim at eta 0) and K respaced steps (50, 20, 10, 5), one sample per sequence and
# seed 0, each scored by `manidext eval`: Pen, V-Contact and the penetration rate of hands
# from stage 1's sampled maps, V-MPVPE of hands from the ground truth's maps (a second call
# with --gt-contact), stage 1's per-sample contact AUC and IoU, and frames/s of the
# maps call (stage 1, the correspondences and stage 2, as generated.json records them).
#
#   scripts/synthetic_benchmark.sh         # once: trains the runs (~46 min)
#   scripts/sampler_benchmark.sh           # then this (~15 min on 2 cores)
#
# Environment: W (target/synthetic), SAMPLERS ("ddpm ddim"), KS ("50 20 10 5"), ETA (0),
# BIN (a manidext binary; default: builds target/release/manidext). Frames/s here are at the
# benchmark's small sizes; scripts/bench_sample.sh gives them at the paper's.
set -euo pipefail
cd "$(dirname "$0")/.."
W=${W:-target/synthetic}
SAMPLERS=${SAMPLERS:-ddpm ddim}
KS=${KS:-50 20 10 5}
ETA=${ETA:-0}
if [[ -z "${BIN:-}" ]]; then
    cargo build --release
    BIN=target/release/manidext
fi
for r in stage1 manidext; do
    [ -f "$W/runs/$r/run.json" ] || { echo "no trained run $W/runs/$r: run scripts/synthetic_benchmark.sh first" >&2; exit 1; }
done
G="$W/gen-samplers"
mkdir -p "$G"
for s in $SAMPLERS; do
    for k in $KS; do
        extra=()
        [ "$s" = ddim ] && extra=(--eta "$ETA")
        for gt in "" "--gt-contact"; do
            out="$G/$s-$k${gt:+-gt}"
            "$BIN" sample --stage1 "$W/runs/stage1" --stage2 "$W/runs/manidext" --data "$W/prep" --split test \
                --sampler "$s" "${extra[@]}" --steps "$k" --samples 1 --seed 0 $gt --out "$out" 2> "$out.log"
            "$BIN" eval --generated "$out" --format json > "$out.json"
            echo "$(date +%T) sampled and evaluated $out" >&2
        done
    done
done
python3 - "$G" "$SAMPLERS" "$KS" "$ETA" <<'PY'
import json, sys
G, samplers, ks, eta = sys.argv[1], sys.argv[2].split(), sys.argv[3].split(), sys.argv[4]
fmt = lambda v, d=3: "-" if v is None else f"{v:.{d}f}"
def one(name):
    report = json.load(open(f"{G}/{name}.json"))
    gen = [r for r in report["summary"] if r["method"] == "generated"]
    assert len(gen) == 1, f"{name}: one dataset expected"
    return report, gen[0]
rows = []
print(f"learning benchmark (synthetic motion set, test split), ManiDext stage 2, one sample per sequence, seed 0; ddim at eta {eta}")
print(f"{'sampler':<8} {'K':>3} {'Pen cm3 ↓':>10} {'V-Contact ↑':>12} {'V-MPVPE cm ↓':>13} {'PenRate ↓':>10} {'C AUC ↑':>8} {'C IoU ↑':>8} {'frames/s':>9}")
for s in samplers:
    for k in ks:
        report, a = one(f"{s}-{k}")
        _, b = one(f"{s}-{k}-gt")
        st = report["stage1"][0]["predictors"]["stage 1, per sample"]
        speed = json.load(open(f"{G}/{s}-{k}/generated.json"))["speed"]
        total = speed["stage1_seconds"] + speed["maps_seconds"] + speed["stage2_seconds"]
        fps = speed["frames"] / total if total > 0 else None
        print(f"{s:<8} {k:>3} {fmt(a['pen_cm3']):>10} {fmt(a['v_contact']):>12} {fmt(b['v_mpvpe_cm']):>13} "
              f"{fmt(a['penetration_rate'], 4):>10} {fmt(st['auc']):>8} {fmt(st['iou']):>8} {fmt(fps, 1):>9}")
PY
