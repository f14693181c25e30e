#!/usr/bin/env python3
"""Writes a larger synthetic GRAB-layout dataset for the learning benchmark
(scripts/synthetic_benchmark.sh): the stand-in hand of data/hand_model grasping analytic
objects (a cube, a cylinder, a flat box) along varied random trajectories, with known
ground truth, in GRAB's real layout and encodings (np.savez_compressed of pickled dicts,
binary PLY meshes by trimesh), exactly as data/make_sample.py writes the embedded sample.

    pip install numpy scipy trimesh
    python3 data/make_synthetic.py OUT [--contacts motion|random] [--sequences N] [--test-share 0.2] [--seed 0]
                                       [--trajectories FILE.npz]

Subjects s1..s4 are the training split, s10 the test split (prep's `test_subjects`), so
the test sequences are unseen trajectories (and an unseen hand shape) of the same
objects and grasps. Each sequence: the right hand approaches, closes its fingers on the
surface (flexion by bisection to 1.5 mm from the surface, make_sample's Grasp), the
object is lifted by a random height, turned about a random axis by a random angle and
slid in a random direction, then released; the left hand idles away from the object.
Frame counts vary (150 to 270 at 120 fps).

Two sets (`--contacts`):

- `motion` (the default, the benchmark's): the grasp follows from the object's motion, so
  that a stage 1 that reads ψ can beat the per-object prior. Each object has four grasps,
  one on each side face (+x, +z, −x, −z in the object's frame; MOTION_GRASPS). The object
  slides in its own frame along one of the four directions u_k = (cos kπ/2, 0, sin kπ/2),
  to within ±SLIDE_SPREAD, by 6 to 15 cm, while it is lifted and turned about the up axis
  by at most ±TURN_MAX; the hand holds the side that trails the slide (the face at −u_k,
  palm towards +u_k). The rule, as ψ shows it: **grasp k is the 90° sector, centred on
  u_k, that holds the horizontal (x, z) part of Σ_l v_l**, the sum of the object-frame
  velocities v_l = R_{l−1}ᵀ(D_l − D_{l−1}) over the sequence (the turn moves the direction
  by at most TURN_MAX / 2, so the sector has a margin of 45° − SLIDE_SPREAD − TURN_MAX / 2).
  The generator checks the rule on every sequence it writes and records each sequence's
  grasp in `grab/grasps.json` (scripts/synthetic/learnability.py reads it).
  `--trajectories FILE.npz` also writes every sequence's object poses at 30 fps (GRAB's
  encoding: `global_orient`, `transl`, concatenated, `offsets` between sequences), its
  `grasp`, `object` and whether it is a `test` sequence: the small golden behind
  pipeline's test of the rule through prep's own ψ (data/synthetic_motion.npz).
- `random`: the set of before, bit for bit for the same seed: two grasps per object, the
  grasp drawn independently of a random lift, turn (about a random axis, up to ±1.2 rad)
  and slide, so that given the object and its motion both grasps are equally likely (the
  check of a generative stage 1's diversity: mode coverage).
"""

import argparse
import json
import os
import sys

import numpy as np
import trimesh
from scipy.spatial import cKDTree

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import make_sample as ms  # noqa: E402  (builds the stand-in hand model; writes nothing on import)
from numpy_mano import axis_angle, rodrigues  # noqa: E402
from writers import mark_stand_in  # noqa: E402

