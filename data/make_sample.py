#!/usr/bin/env python3
"""Writes the embedded sample: a stand-in hand model and tiny ARCTIC, GRAB and HOI4D
(CAMS) datasets in their real layouts and encodings, with meaningful motion.

    pip install numpy scipy trimesh
    python3 data/make_sample.py

Every sequence: the hands start away from the object, approach, close their fingers on
the surface (each finger's flexion found by bisection so that its closest vertex is
1.5 mm from the object's surface, using the stand-in hand's own forward kinematics),
move the object (and open its articulated part), then open and withdraw. Facts for the
tests (frame counts, names, posed hand and object vertices at a few frames, computed
here with numpy) go to data/sample_facts.json.

Writers: numpy (np.save / np.savez), pickle (protocol 2 with Python 2 style strings for
the MANO files, see writers.py), zipfile (the torch.save layout, see writers.py: torch is
not installed here) and trimesh (OBJ/PLY export, and the pickled trimesh.Trimesh objects
of the CAMS file are real trimesh objects).
"""

import json
import os
import sys

import numpy as np
import trimesh

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import numpy_mano  # noqa: E402
import standin_hand  # noqa: E402
from numpy_mano import axis_angle, rodrigues  # noqa: E402
from writers import mano_py2_layout, mark_stand_in, py2_dump, tensor, torch_save  # noqa: E402

SAMPLE = os.path.join(HERE, "sample")
TIPS = [standin_hand.TIP_IDS[k] for k in ("thumb", "index", "middle", "ring", "pinky")]
CONTACT_GAP = 0.0015
CHECK_VERTICES = [0, 100, 320, 500, 744, 777]
facts = {"hand_model": {}, "arctic": [], "grab": [], "hoi4d": []}


def out(*parts):
    p = os.path.join(SAMPLE, *parts)
    os.makedirs(os.path.dirname(p), exist_ok=True)
    return p


def ease(x):
    x = np.clip(x, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * x)


# --- hand model -------------------------------------------------------------------------
right_model, hand_facts = standin_hand.build_model()
left_model = standin_hand.mirror(right_model)
rng = np.random.default_rng(12)
if __name__ == "__main__":
    for name, model in (("MANO_RIGHT.pkl", right_model), ("MANO_LEFT.pkl", left_model)):
        py2_dump(mano_py2_layout(model, rng), os.path.join(HERE, "hand_model", name))
MANO = {"left": numpy_mano.Mano(left_model, standin_hand.PARENTS, TIPS),
        "right": numpy_mano.Mano(right_model, standin_hand.PARENTS, TIPS)}
FLEX = {"left": standin_hand.flexion_axes("left"), "right": standin_hand.flexion_axes("right")}
CHAINS = standin_hand.CHAIN
facts["hand_model"] = dict(hand_facts, vertices=standin_hand.NV, faces=int(len(right_model["f"])),
                           flexion_axes={side: {k: v.tolist() for k, v in FLEX[side].items()} for side in FLEX})


def finger_pose(side, angles):
    """Flat-mean 45-vector: each chain's three joints flexed by its angle."""
    pose = np.zeros(45)
    for name, first in CHAINS.items():
        for k in range(3):
            j = first + k
            pose[(j - 1) * 3:j * 3] = FLEX[side][name] * angles.get(name, 0.0)
    return pose


