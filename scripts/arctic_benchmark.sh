#!/usr/bin/env bash
# The paper's Tab. 2 on real ARCTIC (issue 38): real raw sequences as ARCTIC released them,
# posed with the real MANO, test subject s09 (the paper's s10 is withheld by ARCTIC; the one
# key `test_subjects` of data/configs/arctic_real.toml).
#
#   scripts/arctic_benchmark.sh ARCTIC_ROOT MANO_DIR
#
# ARCTIC_ROOT holds raw_seqs/ and meta/ (read where it is, never copied); MANO_DIR
# MANO_RIGHT.pkl and MANO_LEFT.pkl. The script
#   1. preps all of it (data/configs/arctic_real.toml; --resume: a second run keeps it);
#   2. trains a stage 1 and, from it, the five stage-2 rows of Tab. 2 at equal step budgets —
#      MDM† (ψ only), C-Map (ψ + C), C&E-Map (ψ + C + E_map), C&E-Map* (the same with the
#      attraction and consistency losses), ManiDext (with the residual) — the configs
#      scripts/arctic/*.toml, scaled-down copies of data/configs/stage2_*.toml, on the CPU;
#   3. samples the test split in the paper's protocol, clips of CLIP (120) frames every
#      CLIP_STRIDE (60) (a sequence's last frames past its last whole clip are not scored),
#      of which CLIPS (24) spread evenly over the test subject's clips in order (`sample
#      --clip --clip-stride --clips`; 0: all of them), with each method (one sample per clip:
#      sample 0 of every method comes from the same stage-1 maps, as the paper evaluates
#      "using the same contact information generated in the first stage"), and once more
#      from the ground truth's maps for V-MPVPE (not MDM†, which takes no maps); then
#      STAGE1_SAMPLES (4) samples per clip score stage 1's maps as a generative model's;
#   4. evaluates, and prints Tab. 2 (Pen, V-Contact, V-MPVPE, penetration rate) with a
#      ground-truth row, the paper's ARCTIC figures, and for each metric whether each
#      step from row to row goes the way the paper's does, and stage 1's contact maps
#      against the dataset's and the object's prior;
#   5. plots each run's loss curves ($W/plots/<run>.png) and writes one generated test clip
#      beside its ground truth as MCAP and PNG ($W/view/).
#
# Sizes (recorded in scripts/arctic/*.toml and the README): batch 8, window 32, latent 64,
# 2 layers, 4 heads; stage 1 STEPS1 (5000), each stage 2 STEPS2 (400), SAMPLE_STEPS (20)
# respaced steps; about 55 minutes alone on the 2-core x86-64 machine (README, "Real ARCTIC").
#
# Environment: W (the work folder, default target/arctic_bench), PREP (an existing prep of the
# same data and config to use instead of $W/prep), EMBEDDING (a hand_embedding.parquet made
# with this MANO, to skip its computation), STEPS1, STEPS2, CLIP, CLIP_STRIDE, CLIPS,
# SAMPLE_STEPS, STAGE1_SAMPLES, KEEP_RUNS (1: keep the runs already trained to their steps in
# $W/runs and sample and evaluate again, e.g. with more CLIPS), BUDGET_S (a hard stop per training run: Ctrl-C, so the run
# writes its checkpoint and sampling uses it; default 1500), UP (the still's up axis, -y:
# ARCTIC's world has y down), PYTHON (an interpreter with pyarrow and matplotlib; default: the
# synthetic benchmark's venv target/synth-venv), BIN (a manidext binary; default: cargo build
# --release).
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -eq 2 ] || { echo "usage: $0 ARCTIC_ROOT MANO_DIR" >&2; exit 2; }
root=$(realpath "$1"); mano=$(realpath "$2")
[ -d "$root/raw_seqs" ] || { echo "$root has no raw_seqs/ (give ARCTIC's data folder)" >&2; exit 2; }
[ -f "$mano/MANO_RIGHT.pkl" ] || { echo "$mano has no MANO_RIGHT.pkl (give the MANO models' folder)" >&2; exit 2; }
W=${W:-target/arctic_bench}
STEPS1=${STEPS1:-5000}
STEPS2=${STEPS2:-400}
CLIP=${CLIP:-120}
CLIP_STRIDE=${CLIP_STRIDE:-60}
CLIPS=${CLIPS:-24}
SAMPLE_STEPS=${SAMPLE_STEPS:-20}
STAGE1_SAMPLES=${STAGE1_SAMPLES:-4}
BUDGET_S=${BUDGET_S:-1500}
UP=${UP:--y}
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
mkdir -p "$W"
if [ -n "${PREP:-}" ]; then
    prep=$PREP
else
    prep=$W/prep
    embedding=()
    [ -n "${EMBEDDING:-}" ] && embedding=(--embedding "$EMBEDDING")
    "$BIN" prep --config data/configs/arctic_real.toml --input "$root" --hand-model "$mano" --out "$prep" --resume \
        ${embedding[@]+"${embedding[@]}"}
