"""A stand-in for the MANO hand model: MANO's structure, not MANO's data.

778 vertices, 16 joints in MANO's tree and order (wrist; index, middle, pinky, ring, thumb
chains of three), one connected, consistently oriented surface that is closed except for
the wrist opening, skinning weights that bend fingers at their joints, a PCA pose basis
with orthonormal rows, a mean pose, 10 shape directions and 135 pose correctives.

Geometry of the right hand in its rest frame (metres): the wrist ring is centred at the
origin, the fingers point along +y, the palm side faces -z, the thumb is on the -x side.
The left hand is the mirror image (x negated, faces flipped to keep outward normals).

The surface is built from rings: a palm tube whose top ring splits into the four finger
tubes (web triangles between fingers), a thumb tube leaving through a hole in the palm's
side, and a fan cap at each fingertip. Fingertip vertices sit at smplx's default fingertip
ids (744 thumb, 320 index, 443 middle, 554 ring, 671 pinky) so that tools using those ids
find the tips here too.
"""

import numpy as np
import scipy.sparse

NV = 778
PARENTS = [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]
# MANO joint chains: index 1-3, middle 4-6, pinky 7-9, ring 10-12, thumb 13-15
CHAIN = {"index": 1, "middle": 4, "pinky": 7, "ring": 10, "thumb": 13}
TIP_IDS = {"thumb": 744, "index": 320, "middle": 443, "ring": 554, "pinky": 671}
FLEX_RIGHT = np.array([-1.0, 0.0, 0.0])  # rotation axis that curls the four fingers to the palm

M = 5  # vertices per half finger ring (finger rings have 2M)
PALM_TOP = 0.085
PALM_RINGS = [0.0, 0.02, 0.04, 0.055, 0.07, PALM_TOP]
# finger order along +x for the right hand (thumb on -x)
FINGERS = [  # name, centre x, length, radius
    ("index", -0.027, 0.072, 0.0085),
    ("middle", -0.009, 0.080, 0.0088),
    ("ring", 0.009, 0.074, 0.0083),
    ("pinky", 0.027, 0.060, 0.0075),
]
THUMB_LENGTH, THUMB_RADIUS = 0.060, 0.0095
PHALANX = (0.45, 0.30, 0.25)  # proximal, middle, distal share of a finger
FINGER_T = [0.0, 0.12, 0.3, 0.45, 0.58, 0.75, 0.86, 0.94, 0.985]  # ring positions along a finger


def palm_half_width(y):
    return 0.030 + 0.012 * min(y / PALM_TOP, 1.0)


def palm_half_thickness(y):
    return 0.011 + 0.003 * min(y / PALM_TOP, 1.0)


def palm_ring(y):
    """2*4M points: front row (z<0) left to right, then back row right to left."""
    a, b = palm_half_width(y), palm_half_thickness(y)
    n = 4 * M
    xs = np.linspace(-a, a, n)
    front = [(x, y, -b * (1 - (x / (a * 1.04)) ** 4) ** 0.25) for x in xs]
    back = [(x, y, b * (1 - (x / (a * 1.04)) ** 4) ** 0.25) for x in xs[::-1]]
    return front + back


class Builder:
    def __init__(self):
        self.v = []
        self.f = []

    def add(self, p):
        self.v.append(np.asarray(p, dtype=np.float64))
        return len(self.v) - 1

    def tube(self, ring_a, ring_b):
        n = len(ring_a)
        for p in range(n):
            q = (p + 1) % n
            self.f.append([ring_a[p], ring_b[p], ring_b[q]])
            self.f.append([ring_a[p], ring_b[q], ring_a[q]])


def frame(axis):
    axis = axis / np.linalg.norm(axis)
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(helper, axis)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    return axis, e1, e2


def extrude(b, base_ids, start, axis, length, radius, ts, taper=0.75):
    """Rings along `axis` from `start`, vertices at the base ring's angles; returns ring ids."""
    axis, e1, e2 = frame(axis)
    base = np.array([b.v[i] for i in base_ids])
    rel = base - start
    angles = np.arctan2(rel @ e2, rel @ e1)
    rings = [list(base_ids)]
    for t in ts[1:]:
        r = radius * (1 - (1 - taper) * t)
        centre = start + axis * (length * t)
        ring = [b.add(centre + r * (np.cos(a) * e1 + np.sin(a) * e2)) for a in angles]
        b.tube(rings[-1], ring)
        rings.append(ring)
    tip = b.add(start + axis * length)
    last = rings[-1]
    for p in range(len(last)):
        b.f.append([last[p], tip, last[(p + 1) % len(last)]])
    return rings, tip