# --- object geometry --------------------------------------------------------------------
def box_mesh(lo, hi, spacing):
    """Watertight, outward-oriented subdivided cuboid."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    counts = np.maximum(1, np.round((hi - lo) / spacing).astype(int))
    verts, index, faces = [], {}, []

    def vid(p):
        key = tuple(np.round(p, 9))
        if key not in index:
            index[key] = len(verts)
            verts.append(p)
        return index[key]

    for axis in range(3):
        u, w = [a for a in range(3) if a != axis]
        for side in (0, 1):
            grid = {}
            for i in range(counts[u] + 1):
                for j in range(counts[w] + 1):
                    p = np.empty(3)
                    p[axis] = hi[axis] if side else lo[axis]
                    p[u] = lo[u] + (hi[u] - lo[u]) * i / counts[u]
                    p[w] = lo[w] + (hi[w] - lo[w]) * j / counts[w]
                    grid[i, j] = vid(p)
            for i in range(counts[u]):
                for j in range(counts[w]):
                    a, b, c, d = grid[i, j], grid[i + 1, j], grid[i + 1, j + 1], grid[i, j + 1]
                    faces += [[a, b, c], [a, c, d]]
    verts = np.array(verts)
    faces = np.array(faces)
    centre = (lo + hi) / 2
    tri = verts[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("ij,ij->i", normal, tri.mean(axis=1) - centre) < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return verts, faces


def cylinder_mesh(radius, y0, y1, spacing):
    """Closed cylinder about the y axis, outward-oriented."""
    segments = max(8, int(round(2 * np.pi * radius / spacing)))
    rings = max(1, int(round((y1 - y0) / spacing)))
    caps = max(1, int(round(radius / spacing)))
    verts, faces = [], []
    angles = 2 * np.pi * np.arange(segments) / segments

    def ring(y, r):
        start = len(verts)
        verts.extend([(r * np.cos(a), y, r * np.sin(a)) for a in angles])
        return list(range(start, start + segments))

    def stitch(a, b):
        for k in range(segments):
            q = (k + 1) % segments
            faces.extend([[a[k], b[k], b[q]], [a[k], b[q], a[q]]])

    side = [ring(y0 + (y1 - y0) * i / rings, radius) for i in range(rings + 1)]
    for i in range(rings):
        stitch(side[i], side[i + 1])
    for y, outer in ((y0, side[0]), (y1, side[-1])):
        prev = outer
        for c in range(1, caps):
            inner = ring(y, radius * (1 - c / caps))
            stitch(prev, inner) if y == y1 else stitch(inner, prev)
            prev = inner
        centre = len(verts)
        verts.append((0.0, y, 0.0))
        for k in range(segments):
            q = (k + 1) % segments
            faces.append([prev[k], centre, prev[q]] if y == y1 else [prev[q], centre, prev[k]])
    verts, faces = np.array(verts), np.array(faces)
    tri = verts[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    radial = tri.mean(axis=1) - np.array([0, (y0 + y1) / 2, 0])
    flip = np.einsum("ij,ij->i", normal, radial) < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return verts, faces


def box_sdf(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)

    def sdf(p):
        c, h = (lo + hi) / 2, (hi - lo) / 2
        q = np.abs(p - c) - h
        return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(axis=-1), 0)
    return sdf


def cylinder_sdf(radius, y0, y1):
    def sdf(p):
        d = np.stack([np.hypot(p[..., 0], p[..., 2]) - radius, np.abs(p[..., 1] - (y0 + y1) / 2) - (y1 - y0) / 2], -1)
        return np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(axis=-1), 0)
    return sdf


def hand_frame(finger_dir, palm_normal, origin):
    """Rigid (R, t) taking the hand's rest frame (fingers +y, palm -z) to finger_dir and
    palm_normal (unit vectors, palm_normal pointing from the palm to the object)."""
    y = np.asarray(finger_dir, float) / np.linalg.norm(finger_dir)
    z = -np.asarray(palm_normal, float) / np.linalg.norm(palm_normal)
    x = np.cross(y, z)
    return np.column_stack([x, y, z]), np.asarray(origin, float)


def mano_params(side, betas, R, t, angles):
    """Global orient and transl posing the rest hand by (R, t): transl = t + R J0 − J0."""
    j0 = MANO[side].rest_joints(betas)[0]
    return axis_angle(R), t + R @ j0 - j0, finger_pose(side, angles)


def fit_fingers(side, betas, R, t, sdf_part, to_part):
    """Per chain, the flexion angle putting its closest vertex CONTACT_GAP from the surface."""
    mano = MANO[side]
    weights = mano.weights
    angles = {}
    for name, first in CHAINS.items():
        members = weights[:, first:first + 3].sum(axis=1) > 0.5

        def gap(theta):
            go, transl, pose = mano_params(side, betas, R, t, {name: theta})
            verts, _ = mano.forward(betas, go, pose, transl, True)
            return sdf_part(to_part(verts[members])).min() - CONTACT_GAP

        lo, hi = -0.4, 1.5
        if gap(lo) < 0 or gap(hi) > 0:
            angles[name] = lo if gap(lo) < 0 else 0.0  # cannot reach: leave it open
            continue
        for _ in range(40):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if gap(mid) > 0 else (lo, mid)
        angles[name] = (lo + hi) / 2
    return angles


class Grasp:
    """A hand held rigidly in an object part's frame while grasping."""

    def __init__(self, side, betas, finger_dir, palm_normal, contact_point, part, standoff=0.026):
        self.side, self.betas = side, betas
        # wrist-axis plane `standoff` above the face, palm centre over contact_point
        palm_centre_rest = np.array([0.0, 0.05, 0.0])
        R, _ = hand_frame(finger_dir, palm_normal, np.zeros(3))
        n = np.asarray(palm_normal, float) / np.linalg.norm(palm_normal)
        origin = np.asarray(contact_point, float) - n * standoff - R @ palm_centre_rest
        self.R_rel, self.t_rel = R, origin
        self.part = part
        self.angles = fit_fingers(side, betas, R, origin, part["sdf"], lambda p: p)
        self.retreat = -n  # away from the object, in the part frame

    def world(self, part_R, part_t, approach, closure):
        """Hand parameters at a frame: approach in [0,1] (0 far, 1 at the grasp), closure in [0,1]."""
        offset = self.retreat * 0.15 * (1 - ease(approach))
        R = part_R @ self.R_rel
        t = part_R @ (self.t_rel + offset) + part_t
        angles = {k: a * ease(closure) for k, a in self.angles.items()}
        return mano_params(self.side, self.betas, R, t, angles)