fi
stamp "prepped into $prep"
"$BIN" stats --data "$prep" > "$W/stats.txt" && stamp "stats in $W/stats.txt"
train() { # stage config run steps
    local code=0
    if [ "${KEEP_RUNS:-0}" = 1 ] && [ -d "$W/runs/$3/checkpoints/step-$(printf %07d "$4")" ]; then
        stamp "kept $3 (KEEP_RUNS=1: trained to step $4 before)"
        return
    fi
    timeout -s INT "$BUDGET_S" "$BIN" train "$1" --config "scripts/arctic/$2.toml" --run "$W/runs/$3" --steps "$4" \
        --data "$prep" || code=$?
    [ "$code" = 0 ] || [ "$code" = 130 ] || [ "$code" = 124 ] || exit "$code"
    stamp "trained $3"
}
[ "${KEEP_RUNS:-0}" = 1 ] || rm -rf "$W/runs"
rm -rf "$W/gen" "$W/plots" "$W/view"
train stage1 stage1 stage1 "$STEPS1"
METHODS="mdm cmap cemap cemap_star manidext"
for m in $METHODS; do
    train stage2 "stage2_$m" "$m" "$STEPS2"
done
"$PYTHON" scripts/synthetic/plot_losses.py "$W/runs" "$W/plots"
stamp "loss curves in $W/plots"
clips=(--split test --clip "$CLIP" --clip-stride "$CLIP_STRIDE" --clips "$CLIPS")
mkdir -p "$W/gen"
sample() { # out stage2 samples [--gt-contact]
    "$BIN" sample --stage1 "$W/runs/stage1" --stage2 "$W/runs/$2" --data "$prep" "${clips[@]}" \
        --steps "$SAMPLE_STEPS" --samples "$3" --seed 0 ${4:-} --out "$1" 2>&1 | tee "$1.log"
    "$BIN" eval --generated "$1" --format json > "$1.json"
    stamp "sampled and evaluated $1"
}
for m in $METHODS; do
    sample "$W/gen/$m" "$m" 1
    [ "$m" = mdm ] || sample "$W/gen/$m-gt" "$m" 1 --gt-contact
done
# stage 1 as a generative model: STAGE1_SAMPLES samples per clip (sample 0 is the one above)
sample "$W/gen/stage1-k$STAGE1_SAMPLES" manidext "$STAGE1_SAMPLES"
"$PYTHON" scripts/arctic/table2.py "$W/gen" "$W/runs" "stage1-k$STAGE1_SAMPLES"
stamp "Tab. 2 done"
# one generated test clip beside its ground truth: the clip where ManiDext's sample 0 is in
# contact most (eval's per-sequence V-Contact), as MCAP and a still
id=$("$PYTHON" - "$W/gen/manidext/eval.parquet" <<'PY'
import sys
import pyarrow.parquet as pq
t = pq.read_table(sys.argv[1]).to_pylist()
rows = [r for r in t if r["method"] == "generated" and r["sample"] == 0]
best = max(rows, key=lambda r: (r["v_contact"] if r["v_contact"] is not None else -1.0, r["sequence_id"]))
print(best["sequence_id"])
PY
)
mkdir -p "$W/view"
"$BIN" view --generated "$W/gen/manidext" --sequence "$id" --out "$W/view/manidext.mcap" --png "$W/view/generated.png" \
    --up="$UP" 2>&1 | tee "$W/view/view.log"
# the ground truth's still at the same frame of the same clip (the data's sequence, the clip's frames)
frame=$(sed -n 's/.*frame \([0-9]*\) drawn.*/\1/p' "$W/view/view.log")
first=${id##*@}
frames=$("$PYTHON" -c "import json, sys; print(next(s['frames'] for s in json.load(open(sys.argv[1]))['sequences'] if s['id'] == sys.argv[2]))" \
    "$W/gen/manidext/generated.json" "$id")
"$BIN" view --data "$prep" --sequence "${id%@*}" --frames "$first..$((first + frames))" --png "$W/view/truth.png" \
    --frame "$((first + frame))" --up="$UP"
"$PYTHON" - "$W/view" "$id" "$frame" <<'PY'
import sys
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
out, clip, frame = sys.argv[1:4]
fig, axes = plt.subplots(1, 2, figsize=(16, 6.4), dpi=100)
for ax, (name, title) in zip(axes, [("truth", "ground truth (ARCTIC)"), ("generated", "ManiDext, sample 0")]):
    ax.imshow(plt.imread(f"{out}/{name}.png"))
    ax.set_title(title)
    ax.axis("off")
fig.suptitle(f"{clip}, clip frame {frame}")
fig.tight_layout()
fig.savefig(f"{out}/manidext.png")
PY
stamp "$id beside its ground truth: $W/view/manidext.mcap, $W/view/manidext.png (frame $frame)"
stamp "done"