def orient_consistently(faces):
    """BFS over faces so that every shared edge is used once in each direction."""
    faces = [list(f) for f in faces]
    edge_faces = {}
    for i, f in enumerate(faces):
        for k in range(3):
            e = tuple(sorted((f[k], f[(k + 1) % 3])))
            edge_faces.setdefault(e, []).append(i)
    assert all(len(v) <= 2 for v in edge_faces.values()), "non-manifold edge"
    seen = [False] * len(faces)
    seen[0] = True
    queue = [0]
    while queue:
        i = queue.pop()
        f = faces[i]
        for k in range(3):
            a, c = f[k], f[(k + 1) % 3]
            for j in edge_faces[tuple(sorted((a, c)))]:
                if j == i or seen[j]:
                    continue
                g = faces[j]
                # neighbour must traverse the edge c -> a
                if any(g[m] == a and g[(m + 1) % 3] == c for m in range(3)):
                    faces[j] = [g[0], g[2], g[1]]
                seen[j] = True
                queue.append(j)
    assert all(seen), "surface is not connected"
    return faces


def signed_volume(v, faces, boundary_loop):
    """Volume with the wrist hole closed by a fan to its centroid."""
    faces = list(faces)
    centre = v[boundary_loop].mean(axis=0)
    vv = np.vstack([v, centre])
    c = len(v)
    # close the hole following the boundary's direction
    for k in range(len(boundary_loop)):
        faces.append([boundary_loop[(k + 1) % len(boundary_loop)], boundary_loop[k], c])
    tri = vv[np.array(faces)]
    return np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0


def boundary_loops(faces):
    directed = set()
    for f in faces:
        for k in range(3):
            directed.add((f[k], f[(k + 1) % 3]))
    boundary = [(a, c) for (a, c) in directed if (c, a) not in directed]
    nxt = dict(boundary)
    loops, used = [], set()
    for a, _ in boundary:
        if a in used:
            continue
        loop = [a]
        used.add(a)
        while nxt[loop[-1]] != a:
            loop.append(nxt[loop[-1]])
            used.add(loop[-1])
        loops.append(loop)
    return loops


def split_longest_edges(v, faces, count, protected):
    """Inserts `count` vertices at midpoints of the longest interior edges (topology kept)."""
    v = list(v)
    faces = [list(f) for f in faces]
    for _ in range(count):
        best, best_len = None, -1.0
        edge_faces = {}
        for i, f in enumerate(faces):
            for k in range(3):
                e = tuple(sorted((f[k], f[(k + 1) % 3])))
                edge_faces.setdefault(e, []).append(i)
        for e, fs in edge_faces.items():
            if len(fs) != 2 or e[0] in protected or e[1] in protected:
                continue
            length = np.linalg.norm(v[e[0]] - v[e[1]])
            if length > best_len + 1e-12:
                best, best_len = e, length
        a, c = best
        m = len(v)
        v.append((v[a] + v[c]) / 2)
        for i in edge_faces[best]:
            f = faces[i]
            k = [j for j in range(3) if f[j] not in (a, c)][0]
            o = f[k]
            # f = (o, x, y) cyclic with {x, y} = {a, c}
            x, y = f[(k + 1) % 3], f[(k + 2) % 3]
            faces[i] = [o, x, m]
            faces.append([o, m, y])
    return np.array(v), faces