OBJECTS = {
    "cubesmall": (ms.box_mesh([-0.025] * 3, [0.025] * 3, 0.004), ms.box_sdf([-0.025] * 3, [0.025] * 3)),
    "cylindermedium": (ms.cylinder_mesh(0.03, -0.06, 0.06, 0.004), ms.cylinder_sdf(0.03, -0.06, 0.06)),
    "flatbox": (ms.box_mesh([-0.05, -0.015, -0.035], [0.05, 0.015, 0.035], 0.005),
                ms.box_sdf([-0.05, -0.015, -0.035], [0.05, 0.015, 0.035])),
}
# (finger direction, palm normal, contact point) in the object's frame
GRASPS = {
    "cubesmall": [([0, 0, 1], [0, -1, 0], [0, 0.025, -0.005]), ([0, 1, 0], [1, 0, 0], [-0.025, 0.0, 0.0])],
    "cylindermedium": [([0, 0, 1], [-1, 0, 0], [0.03, 0.0, -0.015]), ([0, 0, -1], [1, 0, 0], [-0.03, 0.02, 0.015])],
    "flatbox": [([0, 0, 1], [0, -1, 0], [0.0, 0.015, -0.01]), ([1, 0, 0], [0, -1, 0], [-0.02, 0.015, 0.0])],
}
# --contacts motion: one grasp per side face, the palm towards +u_k on the face at −u_k
# (k = 0..3: +x, +z, −x, −z), fingers up on the cube and the cylinder (about y), along the
# face on the flat box (its sides are 3 cm high)
HALF = {"cubesmall": (0.025, 0.025), "cylindermedium": (0.03, 0.03), "flatbox": (0.05, 0.035)}
SIDES = [np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), np.array([-1.0, 0, 0]), np.array([0, 0, -1.0])]


def motion_grasp(name, k):
    u = SIDES[k]
    half = HALF[name][k % 2]
    finger = [0.0, 1.0, 0.0] if name != "flatbox" else list(np.cross([0.0, 1.0, 0.0], u))
    return finger, list(u), list(-u * half)


MOTION_GRASPS = {name: [motion_grasp(name, k) for k in range(4)] for name in OBJECTS}
SLIDE_SPREAD = np.radians(20.0)
TURN_MAX = 0.4
SUBJECTS = ["s1", "s2", "s3", "s4", "s10"]


def unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def trajectory(rng, T):
    """Random lift, turn and slide (make_sample's phases), from a random start on the table."""
    s, approach, closure, move, lift = ms.phases(T)
    base_R = rodrigues(np.array([0.0, 1.0, 0.0]) * rng.uniform(-np.pi, np.pi))
    base_t = np.array([rng.uniform(-0.2, 0.2), 0.8, rng.uniform(-0.2, 0.2)])
    height = rng.uniform(0.05, 0.25)
    axis = unit(rng.normal(size=3))
    angle = rng.uniform(-1.2, 1.2)
    slide = np.array([rng.normal(), 0.0, rng.normal()])
    slide = slide / max(np.linalg.norm(slide), 1e-9) * rng.uniform(0.0, 0.15)
    Rs = np.array([rodrigues(axis * angle * move[k]) @ base_R for k in range(T)])
    ts = np.array([base_t + np.array([0, height, 0]) * lift[k] + slide * move[k] for k in range(T)])
    return Rs, ts, approach, closure


def motion_trajectory(rng, T, k):
    """--contacts motion: a lift, a turn about the up axis and a slide along u_k (± SLIDE_SPREAD) in the object's frame."""
    s, approach, closure, move, lift = ms.phases(T)
    yaw = rng.uniform(-np.pi, np.pi)
    base_R = rodrigues(np.array([0.0, 1.0, 0.0]) * yaw)
    base_t = np.array([rng.uniform(-0.2, 0.2), 0.8, rng.uniform(-0.2, 0.2)])
    height = rng.uniform(0.05, 0.25)
    angle = rng.uniform(-TURN_MAX, TURN_MAX)
    heading = k * np.pi / 2 + rng.uniform(-SLIDE_SPREAD, SLIDE_SPREAD)
    slide = base_R @ np.array([np.cos(heading), 0.0, np.sin(heading)]) * rng.uniform(0.06, 0.15)
    Rs = np.array([rodrigues(np.array([0.0, 1.0, 0.0]) * angle * move[k_]) @ base_R for k_ in range(T)])
    ts = np.array([base_t + np.array([0, height, 0]) * lift[k_] + slide * move[k_] for k_ in range(T)])
    return Rs, ts, approach, closure


