#!/usr/bin/env bash
# Which left-hand convention real ARCTIC was fitted with (issue 38, item 3): the published
# MANO_LEFT.pkl's shapedirs are nearly the right hand's (FORMATS.md); the usual fix negates
# their x component (config key left_shapedirs_fix). Preps the same real sequences twice,
# without and with the fix, through scripts/arctic_real_check.sh (which also verifies each
# output), and compares how the left hand meets the object in each (the right hand, which
# the fix does not touch, is the control): the share of frames within 5 mm, the in-contact
# distance's quantiles, and the ground truth's Pen and penetration rate (verify).
#
#   scripts/arctic/left_hand_check.sh ARCTIC_ROOT MANO_DIR [sNN/<sequence> ...]
#
# Environment: WORK (target/arctic_left), PYTHON (with numpy and pyarrow; default
# target/synth-venv), EMBEDDING and BIN as scripts/arctic_real_check.sh takes them.
set -euo pipefail
cd "$(dirname "$0")/../.."
[ $# -ge 2 ] || { echo "usage: $0 ARCTIC_ROOT MANO_DIR [sNN/<sequence> ...]" >&2; exit 2; }
root=$1; mano=$2; shift 2
[ $# -gt 0 ] || set -- s01/box_grab_01 s02/microwave_use_01_retake s04/ketchup_use_02 s05/mixer_use_01 \
    s07/espressomachine_use_01 s09/laptop_use_01
WORK=${WORK:-target/arctic_left}
PYTHON=${PYTHON:-target/synth-venv/bin/python}
mkdir -p "$WORK"
for fix in false true; do
    config=$WORK/arctic_fix_$fix.toml
    sed -e "s/^left_shapedirs_fix = false/left_shapedirs_fix = $fix/" -e "s/^steps = 10000/steps = 150/" \
        data/configs/arctic_real.toml > "$config"
    grep -q "^left_shapedirs_fix = $fix" "$config"
    WORK=$WORK/fix_$fix CONFIG=$config scripts/arctic_real_check.sh "$root" "$mano" "$@" > "$WORK/fix_$fix.log" 2>&1 \
        || { tail -20 "$WORK/fix_$fix.log"; exit 1; }
done
"$PYTHON" - "$WORK" <<'PY'
import glob, json, sys
import numpy as np
import pyarrow.parquet as pq
work = sys.argv[1]
print(f"{'left_shapedirs_fix':<19} {'hand':<6} {'< 5 mm':>7} {'in-contact distance p25/50/75 (mm)':>36} {'GT Pen cm3':>11} {'PenRate':>8}")
for fix in ("false", "true"):
    prep = f"{work}/fix_{fix}/prep"
    md, hp = [], []
    for f in glob.glob(f"{prep}/frames/**/*.parquet", recursive=True):
        t = pq.read_table(f, columns=["min_distance", "hand_present"])
        md.append(np.asarray(t.column("min_distance").combine_chunks().flatten()).reshape(-1, 2))
        hp.append(np.asarray(t.column("hand_present").combine_chunks().flatten()).reshape(-1, 2))
    md, hp = np.concatenate(md), np.concatenate(hp)
    truth = json.load(open(f"{work}/fix_{fix}/verify.json"))["ground_truth"][0]
    for h, name in ((0, "left"), (1, "right")):
        d = md[hp[:, h], h]
        near = d[d < 0.005]
        q = np.quantile(near, [0.25, 0.5, 0.75]) * 1000
        print(f"{fix:<19} {name:<6} {(d < 0.005).mean():>7.3f} {' / '.join(f'{x:.2f}' for x in q):>36} "
              f"{truth['pen_cm3']:>11.3f} {truth['penetration_rate']:>8.4f}")
print("GT Pen and PenRate: both hands together (verify's ground-truth row).")
PY