def phases(T):
    """approach, closure, hold weights per frame for a grasp-move-release sequence."""
    s = np.arange(T) / (T - 1)
    approach = np.where(s < 0.5, s / 0.2, (1.0 - s) / 0.2)
    closure = np.where(s < 0.5, (s - 0.2) / 0.1, (0.8 - s) / 0.1)
    move = ease((s - 0.32) / 0.36)
    lift = np.sin(np.pi * np.clip((s - 0.32) / 0.36, 0, 1))
    return s, approach, closure, move, lift


def object_trajectory(T, base_R, base_t, lift_height, turn_axis, turn_angle):
    s, _, _, move, lift = phases(T)
    Rs, ts = [], []
    for k in range(T):
        R = rodrigues(np.asarray(turn_axis) * turn_angle * move[k]) @ base_R
        t = base_t + np.array([0, lift_height, 0]) * lift[k] + np.array([0.05, 0, 0]) * move[k]
        Rs.append(R)
        ts.append(t)
    return np.array(Rs), np.array(ts)


def penetration(side, params, betas, sdf_world):
    go, transl, pose = params
    verts, _ = MANO[side].forward(betas, go, pose, transl, True)
    return -min(0.0, sdf_world(verts).min())


def posed_vertices(side, betas, go, pose_flat, transl, v_template=None):
    mano = MANO[side] if v_template is None else numpy_mano.Mano(
        left_model if side == "left" else right_model, standin_hand.PARENTS, TIPS, v_template=v_template)
    verts, joints = mano.forward(betas, go, pose_flat, transl, True)
    return verts, joints