def build_right_hand():
    b = Builder()
    rings = [[b.add(p) for p in palm_ring(y)] for y in PALM_RINGS]
    n = len(rings[0])
    # thumb hole in the palm's -x side: quads between rings 1..3 around the side seam
    hole_rows = (1, 3)
    hole_cols = [n - 2, n - 1, 0, 1]  # vertex columns spanning the side seam
    removed_quads = {(r, c) for r in range(hole_rows[0], hole_rows[1]) for c in hole_cols[:-1]}
    for r in range(len(rings) - 1):
        for p in range(n):
            if (r, p) in removed_quads:
                continue
            q = (p + 1) % n
            a0, a1, b0, b1 = rings[r][p], rings[r][q], rings[r + 1][p], rings[r + 1][q]
            b.f.append([a0, b0, b1])
            b.f.append([a0, b1, a1])
    # interior vertices of the removed patch are unused; remember them for deletion
    unused = {rings[r][c] for r in range(hole_rows[0] + 1, hole_rows[1]) for c in hole_cols[1:-1]}
    hole = ([rings[hole_rows[0]][c] for c in hole_cols] + [rings[r][hole_cols[-1]] for r in range(hole_rows[0] + 1, hole_rows[1])]
            + [rings[hole_rows[1]][c] for c in reversed(hole_cols)] + [rings[r][hole_cols[0]] for r in range(hole_rows[1] - 1, hole_rows[0], -1)])

    top = rings[-1]
    front, back = top[: 4 * M], top[4 * M:][::-1]  # both left to right
    tips, finger_rings = {}, {}
    for i, (name, cx, length, radius) in enumerate(FINGERS):
        base = front[i * M:(i + 1) * M] + back[i * M:(i + 1) * M][::-1]
        cx = float(np.mean([b.v[k][0] for k in base]))
        start = np.array([cx, PALM_TOP, 0.0])
        spread = np.array([cx * 0.6, 1.0, 0.0])
        r, tip = extrude(b, base, start, spread, length, radius, FINGER_T)
        tips[name], finger_rings[name] = tip, r
        if i < 3:  # web between this finger and the next, with a centre vertex
            quad = [front[(i + 1) * M - 1], front[(i + 1) * M], back[(i + 1) * M], back[(i + 1) * M - 1]]
            centre = np.mean([b.v[k] for k in quad], axis=0) - np.array([0, 0.004, 0])
            c = b.add(centre)
            for k in range(4):
                b.f.append([quad[k], quad[(k + 1) % 4], c])
    hole_centre = np.mean([b.v[k] for k in hole], axis=0)
    thumb_axis = np.array([-0.8, 0.75, -0.45])
    thumb_start = hole_centre + np.array([0.004, 0, 0])
    r, tip = extrude(b, hole, thumb_start, thumb_axis, THUMB_LENGTH, THUMB_RADIUS,
                     [0.0, 0.08, 0.2, 0.32, 0.45, 0.6, 0.72, 0.85, 0.93, 0.98], taper=0.7)
    tips["thumb"], finger_rings["thumb"] = tip, r

    # drop unused vertices, re-index
    keep = [i for i in range(len(b.v)) if i not in unused]
    remap = {old: new for new, old in enumerate(keep)}
    v = np.array([b.v[i] for i in keep])
    faces = [[remap[i] for i in f] for f in b.f]
    tips = {k: remap[t] for k, t in tips.items()}
    finger_rings = {k: [[remap[i] for i in ring] for ring in rs] for k, rs in finger_rings.items()}
    wrist_ring = [remap[i] for i in rings[0]]
    palm_rings = [[remap[i] for i in ring if i in remap] for ring in rings]
    faces = orient_consistently(faces)
    # subdivide to exactly 778 vertices (fingertips and the wrist rim untouched)
    v, faces = split_longest_edges(v, faces, NV - len(v), set(tips.values()) | set(wrist_ring))
    loops = boundary_loops(faces)
    assert len(loops) == 1 and sorted(loops[0]) == sorted(wrist_ring), "only the wrist is open"
    if signed_volume(v, faces, loops[0]) < 0:
        faces = [[f[0], f[2], f[1]] for f in faces]
    return dict(v=v, faces=faces, tips=tips, finger_rings=finger_rings, wrist_ring=wrist_ring,
                palm_rings=palm_rings, thumb_axis=thumb_axis / np.linalg.norm(thumb_axis))


