"""Golden winding numbers for eval's inside test (issue 47), from libigl's exact
`igl.winding_number` (the solid-angle sum of Jacobson et al. 2013), an implementation
independent of ours.

    python scripts/winding_golden.py                 # the sample's meshes -> sample.json
    python scripts/winding_golden.py ARCTIC_ROOT     # also the real templates -> real.json

Both files go to train/tests/fixtures/winding/.

sample.json (the project's own meshes, so the points and values are stored whole):
  - the sample's ARCTIC box at articulation 0 and 0.9 rad and its ketchup bottle, one mesh per
    part, each face given to the part of its first vertex (as eval does);
  - the sample's GRAB cube and cylinder (PLY, read here by libigl's own reader);
  - the stand-in hand's template, open at the wrist and closed by a fan around the wrist
    loop's centroid (as eval closes MANO).
  Each case: lattice points over its box grown by 20 % per side, and points 1 mm off the
  surface along the vertex normals, with libigl's winding numbers.

real.json (real ARCTIC is research-licensed: nothing built from its geometry may be
committed, so for each of the 11 templates at 0 and 1.0 rad, per part, only what cannot
give the geometry back): the lattice's size (points computed from the posed object's own
box, the same rule in the test), the sum of the winding numbers, the count of points
inside (|w| >= 1/2) and the sha256 of the inside bits of the points decided (those with
| |w| - 1/2 | > 1e-6), in lattice order, as '0'/'1' characters.
"""

import hashlib
import json
import os
import sys

import igl
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.join(HERE, "..")
OUT = os.path.join(REPO, "train", "tests", "fixtures", "winding")
sys.path.insert(0, os.path.join(REPO, "data"))
from make_correspondence_reference import _Stub, _Unpickler  # noqa: E402
from numpy_mano import rodrigues  # noqa: E402

# the lattice rule, shared with train/tests/it/eval.rs (`lattice`)
GROW = 0.2
OFFSET = 0.3819660112501051  # 2 - golden ratio: lattice points off the meshes' round planes
DECIDED = 1e-6


def lattice(lower, upper, n):
    lower, upper = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
    size = upper - lower
    lo = lower - GROW * size
    span = size + 2.0 * GROW * size
    t = (np.arange(n, dtype=np.float64) + OFFSET) / n
    out = []
    for i in range(n):
        for j in range(n):
            for k in range(n):
                out.append([lo[0] + span[0] * t[i], lo[1] + span[1] * t[j], lo[2] + span[2] * t[k]])
    return np.array(out, dtype=np.float64)


def read_obj(path):
    v, f = [], []
    with open(path) as fh:
        for line in fh:
            s = line.split()
            if not s:
                continue
            if s[0] == "v":
                v.append([float(x) for x in s[1:4]])
            elif s[0] == "f":
                f.append([int(x.split("/")[0]) - 1 for x in s[1:4]])
    return np.array(v, dtype=np.float64), np.array(f, dtype=np.int64)


def arctic_parts(root, name, angle):
    """The template posed at `angle` (ARCTIC: the top part, parts.json 0, turned about -z
    through the origin; metres), and its faces split by the part of their first vertex
    (part 1 = top)."""
    d = os.path.join(root, "meta", "object_vtemplates", name)
    v, f = read_obj(os.path.join(d, "mesh.obj"))
    v = v / 1000.0
    with open(os.path.join(d, "parts.json")) as fh:
        top = np.array(json.load(fh)) == 0
    part = top.astype(np.int64)
    r = rodrigues(np.array([0.0, 0.0, -1.0]) * angle)
    posed = v.copy()
    posed[top] = v[top] @ r.T
    count = int(part.max()) + 1
    return posed, [f[part[f[:, 0]] == p] for p in range(count)]


def winding(v, f, q):
    return igl.winding_number(np.ascontiguousarray(v), np.ascontiguousarray(f), np.ascontiguousarray(q))


def near_points(v, f):
    """Points 1 mm outside and inside the surface along the vertex normals (every 13th vertex)."""
    n = igl.per_vertex_normals(v, f)
    used = np.unique(f.ravel())[::13]
    return np.concatenate([v[used] + 0.001 * n[used], v[used] - 0.001 * n[used]])


