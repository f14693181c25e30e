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
# The noise: ddpm at K = 50 is drawn again with seeds 1 and 2 (NOISE_SEEDS), and the table
# gives the spread of the three seeds' figures beside the rows.
#
# Environment: W (target/synthetic), SAMPLERS ("ddpm ddim"), KS ("50 20 10 5"), ETA (0),
# NOISE_SEEDS ("1 2"), BATCH (sample --batch, 32),
# BIN (a manidext binary; default: builds target/release/manidext). Frames/s here are at the
# benchmark's small sizes; scripts/bench_sample.sh gives them at the paper's.
set -euo pipefail
cd "$(dirname "$0")/.."
W=${W:-target/synthetic}
SAMPLERS=${SAMPLERS:-ddpm ddim}
KS=${KS:-50 20 10 5}
ETA=${ETA:-0}
NOISE_SEEDS=${NOISE_SEEDS:-1 2}
BATCH=${BATCH:-32}
if [[ -z "${BIN:-}" ]]; then
    cargo build --release
    BIN=target/release/manidext
fi
for r in stage1 manidext; do
    [ -f "$W/runs/$r/run.json" ] || { echo "no trained run $W/runs/$r: run scripts/synthetic_benchmark.sh first" >&2; exit 1; }
done
G="$W/gen-samplers"
mkdir -p "$G"
run() {  # sampler K seed name
    local s=$1 k=$2 seed=$3 name=$4 extra=()
    [ "$s" = ddim ] && extra=(--eta "$ETA")
    for gt in "" "--gt-contact"; do
        out="$G/$name${gt:+-gt}"
        rm -rf "$out"
        "$BIN" sample --stage1 "$W/runs/stage1" --stage2 "$W/runs/manidext" --data "$W/prep" --split test \
            --sampler "$s" "${extra[@]}" --steps "$k" --samples 1 --seed "$seed" --batch "$BATCH" $gt --out "$out" 2> "$out.log"
        "$BIN" eval --generated "$out" --format json > "$out.json"
        echo "$(date +%T) sampled and evaluated $out" >&2
    done
}
for s in $SAMPLERS; do
    for k in $KS; do
        run "$s" "$k" 0 "$s-$k"
    done
done
for seed in $NOISE_SEEDS; do
    run ddpm 50 "$seed" "ddpm-50-seed$seed"
done
python3 - "$G" "$SAMPLERS" "$KS" "$ETA" "$NOISE_SEEDS" <<'PY'
import json, sys
G, samplers, ks, eta, seeds = sys.argv[1], sys.argv[2].split(), sys.argv[3].split(), sys.argv[4], sys.argv[5].split()
fmt = lambda v, d=3: "-" if v is None else f"{v:.{d}f}"
def one(name):
    report = json.load(open(f"{G}/{name}.json"))
    gen = [r for r in report["summary"] if r["method"] == "generated"]
    assert len(gen) == 1, f"{name}: one dataset expected"
    return report, gen[0]
def figures(name):
    report, a = one(name)
    _, b = one(f"{name}-gt")
    st = report["stage1"][0]["predictors"]["stage 1, per sample"]
    speed = json.load(open(f"{G}/{name}/generated.json"))["speed"]
    total = speed["stage1_seconds"] + speed["maps_seconds"] + speed["stage2_seconds"]
    return [a["pen_cm3"], a["v_contact"], b["v_mpvpe_cm"], a["penetration_rate"], st["auc"], st["iou"],
            speed["frames"] / total if total > 0 else None]
print(f"learning benchmark (synthetic motion set, test split), ManiDext stage 2, one sample per sequence, seed 0; ddim at eta {eta}")
print(f"{'sampler':<8} {'K':>3} {'Pen cm3 ↓':>10} {'V-Contact ↑':>12} {'V-MPVPE cm ↓':>13} {'PenRate ↓':>10} {'C AUC ↑':>8} {'C IoU ↑':>8} {'frames/s':>9}")
def row(label, k, f):
    print(f"{label:<8} {k:>3} {fmt(f[0]):>10} {fmt(f[1]):>12} {fmt(f[2]):>13} {fmt(f[3], 4):>10} {fmt(f[4]):>8} "
          f"{fmt(f[5]):>8} {fmt(f[6], 1):>9}")
for s in samplers:
    for k in ks:
        row(s, k, figures(f"{s}-{k}"))
if seeds and "ddpm" in samplers and "50" in ks:
    runs = [figures("ddpm-50")] + [figures(f"ddpm-50-seed{x}") for x in seeds]
    for x, f in zip(seeds, runs[1:]):
        row(f"ddpm s{x}", 50, f)
    spread = [max(r[i] for r in runs) - min(r[i] for r in runs) for i in range(6)] + [None]
    row("noise", 50, spread)
    print(f"noise: the range (max - min) of ddpm K=50's figures over seeds 0, {', '.join(seeds)}")
PY