def place_tips(hand):
    """Permutes vertices so that the fingertips carry smplx's fingertip ids."""
    v = hand["v"]
    order = [None] * NV
    for name, vid in TIP_IDS.items():
        order[vid] = hand["tips"][name]
    rest = iter(i for i in range(NV) if i not in set(hand["tips"].values()))
    for k in range(NV):
        if order[k] is None:
            order[k] = next(rest)
    inverse = np.empty(NV, dtype=np.int64)
    inverse[order] = np.arange(NV)
    hand["v"] = v[order]
    hand["faces"] = [[int(inverse[i]) for i in f] for f in hand["faces"]]
    hand["tips"] = {k: int(inverse[t]) for k, t in hand["tips"].items()}
    hand["finger_rings"] = {k: [[int(inverse[i]) for i in r] for r in rs] for k, rs in hand["finger_rings"].items()}
    hand["wrist_ring"] = [int(inverse[i]) for i in hand["wrist_ring"]]
    hand["palm_rings"] = [[int(inverse[i]) for i in r] for r in hand["palm_rings"]]
    return hand


def joint_rings(hand):
    """The vertex ring whose centroid is each joint (the J_regressor rows)."""
    rows = {0: hand["wrist_ring"]}
    for name, first in CHAIN.items():
        rs = hand["finger_rings"][name]
        # ring positions of MCP, PIP, DIP along the finger
        ts = FINGER_T if name != "thumb" else [0.0, 0.08, 0.2, 0.32, 0.45, 0.6, 0.72, 0.85, 0.93, 0.98]
        targets = [0.0, PHALANX[0], PHALANX[0] + PHALANX[1]]
        for k, target in enumerate(targets):
            idx = int(np.argmin([abs(t - target) for t in ts]))
            rows[first + k] = rs[idx]
    return rows


def skinning(v, joints, hand):
    """Weights: palm to the wrist, each phalanx to its joint, blended across joints."""
    w = np.zeros((NV, 16))
    finger_of = {}
    for name, rs in hand["finger_rings"].items():
        for ring in rs[1:]:
            for i in ring:
                finger_of[i] = name
        finger_of[hand["tips"][name]] = name
    blend = 0.006
    for i in range(NV):
        name = finger_of.get(i)
        if name is None:
            # palm: wrist, blending into the nearest finger base near the knuckles / thumb
            w[i, 0] = 1.0
            best, dist = None, 1e9
            for fname, first in CHAIN.items():
                d = np.linalg.norm(v[i] - joints[first])
                if d < dist:
                    best, dist = first, d
            share = np.clip(1 - dist / 0.02, 0, 0.5)
            w[i, 0], w[i, best] = 1 - share, share
            continue
        first = CHAIN[name]
        base, j1, j2 = joints[first], joints[first + 1], joints[first + 2]
        axis = joints[first + 2] - base
        axis /= np.linalg.norm(axis)
        s = (v[i] - base) @ axis
        s1, s2 = (j1 - base) @ axis, (j2 - base) @ axis
        # piecewise: [.., s1) proximal joint, [s1, s2) middle, [s2, ..) distal, smooth at joints
        def ramp(x):
            return np.clip(0.5 + x / (2 * blend), 0, 1)
        a1, a2 = ramp(s - s1), ramp(s - s2)
        w[i, first] = 1 - a1
        w[i, first + 1] = a1 - a2
        w[i, first + 2] = a2
        if s < blend:  # the finger base blends with the palm
            share = np.clip(0.5 - s / (2 * blend), 0, 0.5)
            w[i] *= 1 - share
            w[i, 0] += share
    return w / w.sum(axis=1, keepdims=True)


def flexion_axes(side):
    """Axis-angle direction (in the rest frame) that curls each chain towards the palm."""
    thumb_axis = build_cache["thumb_axis"]
    towards_palm = np.array([0.55, 0.0, -0.85])
    thumb_flex = np.cross(thumb_axis, towards_palm)
    thumb_flex /= np.linalg.norm(thumb_flex)
    axes = {name: FLEX_RIGHT.copy() for name in CHAIN}
    axes["thumb"] = thumb_flex
    if side == "left":
        # mirroring x maps rotation vectors r to (r_x, -r_y, -r_z)
        axes = {k: a * np.array([1.0, -1.0, -1.0]) for k, a in axes.items()}
    return axes


build_cache = {}