def closed_hand(v, f):
    """The wrist's boundary loops closed by a fan around each loop's centroid (eval's Closure)."""
    directed = {(int(a), int(b)) for t in f for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
    nxt = {a: b for (a, b) in directed if (b, a) not in directed}
    seen, loops = set(), []
    for start in sorted(nxt):
        if start in seen:
            continue
        ring, at = [start], nxt[start]
        seen.add(start)
        while at != start:
            seen.add(at)
            ring.append(at)
            at = nxt[at]
        loops.append(ring)
    verts, faces = list(v), [list(t) for t in f]
    for ring in loops:
        c = len(verts)
        verts.append(np.mean(v[ring], axis=0))
        for k in range(len(ring)):
            a, b = ring[k], ring[(k + 1) % len(ring)]
            faces.append([b, a, c])
    return np.array(verts, dtype=np.float64), np.array(faces, dtype=np.int64)


def plain(value):
    return np.asarray(value.x if isinstance(value, _Stub) else value)


def case(name, v, f, n=10):
    used = v[np.unique(f.ravel())]
    q = np.concatenate([lattice(used.min(axis=0), used.max(axis=0), n), near_points(v, f)])
    w = winding(v, f, q)
    print(f"{name}: {len(f)} faces, {len(q)} points, {int((np.abs(w) >= 0.5).sum())} inside")
    return {"name": name, "points": q.tolist(), "winding": w.tolist()}


def sample():
    cases = []
    root = os.path.join(REPO, "data", "sample", "arctic_data", "data")
    for obj, angle in [("box", 0.0), ("box", 0.9), ("ketchup", 0.0)]:
        posed, parts = arctic_parts(root, obj, angle)
        for p, f in enumerate(parts):
            c = case(f"arctic/{obj}@{angle}/part{p}", posed, f)
            c.update({"arctic": obj, "angle": angle, "part": p})
            cases.append(c)
    for obj in ["cubesmall", "cylindermedium"]:
        path = os.path.join(REPO, "data", "sample", "grab", "tools", "object_meshes", "contact_meshes", f"{obj}.ply")
        v, f = igl.read_triangle_mesh(path)
        c = case(f"grab/{obj}", np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64))
        c["ply"] = os.path.relpath(path, REPO)
        cases.append(c)
    with open(os.path.join(REPO, "data", "hand_model", "MANO_RIGHT.pkl"), "rb") as fh:
        model = _Unpickler(fh, encoding="latin1").load()
    v = plain(model["v_template"]).astype(np.float64)
    f = np.asarray(model["f"], dtype=np.int64)
    c = case("hand/right/open", v, f)
    c["hand"] = "open"
    cases.append(c)
    cv, cf = closed_hand(v, f)
    c = case("hand/right/closed", cv, cf)
    c["hand"] = "closed"
    cases.append(c)
    return {"source": "scripts/winding_golden.py, libigl " + getattr(igl, "__version__", "?"), "cases": cases}


REAL_OBJECTS = ["box", "capsulemachine", "espressomachine", "ketchup", "laptop", "microwave", "mixer", "notebook",
                "phone", "scissors", "waffleiron"]
REAL_N = 16


def real(root):
    out = []
    for obj in REAL_OBJECTS:
        for angle in [0.0, 1.0]:
            posed, parts = arctic_parts(root, obj, angle)
            q = lattice(posed.min(axis=0), posed.max(axis=0), REAL_N)
            for p, f in enumerate(parts):
                w = winding(posed, f, q)
                a = np.abs(w)
                decided = np.abs(a - 0.5) > DECIDED
                bits = "".join("1" if x else "0" for x in (a[decided] >= 0.5))
                out.append({
                    "object": obj, "angle": angle, "part": p, "faces": int(len(f)), "points": int(len(q)),
                    "decided": int(decided.sum()), "inside": int((a >= 0.5).sum()),
                    "winding_sum": round(float(w.sum()), 6),
                    "inside_sha256": hashlib.sha256(bits.encode()).hexdigest(),
                })
                print(f"real {obj}@{angle} part {p}: {len(f)} faces, {out[-1]['inside']} of {len(q)} inside")
    return {"source": "scripts/winding_golden.py, libigl " + getattr(igl, "__version__", "?"), "n": REAL_N,
            "templates": out}


def main():
    os.makedirs(OUT, exist_ok=True)
    with open(os.path.join(OUT, "sample.json"), "w") as fh:
        json.dump(sample(), fh)
        fh.write("\n")
    if len(sys.argv) > 1:
        with open(os.path.join(OUT, "real.json"), "w") as fh:
            json.dump(real(sys.argv[1]), fh, indent=1)
            fh.write("\n")


if __name__ == "__main__":
    main()
