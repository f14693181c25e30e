#!/usr/bin/env python3
"""Can the motion set be learnt at all? A trivial classifier on the prepped ψ.

    python3 scripts/synthetic/learnability.py PREP GRASPS_JSON [--min 0.95]

PREP is the prep output of a `data/make_synthetic.py --contacts motion` set, GRASPS_JSON the
`grab/grasps.json` the generator wrote beside it (each sequence's grasp). Per sequence it
sums the object-frame velocity v of ψ (the column `linear_velocity`, as stage 1 is fed it,
after prep's clipping and resampling) and keeps its horizontal (x, z) direction as a unit
vector; per object it takes the mean direction of each grasp over the train split (the
centroids) and gives each test sequence the grasp of the nearest centroid. It prints the
share recovered per object and in all, and exits 1 when the share is below --min (0.95),
so the benchmark stops before blaming a model for a set that cannot be learnt.
"""

import argparse
import glob
import json
import os
import sys

import numpy as np
import pyarrow.parquet as pq


def directions(prep):
    """sequence id -> unit (x, z) direction of Σ v over its frames."""
    sums = {}
    for path in sorted(glob.glob(os.path.join(prep, "frames", "**", "*.parquet"), recursive=True)):
        table = pq.read_table(path, columns=["sequence_id", "linear_velocity"])
        ids = table.column("sequence_id").to_pylist()
        v = np.array(table.column("linear_velocity").to_pylist(), dtype=float)
        for sid, row in zip(ids, v):
            sums[sid] = sums.get(sid, np.zeros(3)) + row
    out = {}
    for sid, total in sums.items():
        h = np.array([total[0], total[2]])
        out[sid] = h / max(np.linalg.norm(h), 1e-12)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("prep")
    ap.add_argument("grasps")
    ap.add_argument("--min", type=float, default=0.95)
    args = ap.parse_args()
    labels = json.load(open(args.grasps))
    seqs = pq.read_table(os.path.join(args.prep, "sequences.parquet"), columns=["sequence_id", "object", "split"])
    split = dict(zip(seqs.column("sequence_id").to_pylist(), seqs.column("split").to_pylist()))
    d = directions(args.prep)
    # prep's ids are dataset/subject/name; the generator's keys subject/name
    rows = []
    for sid, s in split.items():
        key = sid.split("/", 1)[1]
        if key not in labels:
            sys.exit(f"learnability: {sid} is not in {args.grasps}")
        if labels[key]["contacts"] != "motion":
            sys.exit(f"learnability: {args.grasps} is a --contacts {labels[key]['contacts']} set; the check is for motion")
        rows.append((labels[key]["object"], labels[key]["grasp"], s, d[sid]))
    centroids = {}
    for obj, g, s, x in rows:
        if s == "train":
            centroids.setdefault(obj, {}).setdefault(g, []).append(x)
    centroids = {o: {g: np.mean(xs, axis=0) for g, xs in gs.items()} for o, gs in centroids.items()}
    per = {}
    for obj, g, s, x in rows:
        if s != "test":
            continue
        if obj not in centroids:
            sys.exit(f"learnability: no train sequence of {obj}")
        guess = min(centroids[obj], key=lambda c: np.linalg.norm(centroids[obj][c] - x))
        hit, n = per.get(obj, (0, 0))
        per[obj] = (hit + int(guess == g), n + 1)
    total = sum(h for h, _ in per.values()), sum(n for _, n in per.values())
    for obj, (h, n) in sorted(per.items()):
        print(f"learnability: {obj:<16} {h}/{n} test sequences' grasps recovered by the nearest centroid of Σ v")
    share = total[0] / max(total[1], 1)
    print(f"learnability: {total[0]}/{total[1]} = {share:.3f} (needed: {args.min})")
    sys.exit(0 if share >= args.min and total[1] > 0 else 1)


if __name__ == "__main__":
    main()