def summarise(frame, T, object_ids):
    """Facts from the stored values: per-frame vertex-to-vertex minimum distance of each
    hand to the object (what prep's clipping uses), and posed vertices at three frames.
    `frame(k)` returns ({side: (vertices, joints)}, object world vertices)."""
    from scipy.spatial import cKDTree
    min_distance = {}
    check = {}
    for k in range(T):
        hands, obj = frame(k)
        tree = cKDTree(obj)
        for side, (verts, joints) in hands.items():
            d, _ = tree.query(verts)
            min_distance.setdefault(side, []).append(float(d.min()))
        if k in (0, T // 2, T - 1):
            entry = {side: {"vertices": {str(i): verts[i].tolist() for i in CHECK_VERTICES}, "wrist": joints[0].tolist()}
                     for side, (verts, joints) in hands.items()}
            entry["object"] = {str(i): obj[i].tolist() for i in object_ids}
            check[str(k)] = entry
    in_contact = [k for k in range(T) if min(d[k] for d in min_distance.values()) < 0.005]
    assert in_contact, "a sequence without contact"
    return {"check": check, "min_distance": min_distance, "contact_frames": len(in_contact),
            "first_contact": in_contact[0], "last_contact": in_contact[-1]}


# --- ARCTIC ---------------------------------------------------------------------------------
def arctic():
    root = os.path.join("arctic_data", "data")
    # objects in millimetres; the part with parts.json value 0 turns about -z through the origin
    box_body = box_mesh([-120, -60, -40], [0, 0, 40], 5.0)
    box_lid = box_mesh([-120, 0, -40], [0, 14, 40], 5.0)
    ketchup_body = cylinder_mesh(25, 0, 140, 5.0)
    ketchup_cap = cylinder_mesh(12, 140, 160, 4.0)
    objects = {
        "box": dict(parts=[(box_body, 1), (box_lid, 0)],
                    sdfs=[box_sdf([-.12, -.06, -.04], [0, 0, .04]), box_sdf([-.12, 0, -.04], [0, .014, .04])]),
        "ketchup": dict(parts=[(ketchup_body, 1), (ketchup_cap, 0)],
                        sdfs=[cylinder_sdf(.025, 0, .14), cylinder_sdf(.012, .14, .16)]),
    }
    for name, obj in objects.items():
        verts, faces, labels = [], [], []
        for (v, f), label in obj["parts"]:
            faces.append(f + sum(len(x) for x in verts))
            verts.append(v)
            labels += [label] * len(v)
        v, f = np.vstack(verts), np.vstack(faces)
        obj["template_mm"], obj["labels"] = v, np.array(labels)
        mesh = trimesh.Trimesh(vertices=v, faces=f, process=False)
        with open(out(root, "meta", "object_vtemplates", name, "mesh.obj"), "w") as fh:
            fh.write(trimesh.exchange.obj.export_obj(mesh, include_normals=False, include_texture=False, header=None))
        with open(out(root, "meta", "object_vtemplates", name, "parts.json"), "w") as fh:
            json.dump([int(x) for x in labels], fh)

    sequences = [
        ("s01", "box", "use", 1, 120, np.float32, 0.9),
        ("s01", "ketchup", "grab", 1, 90, np.float64, 0.0),
        ("s10", "box", "grab", 1, 96, np.float32, 0.5),
    ]
    subject_betas = {"s01": rng.normal(scale=0.8, size=10), "s10": rng.normal(scale=0.8, size=10)}
    for subject, name, action, number, T, dtype, open_angle in sequences:
        obj = objects[name]
        betas = subject_betas[subject]
        s, approach, closure, move, _ = phases(T)
        base_R = rodrigues([0.0, 0.3, 0.0])
        obj_R, obj_t = object_trajectory(T, base_R, np.array([0.0, 0.9, 0.1]), 0.12, [0.2, 0.9, 0.3], 0.6)
        angle = open_angle * move
        if name == "box":
            body = {"sdf": obj["sdfs"][0]}
            lid = {"sdf": obj["sdfs"][1]}
            grasps = [Grasp("right", betas, [-1, 0, 0], [0, 0, -1], [-0.06, -0.03, 0.04], body),
                      Grasp("left", betas, [-1, 0, 0], [0, -1, 0], [-0.07, 0.014, 0.0], lid)]
            hand_parts = [0, 1]  # right on the body, left on the lid
        else:
            side = {"sdf": obj["sdfs"][0]}
            # power grasp: fingers round the bottle, knuckles just past its silhouette
            grasps = [Grasp("right", betas, [1, 0, 0], [0, 0, -1], [-0.02, 0.05, 0.025], side),
                      Grasp("left", betas, [-1, 0, 0], [0, 0, 1], [0.02, 0.09, -0.025], side)]
            hand_parts = [0, 0]
        hands = {"right": {"rot": [], "pose": [], "trans": []}, "left": {"rot": [], "pose": [], "trans": []}}
        worst = 0.0
        for k in range(T):
            for g, part in zip(grasps, hand_parts):
                part_R = obj_R[k] @ (rodrigues([0, 0, -angle[k]]) if part == 1 else np.eye(3))
                go, transl, pose = g.world(part_R, obj_t[k], approach[k], closure[k])
                hands[g.side]["rot"].append(go)
                hands[g.side]["pose"].append(pose - MANO[g.side].hands_mean)  # ARCTIC: relative to hands_mean
                hands[g.side]["trans"].append(transl)
                sdf = g.part["sdf"]
                worst = max(worst, penetration(g.side, (go, transl, pose), betas,
                                               lambda p, R=part_R, t=obj_t[k], sdf=sdf: sdf((p - t) @ R)))
        assert worst < 0.002, f"{subject}/{name}: hand penetrates the object by {worst * 1000:.1f} mm"
        mano = {side: {"rot": np.array(h["rot"], dtype=dtype), "pose": np.array(h["pose"], dtype=dtype),
                       "trans": np.array(h["trans"], dtype=dtype),
                       "shape": betas.astype(dtype) if subject == "s01" else np.tile(betas, (T, 1)).astype(dtype),
                       "fitting_err": np.full(T, 0.003, dtype=dtype)} for side, h in hands.items()}
        rot_mm = np.array([axis_angle(R) for R in obj_R])
        object_arr = np.column_stack([angle, rot_mm, obj_t * 1000.0]).astype(dtype)
        stem = f"{name}_{action}_{number:02d}"
        np.save(out(root, "raw_seqs", subject, f"{stem}.mano.npy"), np.array(mano, dtype=object), allow_pickle=True)
        np.save(out(root, "raw_seqs", subject, f"{stem}.object.npy"), object_arr)

        tpl, labels = obj["template_mm"], obj["labels"]

        def frame(k, mano=mano, object_arr=object_arr, tpl=tpl, labels=labels):
            hands = {}
            for side in ("left", "right"):
                m = mano[side]
                shape = m["shape"] if m["shape"].ndim == 1 else m["shape"][k]
                pose = m["pose"][k].astype(np.float64) + MANO[side].hands_mean
                hands[side] = posed_vertices(side, shape.astype(np.float64), m["rot"][k].astype(np.float64), pose,
                                             m["trans"][k].astype(np.float64))
            a, rot, trans = (object_arr[k, 0].astype(np.float64), object_arr[k, 1:4].astype(np.float64),
                             object_arr[k, 4:7].astype(np.float64))
            art = labels == 0
            v = tpl.copy()
            v[art] = v[art] @ rodrigues([0, 0, -a]).T
            return hands, (v @ rodrigues(rot).T + trans) / 1000.0

        summary = summarise(frame, T, [0, int(np.argmax(labels == 0)), len(tpl) - 1])
        facts["arctic"].append({"subject": subject, "object": name, "action": action, "file": f"raw_seqs/{subject}/{stem}",
                                "frames": T, "dtype": np.dtype(dtype).name, "shape_per_frame": subject != "s01",
                                "max_penetration_m": worst, "finger_angles": {g.side: g.angles for g in grasps},
                                "object_vertices": int(len(obj["template_mm"])), **summary})


# --- GRAB -----------------------------------------------------------------------------------
def grab():
    root = "grab"
    cube = box_mesh([-0.025, -0.025, -0.025], [0.025, 0.025, 0.025], 0.004)
    cyl = cylinder_mesh(0.03, -0.06, 0.06, 0.004)
    meshes = {"cubesmall": (cube, box_sdf([-0.025] * 3, [0.025] * 3)), "cylindermedium": (cyl, cylinder_sdf(0.03, -0.06, 0.06))}
    for name, ((v, f), _) in meshes.items():
        mesh = trimesh.Trimesh(vertices=v, faces=f, process=False)
        with open(out(root, "tools", "object_meshes", "contact_meshes", f"{name}.ply"), "wb") as fh:
            fh.write(trimesh.exchange.ply.export_ply(mesh, encoding="binary"))
    subjects = {"s1": ("male", rng.normal(scale=0.8, size=10), True), "s10": ("female", rng.normal(scale=0.8, size=10), False)}
    for sbj, (gender, betas, with_betas) in subjects.items():
        for side in ("rhand", "lhand"):
            model = right_model if side == "rhand" else left_model
            vtemp = model["v_template"] + model["shapedirs"] @ betas
            mesh = trimesh.Trimesh(vertices=vtemp, faces=model["f"], process=False)
            with open(out(root, "tools", "subject_meshes", gender, f"{sbj}_{side}.ply"), "wb") as fh:
                fh.write(trimesh.exchange.ply.export_ply(mesh, encoding="binary"))
            if with_betas:
                np.save(out(root, "tools", "subject_meshes", gender, f"{sbj}_{side}_betas.npy"), betas.astype(np.float32))
    sequences = [("s1", "cubesmall", "lift", 240), ("s1", "cylindermedium", "pass_1", 200), ("s10", "cubesmall", "inspect_1", 240)]
    for sbj, name, intent, T in sequences:
        gender, betas, _ = subjects[sbj]
        (ov, _), sdf = meshes[name]
        s, approach, closure, move, _ = phases(T)
        obj_R, obj_t = object_trajectory(T, np.eye(3), np.array([0.0, 0.8, 0.0]), 0.15, [0.1, 1.0, 0.0], 0.8)
        part = {"sdf": sdf}
        if name == "cubesmall":
            # palm on the top face, fingers curling over the far edge
            grasp = Grasp("right", betas, [0, 0, 1], [0, -1, 0], [0, 0.025, -0.005], part)
        else:
            grasp = Grasp("right", betas, [0, 0, 1], [-1, 0, 0], [0.03, 0.0, -0.015], part)
        idle_R, idle_t = hand_frame([0, 1, 0], [0, 0, -1], [-0.4, 0.7, 0.3])
        params = {"rhand": [], "lhand": []}
        contact_obj = np.zeros((T, len(ov)), dtype=np.int32)
        for k in range(T):
            go, transl, pose = grasp.world(obj_R[k], obj_t[k], approach[k], closure[k])
            params["rhand"].append((go, transl, pose))
            verts, _ = posed_vertices("right", np.zeros(10), go, pose, transl,
                                      v_template=right_model["v_template"] + right_model["shapedirs"] @ betas)
            world_obj = ov @ obj_R[k].T + obj_t[k]
            d = np.linalg.norm(world_obj[:, None, :] - verts[None, :, :], axis=-1).min(axis=1)
            contact_obj[k, d < 0.004] = 41  # GRAB labels contact by body part id (41: right hand)
            params["lhand"].append(mano_params("left", betas, idle_R, idle_t, {}))
        n_comps = 24

        def hand_dict(side_key, side):
            go = np.array([p[0] for p in params[side_key]], dtype=np.float32)
            transl = np.array([p[1] for p in params[side_key]], dtype=np.float32)
            full = np.array([p[2] for p in params[side_key]])
            comps_side = MANO[side].hands_components[:n_comps]
            pca = (full @ comps_side.T).astype(np.float32)
            fullpose = (pca.astype(np.float64) @ comps_side).astype(np.float32)
            return {"params": {"global_orient": go, "hand_pose": pca, "transl": transl, "fullpose": fullpose},
                    "vtemp": f"tools/subject_meshes/{gender}/{sbj}_{side_key}.ply"}
        rhand, lhand = hand_dict("rhand", "right"), hand_dict("lhand", "left")
        # GRAB's row-vector convention: v_world = v @ R(global_orient) + transl, i.e. R^T v
        obj_orient = np.array([axis_angle(R.T) for R in obj_R], dtype=np.float32)
        body = {"params": {"transl": np.zeros((T, 3), np.float32), "global_orient": np.zeros((T, 3), np.float32),
                           "body_pose": np.zeros((T, 63), np.float32), "fullpose": np.zeros((T, 165), np.float32)},
                "vtemp": f"tools/subject_meshes/{gender}/{sbj}.ply"}
        table = {"params": {"transl": np.tile(np.array([0, 0.6, 0], np.float32), (T, 1)), "global_orient": np.zeros((T, 3), np.float32)},
                 "table_mesh": "tools/object_meshes/contact_meshes/table.ply"}
        data = dict(gender=gender, sbj_id=sbj, obj_name=name, motion_intent=intent.split("_")[0], framerate=120.0,
                    n_frames=T, n_comps=n_comps, body=body, lhand=lhand, rhand=rhand,
                    object={"params": {"transl": obj_t.astype(np.float32), "global_orient": obj_orient},
                            "object_mesh": f"tools/object_meshes/contact_meshes/{name}.ply"},
                    table=table, contact={"body": np.zeros((T, 10475), np.int8), "object": contact_obj})
        path = out(root, "grab", sbj, f"{name}_{intent}.npz")
        np.savez_compressed(path, **data)
        def frame(k, rhand=rhand, lhand=lhand, obj_orient=obj_orient, obj_t=obj_t.astype(np.float32), ov=ov, betas=betas):
            hands = {}
            for side, hd in (("right", rhand), ("left", lhand)):
                model = right_model if side == "right" else left_model
                vtemp = model["v_template"] + model["shapedirs"] @ betas
                p = hd["params"]
                hands[side] = posed_vertices(side, np.zeros(10), p["global_orient"][k].astype(np.float64),
                                             p["fullpose"][k].astype(np.float64), p["transl"][k].astype(np.float64),
                                             v_template=vtemp)
            R = rodrigues(obj_orient[k].astype(np.float64))
            return hands, ov @ R + obj_t[k].astype(np.float64)  # rows: v @ R = (R^T v)^T

        summary = summarise(frame, T, [0, 17, len(ov) - 1])
        facts["grab"].append({"subject": sbj, "object": name, "intent": intent, "file": f"grab/{sbj}/{name}_{intent}.npz",
                              "frames": T, "fps": 120, "betas_file": subjects[sbj][2], "object_vertices": int(len(ov)),
                              "labelled_contact_frames": int((contact_obj.max(axis=1) > 0).sum()),
                              "finger_angles": grasp.angles, **summary})


# --- HOI4D (CAMS) -----------------------------------------------------------------------------
def hoi4d():
    # pliers: two handles hinged about the z axis through the pivot
    lo, hi = [-0.09, -0.008, -0.03], [0.02, 0.008, 0.03]
    handle_a = box_mesh(lo, hi, 0.004)
    handle_b = box_mesh(lo, hi, 0.004)
    pivot = np.array([0.0, 0.0, 0.0])
    sdf_a = box_sdf(lo, hi)
    storages = []
    meta = {}
    sequences = [("ZY20210800001_H1_C11_N01_S100_s01_T2_00.pt", 110, 0.35), ("ZY20210800002_H2_C11_N07_S201_s02_T4_17.pt", 90, 0.5),
                 ("ZY20210800003_H1_C11_N03_S150_s03_T2_05.pt", 80, 0.25)]
    for vid, T, open_angle in sequences:
        betas = rng.normal(scale=0.8, size=10)
        s, approach, closure, move, _ = phases(T)
        obj_R, obj_t = object_trajectory(T, rodrigues([0.4, 0.0, 0.1]), np.array([0.1, 0.3, 0.5]), 0.08, [1.0, 0.2, 0.0], 0.7)
        hinge = open_angle * np.sin(np.pi * move)  # opens and closes while held
        grasp = Grasp("right", betas, [-1, 0, 0], [0, -1, 0], [-0.04, 0.008, 0.0], {"sdf": sdf_a})
        theta, trans = [], []
        rot_b, trans_b = [], []
        for k in range(T):
            go, transl, pose = grasp.world(obj_R[k], obj_t[k], approach[k], closure[k])
            j0 = MANO["right"].rest_joints(betas)[0]
            theta.append(np.concatenate([go, pose]))
            trans.append(transl + j0)  # CAMS: hand_trans is the wrist joint position
            Rh = rodrigues([0, 0, hinge[k]])
            rot_b.append(obj_R[k] @ Rh)
            trans_b.append(obj_R[k] @ (pivot - Rh @ pivot) + obj_t[k])
        parts = {}
        for key, (v, f), Rs, ts in ((0, handle_a, obj_R, obj_t), (1, handle_b, np.array(rot_b), np.array(trans_b))):
            mesh = trimesh.Trimesh(vertices=v, faces=f, process=False)
            parts[key] = {"obj_mesh": mesh, "obj_rot": tensor(Rs.astype(np.float32), storages),
                          "obj_trans": tensor(ts.astype(np.float32), storages)}
        theta = np.array(theta, np.float32)
        trans = np.array(trans, np.float32)
        meta[vid] = {"data": {"length": T, "hand_theta": tensor(theta, storages), "hand_trans": tensor(trans, storages),
                              "beta_mano": tensor(betas.astype(np.float32), storages), "obj": parts,
                              "global_rot": None, "global_trans": None}}
        b32 = betas.astype(np.float32).astype(np.float64)
        rot32 = {0: obj_R.astype(np.float32), 1: np.array(rot_b, np.float32)}
        trans32 = {0: obj_t.astype(np.float32), 1: np.array(trans_b, np.float32)}

        def frame(k, theta=theta, trans=trans, b32=b32, rot32=rot32, trans32=trans32):
            th = theta[k].astype(np.float64)
            transl = trans[k].astype(np.float64) - MANO["right"].rest_joints(b32)[0]
            hands = {"right": posed_vertices("right", b32, th[:3], th[3:], transl)}
            world = [v @ rot32[p][k].astype(np.float64).T + trans32[p][k].astype(np.float64)
                     for p, (v, _) in ((0, handle_a), (1, handle_b))]
            return hands, np.vstack(world)

        summary = summarise(frame, T, [0, len(handle_a[0]), len(handle_a[0]) + len(handle_b[0]) - 1])
        facts["hoi4d"].append({"video": vid, "frames": T, "instance": vid.split("_")[3], "articulation": hinge.tolist(),
                               "hinge_axis_in_base": [0.0, 0.0, 1.0], "hinge_pivot_in_base": pivot.tolist(),
                               "part_vertices": [len(handle_a[0]), len(handle_b[0])], "finger_angles": grasp.angles, **summary})
    torch_save(meta, out("hoi4d", "pliers_meta.torch"), storages)
    with open(out("hoi4d", "list", "pliers_list_train.txt"), "w") as fh:
        fh.write("\n".join(v for v, _, _ in sequences if "_N07_" not in v) + "\n")
    with open(out("hoi4d", "list", "pliers_list_test.txt"), "w") as fh:
        fh.write("\n".join(v for v, _, _ in sequences if "_N07_" in v) + "\n")


def main():
    arctic()
    grab()
    hoi4d()
    for root in (("arctic_data", "data"), ("grab",), ("hoi4d",)):
        mark_stand_in(os.path.join(SAMPLE, *root), "data/make_sample.py")
    write_facts()


def write_facts():
    with open(os.path.join(HERE, "sample_facts.json"), "w") as fh:
        json.dump(facts, fh, indent=1, sort_keys=True)
        fh.write("\n")
    print("wrote", SAMPLE)


if __name__ == "__main__":
    main()
