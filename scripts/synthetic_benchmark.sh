#!/usr/bin/env bash
# Does it learn? The learning benchmark of issue 14 on a synthetic set with known ground
# truth (data/make_synthetic.py: the stand-in hand grasping a cube, a cylinder and a flat
# box along random trajectories, GRAB layout, 240 sequences, the test subject's 48 unseen).
#
#   scripts/synthetic_benchmark.sh            # about 15 minutes on a 2-core CPU
#
# It preps the set, trains a small stage 1, stage 2 as ManiDext and as MDM† (ψ only) for a
# bounded number of steps on the CPU (flex), samples the test split with each (and once
# more from the ground truth's maps, for V-MPVPE), evaluates, and prints the paper's table
# for both side by side, with stage 1's contact AUC on the held-out trajectories next to
# the trivial predictor's (the train split's mean C per object point).
#
# Environment: STEPS1 (stage 1 steps, default 500), STEPS2 (each stage 2, default 240),
# SEQUENCES (240), SAMPLE_STEPS (20), BUDGET_S (a hard stop per training run: Ctrl-C, so
# the run writes its checkpoint and sampling uses it; default 420), PYTHON (an interpreter
# with numpy, scipy and trimesh; default: a venv of its own in target/synth-venv).
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS1=${STEPS1:-500}
STEPS2=${STEPS2:-240}
SEQUENCES=${SEQUENCES:-240}
SAMPLE_STEPS=${SAMPLE_STEPS:-20}
BUDGET_S=${BUDGET_S:-420}
W=target/synthetic
if [ -z "${PYTHON:-}" ]; then
    if [ ! -x target/synth-venv/bin/python ]; then
        python3 -m venv target/synth-venv
        target/synth-venv/bin/pip install -q numpy scipy trimesh
    fi
    PYTHON=target/synth-venv/bin/python
fi
cargo build --release
BIN=target/release/manidext
start=$(date +%s)
stamp() { echo "[$(( $(date +%s) - start )) s] $*"; }
if [ ! -f "$W/raw/done" ]; then
    rm -rf "$W/raw"
    "$PYTHON" data/make_synthetic.py "$W/raw" --sequences "$SEQUENCES"
    touch "$W/raw/done"
fi
stamp "synthetic set written"
"$BIN" prep --config scripts/synthetic/prep.toml --resume
stamp "prepped"
rm -rf "$W/runs" "$W/gen"
train() { # stage config run steps
    local code=0
    timeout -s INT "$BUDGET_S" "$BIN" train "$1" --config "scripts/synthetic/$2.toml" --run "$W/runs/$3" --steps "$4" || code=$?
    [ "$code" = 0 ] || [ "$code" = 130 ] || [ "$code" = 124 ] || exit "$code"
    stamp "trained $3"
}
train stage1 stage1 stage1 "$STEPS1"
train stage2 stage2_manidext manidext "$STEPS2"
train stage2 stage2_mdm mdm "$STEPS2"
for m in manidext mdm; do
    for gt in "" "--gt-contact"; do
        out="$W/gen/$m${gt:+-gt}"
        "$BIN" sample --stage1 "$W/runs/stage1" --stage2 "$W/runs/$m" --data "$W/prep" --split test \
            --steps "$SAMPLE_STEPS" --samples 1 --seed 0 $gt --out "$out"
        "$BIN" eval --generated "$out" --format json > "$out.json"
        stamp "sampled and evaluated $out"
    done
done
python3 - "$W/gen" <<'PY'
import json, sys
gen = sys.argv[1]
def rows(name):
    return {(r["dataset"], r["method"]): r for r in json.load(open(f"{gen}/{name}.json"))["summary"]}
fmt = lambda v, d=3: "-" if v is None else f"{v:.{d}f}"
print()
print("synthetic benchmark (test split: unseen trajectories), flex CPU")
print(f"{'method':<22} {'Pen cm3 ↓':>10} {'V-Contact ↑':>12} {'V-MPVPE cm ↓':>13} {'PenRate ↓':>10} {'C AUC ↑':>8} {'prior AUC':>10}")
for label, m in (("ground truth", "manidext"), ("MDM† (ψ only)", "mdm"), ("ManiDext", "manidext")):
    r, g = rows(m), rows(m + "-gt")
    for dataset in sorted({k[0] for k in r}):
        if label == "ground truth":
            a, b = r[(dataset, "ground truth")], g[(dataset, "ground truth")]
        else:
            a, b = r[(dataset, "generated")], g[(dataset, "generated")]
        print(f"{label:<22} {fmt(a['pen_cm3']):>10} {fmt(a['v_contact']):>12} {fmt(b['v_mpvpe_cm']):>13} "
              f"{fmt(a['penetration_rate'], 4):>10} {fmt(a['contact_auc']):>8} {fmt(a['prior_auc']):>10}")
print("Pen, V-Contact, PenRate and C AUC: hands from stage 1's sampled maps; V-MPVPE: from the ground truth's maps.")
print("C AUC is stage 1's (the same run for both methods); prior AUC: the train split's mean C per point.")
PY
stamp "done"
