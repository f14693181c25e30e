#!/usr/bin/env bash
# Does it learn? The learning benchmark on a synthetic set with known ground truth
# (data/make_synthetic.py: the stand-in hand grasping a cube, a cylinder and a flat box along
# random trajectories, GRAB layout, 960 sequences, the test subject's 48 unseen): the paper's
# Tab. 2, all five rows, and stage 1's contact maps scored as a generative model's.
#
#   scripts/synthetic_benchmark.sh                   # the motion set, Tab. 2 (times: docs/benchmarks.md)
#   CONTACTS=random scripts/synthetic_benchmark.sh   # the random set, Tab. 2
#   TABLE=3 scripts/synthetic_benchmark.sh           # the motion set, Tab. 3 and World*
#
# Two sets (`make_synthetic.py --contacts`): `motion` (the default), where each sequence's
# grasp is a documented function of the object's motion as ψ shows it (four side grasps per
# object; the side that trails the slide in the object's frame), so that a stage 1 that reads
# ψ can beat the per-object prior; and `random`, where the grasp (two per object) is drawn
# apart from the motion, the check of a generative stage 1's diversity (mode coverage). Each
# set lives in its own folder (target/synthetic, target/synthetic-random). On the motion set
# the script first checks that the set can be learnt at all: a nearest-centroid classifier
# on the prepped ψ must recover at least 95 % of the test grasps
# (scripts/synthetic/learnability.py), or it stops.
#
# It preps the set, trains a stage 1 and, from it, stage 2 five times at equal step budgets —
# MDM† (ψ only), C-Map (ψ + C), C&E-Map (ψ + C + E_map), C&E-Map* (the same with the
# attraction and consistency losses) and ManiDext (with the residual), the configs
# scripts/synthetic/stage2_*.toml, scaled-down copies of data/configs/stage2_*.toml — on the
# CPU (flex), samples the test split with each (and once more from the ground truth's maps,
# for V-MPVPE), evaluates, and prints Tab. 2 (Pen, V-Contact, V-MPVPE, penetration rate)
# with a ground-truth row and whether the paper's ordering holds. Stage 1 is then sampled
# STAGE1_SAMPLES (4) times per test sequence and scored against the priors over all points
# and over each object's candidate points (`manidext eval`'s stage-1 table: per-sample AUC,
# AUC of the mean of the samples, best of them, IoU of C > 0.5, mode accuracy and coverage),
# with the targets of issue 37. Each run's loss curves (weighted terms and validation loss
# against step) go to $W/plots/<run>.png.
#
# TABLE=3 runs the paper's Tab. 3 instead: ManiDext (the object frame, the geodesic
# embedding) against the same model in the world frame ("World Coord", `prep --frame world`)
# and on the "Part Label" and "Vertex Coord" representations (`prep --correspondence
# parts|vertex`), each with a stage 1 and a stage 2 of its own at equal budgets, and prints
# Tab. 3's table (Pen, V-Contact, V-MPVPE) with the verdict on the paper's ordering.
#
# Environment: CONTACTS (motion, default, or random), TABLE (2, default, or 3), STEPS1 (stage
# 1 steps, default 6000: at 3 000 stage 1 met two of issue 37's three targets with seeds 1
# and 2 and one with seed 0; at 6 000 seed 0 met all three; TABLE=3: 3000), STEPS2 (each
# stage 2, default 600), SEQUENCES (960), TEST_SHARE
# (0.05: 48 test sequences, so that sampling stays short while training sees 912), SAMPLE_STEPS
# (20), STAGE1_SAMPLES (4), BUDGET_S (a hard stop per training run: Ctrl-C, so the run writes
# its checkpoint and sampling uses it; default 1200), PYTHON (an interpreter with numpy, scipy,
# trimesh, pyarrow and matplotlib; default: a venv of its own in target/synth-venv), BIN (a
# manidext binary to use instead of building target/release/manidext).
set -euo pipefail
cd "$(dirname "$0")/.."
CONTACTS=${CONTACTS:-motion}
# Tab. 3 trains four stage 1s: at 6 000 steps each the table would take over an hour, so it
# keeps the 3 000 it was measured at (docs/benchmarks.md)
if [ "${TABLE:-2}" = 3 ]; then STEPS1=${STEPS1:-3000}; else STEPS1=${STEPS1:-6000}; fi
STEPS2=${STEPS2:-600}
SEQUENCES=${SEQUENCES:-960}
TEST_SHARE=${TEST_SHARE:-0.05}
SAMPLE_STEPS=${SAMPLE_STEPS:-20}
STAGE1_SAMPLES=${STAGE1_SAMPLES:-4}
BUDGET_S=${BUDGET_S:-1200}
case "$CONTACTS" in
    motion) W=target/synthetic ;;
    random) W=target/synthetic-random ;;
    *) echo "CONTACTS must be motion or random, not $CONTACTS" >&2; exit 2 ;;