def build_model(seed=7):
    """The right-hand model dict in MANO's keys, plus facts for the tests."""
    rng = np.random.default_rng(seed)
    hand = place_tips(build_right_hand())
    build_cache["thumb_axis"] = hand["thumb_axis"]
    v = hand["v"]
    rows = joint_rings(hand)
    j_dense = np.zeros((16, NV))
    for j, ring in rows.items():
        j_dense[j, ring] = 1.0 / len(ring)
    joints = j_dense @ v
    weights = skinning(v, joints, hand)

    # shape directions (metres per unit beta): size, finger length, palm width, thickness,
    # then smooth low-frequency fields
    shapedirs = np.zeros((NV, 3, 10))
    shapedirs[:, :, 0] = (v - joints[0]) * 0.05
    finger_dir = np.zeros((NV, 3))
    finger_dir[:, 1] = np.clip(v[:, 1] - PALM_TOP, 0, None) * 0.12
    shapedirs[:, :, 1] = finger_dir
    shapedirs[:, 0, 2] = v[:, 0] * 0.08
    shapedirs[:, 2, 3] = v[:, 2] * 0.10
    for k in range(4, 10):
        freq = rng.normal(size=3) * 20
        phase = rng.uniform(0, 2 * np.pi)
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        shapedirs[:, :, k] = np.outer(np.sin(v @ freq + phase), direction) * 0.0015

    # pose correctives: small, local to each joint's skinning region
    posedirs = np.zeros((NV, 3, 135))
    for j in range(1, 16):
        for e in range(9):
            direction = rng.normal(size=3)
            direction /= np.linalg.norm(direction)
            posedirs[:, :, (j - 1) * 9 + e] = np.outer(weights[:, j], direction) * 0.0004

    # PCA basis: first a synergy (all joints flex together), then per-finger flexion,
    # then a random orthonormal completion; rows are components
    axes = flexion_axes("right")
    designed = []
    synergy = np.concatenate([axes[name] for name in joint_names_order()])
    designed.append(synergy)
    for name, first in CHAIN.items():
        vec = np.zeros(45)
        for k in range(3):
            vec[(first - 1 + k) * 3:(first + k) * 3] = axes[name]
        designed.append(vec)
    basis = np.vstack(designed + [rng.normal(size=(45 - len(designed), 45))])
    q, _ = np.linalg.qr(basis.T)
    hands_components = q.T
    hands_components *= np.sign(np.sum(hands_components * basis, axis=1, keepdims=True))
    hands_mean = 0.15 * synergy

    kintree = np.asfortranarray(np.array([[4294967295] + PARENTS[1:], list(range(16))], dtype=np.int64))
    model = {
        "v_template": v, "f": np.array(hand["faces"], dtype=np.uint32), "shapedirs": shapedirs,
        "posedirs": posedirs, "J_regressor": scipy.sparse.csc_matrix(j_dense), "weights": weights,
        "kintree_table": kintree, "hands_components": hands_components, "hands_mean": hands_mean,
        "bs_style": "lbs", "bs_type": "lrotmin",
    }
    palm_front = [i for i in range(NV) if abs(v[i, 0]) < 0.02 and 0.03 < v[i, 1] < 0.07 and v[i, 2] < 0]
    facts = {"tips": TIP_IDS, "wrist_ring": hand["wrist_ring"], "flexion_axes": {k: a.tolist() for k, a in axes.items()},
             "palm_front_vertices": palm_front}
    return model, facts


def joint_names_order():
    """Chain name of each of the 15 finger joints, in MANO order."""
    names = []
    for j in range(1, 16):
        for name, first in CHAIN.items():
            if first <= j < first + 3:
                names.append(name)
    return names


def mirror(model):
    """The left hand: x negated, faces flipped, shape and pose directions mirrored."""
    left = dict(model)
    flip = np.array([-1.0, 1.0, 1.0])
    left["v_template"] = model["v_template"] * flip
    left["f"] = model["f"][:, [0, 2, 1]].copy()
    left["shapedirs"] = model["shapedirs"] * flip[None, :, None]
    # pose feature (R - I)[a, b] of the mirrored pose is s_a s_b times the original's
    feature_sign = np.tile(np.outer(flip, flip).ravel(), 15)
    left["posedirs"] = model["posedirs"] * flip[None, :, None] * feature_sign[None, None, :]
    aa_flip = np.tile(np.array([1.0, -1.0, -1.0]), 15)
    left["hands_components"] = model["hands_components"] * aa_flip[None, :]
    left["hands_mean"] = model["hands_mean"] * aa_flip
    return left