def grasp_of_motion(Rs, ts):
    """The rule of --contacts motion: the sector of the summed object-frame velocity's (x, z)."""
    v = np.einsum("lji,lj->li", Rs[:-1], ts[1:] - ts[:-1])  # R_{l-1}^T (D_l - D_{l-1})
    total = v.sum(axis=0)
    heading = np.arctan2(total[2], total[0])
    return int(np.round(heading / (np.pi / 2))) % 4


def write_mesh(path, v, f):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(trimesh.exchange.ply.export_ply(trimesh.Trimesh(vertices=v, faces=f, process=False), encoding="binary"))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out")
    ap.add_argument("--sequences", type=int, default=240)
    ap.add_argument("--test-share", type=float, default=0.2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--contacts", choices=["motion", "random"], default="motion",
                    help="motion: the grasp follows from the object's motion (4 per object); random: drawn apart from it (2)")
    ap.add_argument("--trajectories", help="also write the object poses at 30 fps and the grasps to this .npz")
    args = ap.parse_args()
    grasp_table = GRASPS if args.contacts == "random" else MOTION_GRASPS
    rng = np.random.default_rng(args.seed)
    root = os.path.join(args.out, "grab")
    for name, ((v, f), _) in OBJECTS.items():
        write_mesh(os.path.join(root, "tools", "object_meshes", "contact_meshes", f"{name}.ply"), v, f)
    betas = {s: rng.normal(scale=0.8, size=10) for s in SUBJECTS}
    for sbj in SUBJECTS:
        for side, model in (("rhand", ms.right_model), ("lhand", ms.left_model)):
            vtemp = model["v_template"] + model["shapedirs"] @ betas[sbj]
            write_mesh(os.path.join(root, "tools", "subject_meshes", "male", f"{sbj}_{side}.ply"), vtemp, model["f"])
    tests = int(round(args.sequences * args.test_share))
    plan = [("s10", k) for k in range(tests)] + [(SUBJECTS[k % 4], k) for k in range(args.sequences - tests)]
    grasps = {}
    labels = {}
    poses = {"global_orient": [], "transl": [], "offsets": [0], "grasp": [], "object": [], "test": []}
    hands = {}  # the right hand's model on each subject's template
    n_comps = 24
    for count, (sbj, k) in enumerate(plan):
        name = list(OBJECTS)[rng.integers(len(OBJECTS))]
        variant = int(rng.integers(len(grasp_table[name])))
        (ov, _), sdf = OBJECTS[name]
        key = (sbj, name, variant)
        if key not in grasps:
            finger, palm, point = grasp_table[name][variant]
            grasps[key] = ms.Grasp("right", betas[sbj], finger, palm, point, {"sdf": sdf})
        grasp = grasps[key]
        T = int(rng.integers(150, 271))
        if args.contacts == "random":
            obj_R, obj_t, approach, closure = trajectory(rng, T)
        else:
            obj_R, obj_t, approach, closure = motion_trajectory(rng, T, variant)
            if grasp_of_motion(obj_R, obj_t) != variant:
                raise SystemExit(f"make_synthetic: {sbj}/{name}_move_{k}: the motion rule gives another grasp than {variant}")
        poses["global_orient"].append(np.array([axis_angle(R.T) for R in obj_R[::4]], np.float32))
        poses["transl"].append(obj_t[::4].astype(np.float32))
        poses["offsets"].append(poses["offsets"][-1] + len(obj_R[::4]))
        poses["grasp"].append(variant)
        poses["object"].append(list(OBJECTS).index(name))
        poses["test"].append(sbj == "s10")
        labels[f"{sbj}/{name}_move_{k}"] = {"object": name, "grasp": variant, "contacts": args.contacts}
        idle_R, _ = ms.hand_frame([0, 1, 0], [0, 0, -1], [0, 0, 0])
        idle_t = obj_t[0] + np.array([-0.45, -0.1, 0.3])
        if sbj not in hands:
            vtemp_r = ms.right_model["v_template"] + ms.right_model["shapedirs"] @ betas[sbj]
            hands[sbj] = ms.numpy_mano.Mano(ms.right_model, ms.standin_hand.PARENTS, ms.TIPS, v_template=vtemp_r)
        params = {"rhand": [], "lhand": []}
        contact_obj = np.zeros((T, len(ov)), dtype=np.int32)
        for f in range(T):
            go, transl, pose = grasp.world(obj_R[f], obj_t[f], approach[f], closure[f])
            params["rhand"].append((go, transl, pose))
            verts, _ = hands[sbj].forward(np.zeros(10), go, pose, transl, True)
            world_obj = ov @ obj_R[f].T + obj_t[f]
            d, _ = cKDTree(verts).query(world_obj)
            contact_obj[f, d < 0.004] = 41
            params["lhand"].append(ms.mano_params("left", betas[sbj], idle_R, idle_t, {}))

        def hand_dict(side_key, side):
            go = np.array([p[0] for p in params[side_key]], dtype=np.float32)
            transl = np.array([p[1] for p in params[side_key]], dtype=np.float32)
            full = np.array([p[2] for p in params[side_key]])
            comps = ms.MANO[side].hands_components[:n_comps]
            pca = (full @ comps.T).astype(np.float32)
            fullpose = (pca.astype(np.float64) @ comps).astype(np.float32)
            return {"params": {"global_orient": go, "hand_pose": pca, "transl": transl, "fullpose": fullpose},
                    "vtemp": f"tools/subject_meshes/male/{sbj}_{side_key}.ply"}

        obj_orient = np.array([axis_angle(R.T) for R in obj_R], dtype=np.float32)
        body = {"params": {"transl": np.zeros((T, 3), np.float32), "global_orient": np.zeros((T, 3), np.float32),
                           "body_pose": np.zeros((T, 63), np.float32), "fullpose": np.zeros((T, 165), np.float32)},
                "vtemp": f"tools/subject_meshes/male/{sbj}.ply"}
        table = {"params": {"transl": np.tile(np.array([0, 0.6, 0], np.float32), (T, 1)),
                            "global_orient": np.zeros((T, 3), np.float32)},
                 "table_mesh": "tools/object_meshes/contact_meshes/table.ply"}
        intent = f"move_{k}"
        data = dict(gender="male", sbj_id=sbj, obj_name=name, motion_intent="move", framerate=120.0, n_frames=T,
                    n_comps=n_comps, body=body, lhand=hand_dict("lhand", "left"), rhand=hand_dict("rhand", "right"),
                    object={"params": {"transl": obj_t.astype(np.float32), "global_orient": obj_orient},
                            "object_mesh": f"tools/object_meshes/contact_meshes/{name}.ply"},
                    table=table, contact={"body": np.zeros((T, 10475), np.int8), "object": contact_obj})
        path = os.path.join(root, "grab", sbj, f"{name}_{intent}.npz")
        os.makedirs(os.path.dirname(path), exist_ok=True)
        np.savez_compressed(path, **data)
        if (count + 1) % 20 == 0 or count + 1 == len(plan):
            print(f"make_synthetic: {count + 1}/{len(plan)} sequences", flush=True)
    with open(os.path.join(root, "grasps.json"), "w") as fh:
        json.dump(labels, fh, indent=1, sort_keys=True)
    mark_stand_in(root, "data/make_synthetic.py")
    if args.trajectories:
        np.savez_compressed(args.trajectories, global_orient=np.concatenate(poses["global_orient"]),
                            transl=np.concatenate(poses["transl"]), offsets=np.array(poses["offsets"], np.int64),
                            grasp=np.array(poses["grasp"], np.int64), object=np.array(poses["object"], np.int64),
                            test=np.array(poses["test"], np.int64))
        print("wrote", args.trajectories)
    print("wrote", root)


if __name__ == "__main__":
    main()
