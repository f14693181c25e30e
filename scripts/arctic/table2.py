"""Tab. 2 on real ARCTIC from scripts/arctic_benchmark.sh's outputs: `manidext eval --format
json` of each method's samples (GEN/<method>.json), of its samples from the ground truth's
maps (GEN/<method>-gt.json, V-MPVPE; none for MDM†, which takes no maps) and of stage 1
drawn K times per clip (GEN/<stage1>.json); the run folders for the steps trained.

    python scripts/arctic/table2.py GEN RUNS STAGE1

Prints the table with a ground-truth row and the paper's ARCTIC figures, then for each metric
whether every step from one row to the next goes the way the paper's does (the paper's Pen
rises from MDM† to C-Map, then falls), then stage 1's contact maps against the priors.
"""
import glob
import json
import os
import re
import sys

gen, runs, stage1 = sys.argv[1:4]
methods = [("MDM†", "mdm"), ("C-Map", "cmap"), ("C&E-Map", "cemap"), ("C&E-Map*", "cemap_star"), ("ManiDext", "manidext")]
# the paper's Tab. 2, ARCTIC: Pen (cm³), V-Contact, V-MPVPE (cm)
paper = {"MDM†": (5.74, 0.826, None), "C-Map": (6.54, 0.937, 3.91), "C&E-Map": (5.84, 0.948, 3.39),
         "C&E-Map*": (5.38, 0.952, 3.27), "ManiDext": (4.65, 0.965, 2.98)}
metrics = (("Pen", True), ("V-Contact", False), ("V-MPVPE", True))


def report(name):
    return json.load(open(f"{gen}/{name}.json"))


def row(name, which):
    path = f"{gen}/{name}.json"
    if not os.path.exists(path):
        return None
    return next(r for r in report(name)["summary"] if r["dataset"] == "arctic" and r["method"] == which)


def steps(name):
    done = [p for p in glob.glob(f"{runs}/{name}/checkpoints/step-*") if re.fullmatch(r"step-\d+", os.path.basename(p))]
    return max((int(os.path.basename(p)[5:]) for p in done), default=0)


fmt = lambda v, d=3: "-" if v is None else f"{v:.{d}f}"
manifest = json.load(open(f"{gen}/manidext/generated.json"))
n, frames = len(manifest["sequences"]), sum(s["frames"] for s in manifest["sequences"])
taken = ""
log = f"{gen}/manidext.log"
if os.path.exists(log):
    m = re.search(r"sample: (\d+) of (\d+) clips of (\d+) frames, stride (\d+)", open(log).read())
    if m:
        taken = f" ({m[1]} of its {m[2]} clips of {m[3]} frames, stride {m[4]}, spread evenly)"
print()
print(f"real ARCTIC, the paper's Tab. 2: {n} test clips, {frames} frames, of s09{taken}; flex CPU")
head = f"{'method':<14} {'steps':>6} {'Pen cm3 ↓':>10} {'V-Contact ↑':>12} {'V-MPVPE cm ↓':>13} {'PenRate ↓':>10} {'C AUC ↑':>8}"
print(head + f"   {'paper: Pen':>10} {'V-Contact':>9} {'V-MPVPE':>8}")
table = {}
truth = row("manidext", "ground truth")
print(f"{'ground truth':<14} {'-':>6} {fmt(truth['pen_cm3']):>10} {fmt(truth['v_contact']):>12} {'-':>13} "
      f"{fmt(truth['penetration_rate'], 4):>10} {fmt(truth['contact_auc']):>8}")
for label, m in methods:
    a, b = row(m, "generated"), None if m == "mdm" else row(m + "-gt", "generated")
    mpvpe = None if b is None else b["v_mpvpe_cm"]
    table[label] = (a["pen_cm3"], a["v_contact"], mpvpe)
    p = paper[label]
    print(f"{label:<14} {steps(m):>6} {fmt(a['pen_cm3']):>10} {fmt(a['v_contact']):>12} {fmt(mpvpe):>13} "
          f"{fmt(a['penetration_rate'], 4):>10} {fmt(a['contact_auc']):>8}   {p[0]:>10.2f} {p[1]:>9.3f} {fmt(p[2], 2):>8}")
print("Pen, V-Contact, PenRate: one sample per clip from stage 1's sampled maps (the same maps for every method);")
print("V-MPVPE: from the ground truth's maps (MDM† takes none). C AUC: stage 1's, the same run for every row.")
budgets = {steps(m) for _, m in methods}
if len(budgets) > 1:
    print(f"WARNING: the stage-2 runs stopped at different steps {sorted(budgets)} (BUDGET_S cut some): unequal budgets")
print()
print("the paper's ordering, step by step (each step from one row to the next the way the paper's goes):")
for k, (metric, lower) in enumerate(metrics):
    vals = [(label, table[label][k], paper[label][k]) for label, _ in methods if paper[label][k] is not None]
    if any(v is None for _, v, _ in vals):
        print(f"  {metric}: not measured")
        continue
    agree, differ = [], []
    for (l0, v0, p0), (l1, v1, p1) in zip(vals, vals[1:]):
        (agree if (v1 < v0) == (p1 < p0) and v1 != v0 else differ).append(f"{l0} → {l1}")
    best = min(vals, key=lambda t: t[1] if lower else -t[1])[0]
    order = ", ".join(f"{l} {v:.3f}" for l, v, _ in vals)
    verdict = "holds" if not differ else f"{len(agree)} of {len(agree) + len(differ)} steps as the paper's; not at " + ", ".join(differ)
    print(f"  {metric}: best {best}{' (as the paper)' if best == 'ManiDext' else ' (the paper: ManiDext)'}; {verdict}  ({order})")
for s in report(stage1)["stage1"]:
    print()
    print(f"stage 1's contact maps ({s['dataset']}): {s['sequences']} test clips × {s['samples']} samples")
    print(f"{'predictor':<22} {'AUC all':>8} {'AUC cand':>9} {'IoU all':>8} {'IoU cand':>9}")
    p = s["predictors"]
    order = ["ground truth", "prior (dataset)", "prior (object)", "stage 1, per sample", "stage 1, mean of", "stage 1, best of"]
    for label, v in sorted(p.items(), key=lambda kv: next(i for i, o in enumerate(order) if kv[0].startswith(o))):
        print(f"{label:<22} {fmt(v['auc']):>8} {fmt(v['auc_candidates']):>9} {fmt(v['iou']):>8} {fmt(v['iou_candidates']):>9}")
    prior, one = p["prior (object)"], p["stage 1, per sample"]
    mean = next((v for k, v in p.items() if k.startswith("stage 1, mean of")), None)
    for what, v in (("per-sample", one), ("mean-of-samples", mean)):
        if v is not None and None not in (prior["auc"], v["auc"]):
            word = "above" if v["auc"] > prior["auc"] else "not above"
            print(f"  stage 1's {what} AUC {v['auc']:.3f} is {word} the object prior's {prior['auc']:.3f}")
    if None not in (prior["iou"], one["iou"]):
        print(f"  stage 1's per-sample IoU {one['iou']:.3f}, the object prior's {prior['iou']:.3f} "
              f"({one['iou'] / max(prior['iou'], 1e-12):.2f}×)")