esac
if [ -z "${PYTHON:-}" ]; then
    if [ ! -x target/synth-venv/bin/python ]; then
        python3 -m venv target/synth-venv
        target/synth-venv/bin/pip install -q numpy scipy trimesh pyarrow matplotlib
    fi
    PYTHON=target/synth-venv/bin/python
fi
if [ -z "${BIN:-}" ]; then
    cargo build --release
    BIN=target/release/manidext
fi
start=$(date +%s)
stamp() { echo "[$(( $(date +%s) - start )) s] $*"; }
made="--contacts $CONTACTS --sequences $SEQUENCES --test-share $TEST_SHARE"
if [ "$(cat "$W/raw/done" 2>/dev/null)" != "$made" ]; then
    rm -rf "$W/raw" "$W/prep" "$W"/prep_*
    "$PYTHON" data/make_synthetic.py "$W/raw" $made
    echo "$made" > "$W/raw/done"
fi
# a set made before prep asked for it: made around the stand-in hand all the same
[ -f "$W/raw/grab/STAND_IN_HAND" ] || "$PYTHON" -c "import sys; sys.path.insert(0, 'data'); import writers
writers.mark_stand_in('$W/raw/grab', 'data/make_synthetic.py')"
stamp "synthetic set written ($made)"
prep() { # out [settings...]
    local out=$1
    shift
    "$BIN" prep --config scripts/synthetic/prep.toml --input "$W/raw/grab" --out "$out" --resume "$@"
}
prep "$W/prep"
stamp "prepped"
if [ "$CONTACTS" = motion ]; then
    "$PYTHON" scripts/synthetic/learnability.py "$W/prep" "$W/raw/grab/grasps.json"
