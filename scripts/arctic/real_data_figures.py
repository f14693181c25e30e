"""What real ARCTIC says about the defaults (issue 38, item 3): figures from a prep output of
data/configs/arctic_real.toml, read with pyarrow only (no manidext code), one row group at a
time.

    python scripts/arctic/real_data_figures.py PREP

Prints, per hand: the share of frames in contact at thresholds of 2, 5, 10 and 20 mm (the
default is 5 mm), the minimum distance's quantiles, how often contact flickers (runs of
in-contact frames of 1-2 frames, the threshold meeting jitter), the contact area (object
points with C > 0.5 of 512 per frame, and the distance that C > 0.5 stands for at the
config's sigma_c); the clipping (frames kept of the raw frames, frames cut before the first
contact); the objects' size against the BPS radius; the object's speed and its jitter (the
share of the speed's frame-to-frame change in the speed).
"""
import json
import math
import sys
from collections import defaultdict

import numpy as np
import pyarrow.parquet as pq

prep = sys.argv[1]
manifest = json.load(open(f"{prep}/manifest.json"))
config = manifest["config"]
sigma = config["contact_sigma"]
threshold = config["contact_threshold"]
seqs = pq.read_table(f"{prep}/sequences.parquet").to_pylist()
by_id = {s["sequence_id"]: s for s in seqs}
thresholds = [0.002, 0.005, 0.010, 0.020]
inside = {h: np.zeros(len(thresholds)) for h in (0, 1)}
present = {0: 0, 1: 0}
mins = {0: [], 1: []}
area = {0: [], 1: []}
speeds, jerks = [], []
runs = {0: defaultdict(list), 1: defaultdict(list)}
last = {}
shards = sorted({s["shard"] for s in seqs})
for shard in shards:
    f = pq.ParquetFile(f"{prep}/{shard}")
    for g in range(f.metadata.num_row_groups):
        t = f.read_row_group(g, columns=["sequence_id", "frame", "min_distance", "hand_present", "contact",
                                          "linear_velocity"])
        ids = t.column("sequence_id").to_pylist()
        md = np.asarray(t.column("min_distance").combine_chunks().flatten()).reshape(-1, 2)
        hp = np.asarray(t.column("hand_present").combine_chunks().flatten()).reshape(-1, 2)
        c = np.asarray(t.column("contact").combine_chunks().flatten()).reshape(-1, 2, 512)
        v = np.asarray(t.column("linear_velocity").combine_chunks().flatten()).reshape(-1, 3)
        for h in (0, 1):
            p = hp[:, h]
            present[h] += int(p.sum())
            d = md[p, h]
            mins[h].append(d)
            inside[h] += np.array([(d < x).sum() for x in thresholds])
            a = (c[p, h] > 0.5).sum(axis=1)
            area[h].append(a[d < threshold])
        speed = np.linalg.norm(v, axis=1)
        ids_arr = np.array(ids)
        for sid in dict.fromkeys(ids):
            rows = ids_arr == sid
            s = speed[rows][1:]
            speeds.append(s)
            jerks.append(np.abs(np.diff(s)))
            for h in (0, 1):
                x = (md[rows, h] < threshold) & hp[rows, h]
                # runs of in-contact frames
                edges = np.diff(np.concatenate([[0], x.astype(int), [0]]))
                starts, ends = np.where(edges == 1)[0], np.where(edges == -1)[0]
                runs[h][sid].extend((ends - starts).tolist())
print(f"{prep}: {len(seqs)} sequences, {sum(s['frames'] for s in seqs)} frames kept of "
      f"{sum(s['raw_frames'] for s in seqs)} raw; contact threshold {threshold * 1000:.0f} mm, sigma_c {sigma * 1000:.0f} mm")
print()
print("share of present frames in contact, per hand, at thresholds (mm):", [x * 1000 for x in thresholds])
for h, name in ((0, "left"), (1, "right")):
    share = inside[h] / max(present[h], 1)
    d = np.concatenate(mins[h])
    q = np.quantile(d, [0.1, 0.25, 0.5, 0.75, 0.9, 0.99]) * 1000
    print(f"  {name:<5} " + "  ".join(f"{x * 1000:>4.0f} mm {s:.3f}" for x, s in zip(thresholds, share))
          + f";  min distance p10/25/50/75/90/99 (mm): " + " ".join(f"{x:.1f}" for x in q))
print()
print(f"contact runs (in-contact frames in a row at {threshold * 1000:.0f} mm), per hand:")
for h, name in ((0, "left"), (1, "right")):
    lengths = np.array([x for r in runs[h].values() for x in r])
    per_seq = np.array([len(r) for r in runs[h].values()])
    short = (lengths <= 2).sum()
    print(f"  {name:<5} {len(lengths)} runs, {np.median(per_seq):.0f} per sequence (median), max {per_seq.max()}; "
          f"{short} ({short / max(len(lengths), 1):.1%}) of 1-2 frames, holding {lengths[lengths <= 2].sum()} of "
          f"{lengths.sum()} in-contact frames; median run {np.median(lengths):.0f} frames")
print()
radius = math.sqrt(-2 * sigma * sigma * math.log(0.5))
print(f"contact area: object points with C > 0.5 (closer than {radius * 1000:.1f} mm at sigma_c {sigma * 1000:.0f} mm) "
      "of 512, frames in contact:")
for h, name in ((0, "left"), (1, "right")):
    a = np.concatenate(area[h])
    print(f"  {name:<5} p10/50/90 {np.quantile(a, 0.1):.0f} / {np.median(a):.0f} / {np.quantile(a, 0.9):.0f}; "
          f"zero in {(a == 0).mean():.1%}")
print()
cut = np.array([s["clip_start"] for s in seqs])
kept = np.array([s["frames"] / s["raw_frames"] for s in seqs])
after = np.array([s["raw_frames"] - s["clip_end"] for s in seqs])
fps = seqs[0]["fps"]
print(f"clipping (margin {config['clip_margin']}): frames kept per sequence p10/50/90 {np.quantile(kept, 0.1):.2f} / "
      f"{np.median(kept):.2f} / {np.quantile(kept, 0.9):.2f}; cut before the first contact p50/90/max "
      f"{np.median(cut) / fps:.1f} / {np.quantile(cut, 0.9) / fps:.1f} / {cut.max() / fps:.1f} s, after the last "
      f"{np.median(after) / fps:.1f} / {np.quantile(after, 0.9) / fps:.1f} / {after.max() / fps:.1f} s")
print()
objects = pq.read_table(f"{prep}/objects.parquet").to_pylist()
bps = next(d["bps_radius"] for d in config["dataset"] if d["name"] == "arctic")
print(f"object size against the BPS radius ({bps} m): half the bounding box's diagonal, m")
for o in sorted(objects, key=lambda o: o["object_id"]):
    v = np.asarray(o["vertices"], dtype=np.float64).reshape(-1, 3)
    half = np.linalg.norm(v.max(0) - v.min(0)) / 2
    print(f"  {o['object_id']:<16} {half:.3f}{'  (beyond the BPS radius)' if half > bps else ''}; {len(v)} vertices")
print()
s, j = np.concatenate(speeds), np.concatenate(jerks)
print(f"object speed (m/s at {fps:.0f} fps): p50 {np.median(s) * fps:.3f}, p90 {np.quantile(s, 0.9) * fps:.3f}, "
      f"max {s.max() * fps:.2f}; frame-to-frame change of the speed p50 {np.median(j) * fps:.4f} m/s "
      f"({np.median(j) / max(np.median(s), 1e-12):.1%} of the median speed)")