fi
train() { # stage config run steps [data]
    local code=0
    timeout -s INT "$BUDGET_S" "$BIN" train "$1" --config "scripts/synthetic/$2.toml" --run "$W/$RUNS/$3" --steps "$4" \
        --data "${5:-$W/prep}" || code=$?
    [ "$code" = 0 ] || [ "$code" = 130 ] || [ "$code" = 124 ] || exit "$code"
    stamp "trained $3"
}
if [ "${TABLE:-2}" = 3 ]; then
    RUNS=runs3
    rm -rf "$W/runs3" "$W/gen3"
    VARIANTS="geodesic world parts vertex"
    for v in $VARIANTS; do
        data="$W/prep"
        if [ "$v" != geodesic ]; then
            data="$W/prep_$v"
            if [ "$v" = world ]; then setting="--frame world"; else setting="--correspondence $v"; fi
            prep "$data" $setting
            stamp "prepped $v"
        fi
        train stage1 stage1 "stage1_$v" "$STEPS1" "$data"
        train stage2 stage2_manidext "$v" "$STEPS2" "$data"
        for gt in "" "--gt-contact"; do
            out="$W/gen3/$v${gt:+-gt}"
            "$BIN" sample --stage1 "$W/runs3/stage1_$v" --stage2 "$W/runs3/$v" --data "$data" --split test \
                --steps "$SAMPLE_STEPS" --samples 1 --seed 0 $gt --out "$out"
            "$BIN" eval --generated "$out" --format json > "$out.json"
            stamp "sampled and evaluated $out"
        done
    done
    # the paper's World* test: the test trajectories turned about the up axis (y here) and
    # moved, as trajectory files (mean-shape hands), beside the same files unchanged
    "$PYTHON" scripts/synthetic/rotate_test.py "$W/prep" "$W/rotated"
    "$PYTHON" scripts/synthetic/rotate_test.py "$W/prep" "$W/unrotated" --max-angle 0 --offset 0
    for v in geodesic world; do
        data="$W/prep"
        [ "$v" = world ] && data="$W/prep_world"
        for t in unrotated rotated; do
            out="$W/gen3/$v-$t"
            "$BIN" sample --stage1 "$W/runs3/stage1_$v" --stage2 "$W/runs3/$v" --data "$data" \
                --trajectory "$W/$t"/*.txt --steps "$SAMPLE_STEPS" --samples 1 --seed 0 --out "$out"
            "$BIN" eval --generated "$out" --format json > "$out.json"
            stamp "sampled and evaluated $out"
        done
    done
    "$PYTHON" scripts/synthetic/plot_losses.py "$W/runs3" "$W/plots3"
    python3 - "$W/gen3" "$W/runs3" <<'PY'
import glob, json, os, sys
gen, runs = sys.argv[1], sys.argv[2]
def rows(name):
    return {(r["dataset"], r["method"]): r for r in json.load(open(f"{gen}/{name}.json"))["summary"]}
def steps(name):
    done = sorted(glob.glob(f"{runs}/{name}/checkpoints/step-*"))
    return int(os.path.basename(done[-1])[5:]) if done else 0
fmt = lambda v, d=3: "-" if v is None else f"{v:.{d}f}"
methods = [("ManiDext", "geodesic"), ("World Coord", "world"), ("Part Label", "parts"), ("Vertex Coord", "vertex")]
print()
print("synthetic benchmark, the paper's Tab. 3 (test split: unseen trajectories), flex CPU")
print(f"{'method':<14} {'steps 1/2':>11} {'Pen cm3 ↓':>10} {'V-Contact ↑':>12} {'V-MPVPE cm ↓':>13} {'PenRate ↓':>10} {'C AUC ↑':>8}")
table = {}
datasets = sorted({k[0] for k in rows("geodesic")})
for dataset in datasets:
    g0 = rows("geodesic")[(dataset, "ground truth")]
    print(f"{'ground truth':<14} {'-':>11} {fmt(g0['pen_cm3']):>10} {fmt(g0['v_contact']):>12} {'-':>13} {fmt(g0['penetration_rate'], 4):>10} {'-':>8}")
    for label, m in methods:
        a, b = rows(m)[(dataset, "generated")], rows(m + "-gt")[(dataset, "generated")]
        table[(dataset, label)] = (a["pen_cm3"], a["v_contact"], b["v_mpvpe_cm"])
        n = f"{steps('stage1_' + m)}/{steps(m)}"
        print(f"{label:<14} {n:>11} {fmt(a['pen_cm3']):>10} {fmt(a['v_contact']):>12} {fmt(b['v_mpvpe_cm']):>13} "
              f"{fmt(a['penetration_rate'], 4):>10} {fmt(a['contact_auc']):>8}")
print("Pen, V-Contact, PenRate, C AUC: from each variant's own stage-1 samples; V-MPVPE: from the ground truth's maps.")
print()
print("World* (the test trajectories turned about the up axis and moved; trajectory files, so mean-shape hands)")
print(f"{'method':<14} {'trajectories':<12} {'Pen cm3 ↓':>10} {'V-Contact ↑':>12} {'PenRate ↓':>10}")
for label, m in [("ManiDext", "geodesic"), ("World Coord", "world")]:
    for t in ("unrotated", "rotated"):
        for r in json.load(open(f"{gen}/{m}-{t}.json"))["summary"]:
            print(f"{label:<14} {t:<12} {fmt(r['pen_cm3']):>10} {fmt(r['v_contact']):>12} {fmt(r['penetration_rate'], 4):>10}")
budgets = {steps(m) for _, m in methods} | {steps("stage1_" + m) for _, m in methods}
if len({steps(m) for _, m in methods}) > 1 or len({steps("stage1_" + m) for _, m in methods}) > 1:
    print("WARNING: the runs stopped at different steps (BUDGET_S cut some): unequal budgets")
print("the paper's ordering (ManiDext best on every metric):")
for dataset in datasets:
    for k, (metric, lower) in enumerate((("Pen", True), ("V-Contact", False), ("V-MPVPE", True))):
        vals = [(label, table[(dataset, label)][k]) for label, _ in methods]
        if any(v is None for _, v in vals):
            print(f"  {metric}: not measured")
            continue
        top = (min if lower else max)(round(v, 3) for _, v in vals)
        winners = [l for l, v in vals if round(v, 3) == top]
        order = ", ".join(f"{l} {v:.3f}" for l, v in vals)
        verdict = " (holds)" if winners == ["ManiDext"] else (" (tied)" if "ManiDext" in winners else " (does not hold)")
        print(f"  {metric}: best {' = '.join(winners)}{verdict}  ({order})")
PY
    stamp "done"
    exit 0
fi
RUNS=runs
rm -rf "$W/runs" "$W/gen"
train stage1 stage1 stage1 "$STEPS1"
METHODS="mdm cmap cemap cemap_star manidext"
for m in $METHODS; do
    train stage2 "stage2_$m" "$m" "$STEPS2"
done
"$PYTHON" scripts/synthetic/plot_losses.py "$W/runs" "$W/plots"
stamp "loss curves in $W/plots"
for m in $METHODS; do
    for gt in "" "--gt-contact"; do
        out="$W/gen/$m${gt:+-gt}"
        "$BIN" sample --stage1 "$W/runs/stage1" --stage2 "$W/runs/$m" --data "$W/prep" --split test \
            --steps "$SAMPLE_STEPS" --samples 1 --seed 0 $gt --out "$out"
        "$BIN" eval --generated "$out" --format json > "$out.json"
        stamp "sampled and evaluated $out"
    done
done
python3 - "$W/gen" "$W/runs" <<'PY'
import json, sys
gen, runs = sys.argv[1], sys.argv[2]
def rows(name):
    return {(r["dataset"], r["method"]): r for r in json.load(open(f"{gen}/{name}.json"))["summary"]}
def steps(name):
    import glob, os
    done = sorted(glob.glob(f"{runs}/{name}/checkpoints/step-*"))
    return int(os.path.basename(done[-1])[5:]) if done else 0
fmt = lambda v, d=3: "-" if v is None else f"{v:.{d}f}"
methods = [("MDM†", "mdm"), ("C-Map", "cmap"), ("C&E-Map", "cemap"), ("C&E-Map*", "cemap_star"), ("ManiDext", "manidext")]
print()
print("synthetic benchmark, the paper's Tab. 2 (test split: unseen trajectories), flex CPU")
print(f"{'method':<14} {'steps':>6} {'Pen cm3 ↓':>10} {'V-Contact ↑':>12} {'V-MPVPE cm ↓':>13} {'PenRate ↓':>10} {'C AUC ↑':>8} {'prior AUC':>10}")
table = {}
datasets = sorted({k[0] for k in rows("manidext")})
for dataset in datasets:
    for label, m in [("ground truth", "manidext")] + methods:
        r, g = rows(m), rows(m + "-gt")
        which = "ground truth" if label == "ground truth" else "generated"
        a, b = r[(dataset, which)], g[(dataset, which)]
        if label != "ground truth":
            table[(dataset, label)] = (a["pen_cm3"], a["v_contact"], b["v_mpvpe_cm"])
        n = "-" if label == "ground truth" else steps(m)
        print(f"{label:<14} {n:>6} {fmt(a['pen_cm3']):>10} {fmt(a['v_contact']):>12} {fmt(b['v_mpvpe_cm']):>13} "
              f"{fmt(a['penetration_rate'], 4):>10} {fmt(a['contact_auc']):>8} {fmt(a['prior_auc']):>10}")
print("Pen, V-Contact, PenRate and C AUC: hands from stage 1's sampled maps; V-MPVPE: from the ground truth's maps.")
print("C AUC is stage 1's (the same run for every method); prior AUC: the train split's mean C per point.")
print()
budgets = {steps(m) for _, m in methods}
if len(budgets) > 1:
    print(f"WARNING: the stage-2 runs stopped at different steps {sorted(budgets)} (BUDGET_S cut some): unequal budgets")
print("the paper's ordering (each row better than the one before it; ManiDext best):")
for dataset, (k, (metric, lower)) in ((d, e) for d in datasets for e in enumerate((("Pen", True), ("V-Contact", False), ("V-MPVPE", True)))):
    # the paper has no V-MPVPE for MDM† (it takes no maps, so its -gt run is MDM† again)
    vals = [(label, table[(dataset, label)][k]) for label, _ in methods if not (metric == "V-MPVPE" and label == "MDM†")]
    metric = f"{dataset} {metric}" if len(datasets) > 1 else metric
    if any(v is None for _, v in vals):
        print(f"  {metric}: not measured")
        continue
    better = lambda x, y: x < y if lower else x > y
    best = min(vals, key=lambda p: p[1] if lower else -p[1])[0]
    broken = [f"{vals[i][0]} → {vals[i + 1][0]}" for i in range(len(vals) - 1) if not better(vals[i + 1][1], vals[i][1])]
    order = ", ".join(f"{l} {v:.3f}" for l, v in vals)
    print(f"  {metric}: best {best}; " + ("each step better" if not broken else "not better at " + ", ".join(broken)) + f"  ({order})")
PY
stamp "Tab. 2 done"
# stage 1 as a generative model: STAGE1_SAMPLES samples per test sequence, scored against the priors
out="$W/gen/stage1-k$STAGE1_SAMPLES"
"$BIN" sample --stage1 "$W/runs/stage1" --stage2 "$W/runs/manidext" --data "$W/prep" --split test \
    --steps "$SAMPLE_STEPS" --samples "$STAGE1_SAMPLES" --seed 0 --out "$out"
"$BIN" eval --generated "$out" --format json > "$out.json"
python3 - "$out.json" "$CONTACTS" <<'PY'
import json, sys
report, contacts = json.load(open(sys.argv[1])), sys.argv[2]
fmt = lambda v: "-" if v is None else f"{v:.3f}"
for s in report["stage1"]:
    print()
    print(f"stage 1's contact maps on the {contacts} set ({s['dataset']}): {s['sequences']} test sequences × {s['samples']} samples")
    print(f"{'predictor':<22} {'AUC all':>8} {'AUC cand':>9} {'IoU all':>8} {'IoU cand':>9}")
    p = s["predictors"]
    order = ["ground truth", "prior (dataset)", "prior (object)", "stage 1, per sample", "stage 1, mean of", "stage 1, best of"]
    for label, v in sorted(p.items(), key=lambda kv: next(i for i, o in enumerate(order) if kv[0].startswith(o))):
        print(f"{label:<22} {fmt(v['auc']):>8} {fmt(v['auc_candidates']):>9} {fmt(v['iou']):>8} {fmt(v['iou_candidates']):>9}")
    print(f"mode accuracy (a sample's grasp is its sequence's): {fmt(s['mode_accuracy'])}")
    prior, one = p["prior (object)"], p["stage 1, per sample"]
    mean = next(v for k, v in p.items() if k.startswith("stage 1, mean of"))
    if contacts == "motion" and None not in (prior["auc_candidates"], one["auc_candidates"], mean["auc_candidates"],
                                             prior["iou"], one["iou"]):
        checks = [
            (f"AUC of the mean of {s['samples']} on candidates ≥ the object prior's + 0.10",
             mean["auc_candidates"], prior["auc_candidates"] + 0.10, mean["auc_candidates"] >= prior["auc_candidates"] + 0.10),
            ("per-sample AUC on candidates > the object prior's", one["auc_candidates"], prior["auc_candidates"],
             one["auc_candidates"] > prior["auc_candidates"]),
            ("per-sample IoU ≥ 1.5 × the object prior's (its top n points)", one["iou"], 1.5 * prior["iou"],
             one["iou"] >= 1.5 * prior["iou"]),
        ]
        for text, got, need, ok in checks:
            print(f"  {'met' if ok else 'NOT met'}: {text} ({got:.3f} against {need:.3f})")
print()
print("modes per object (train footprints clustered greedily; counts per mode, the last: none)")
print(f"{'object':<16} {'train':<20} {'test truth':<20} {'sampled':<20} {'coverage':>8}")
for m in report["modes"]:
    j = lambda v: " ".join(map(str, v))
    print(f"{m['object']:<16} {j(m['train']):<20} {j(m['test']):<20} {j(m['sampled']):<20} {fmt(m['coverage']):>8}")
PY
stamp "done"
