#!/usr/bin/env python3
"""Independent reference values for the prep output contract (tests/it/contract.rs).

Part 1, from the raw sample files only (numpy, scipy, trimesh; nothing of manidext's):
for each sample sequence and two of its contact frames,
  - both hands' vertices in the object frame: the raw world hands posed by numpy_mano
    (ARCTIC: pose + hands_mean, its shape; GRAB: the personalised vtemp mesh, zero betas,
    fullpose; HOI4D/CAMS: transl = hand_trans - J0(beta)), mapped by the raw object pose;
  - the object's vertices in the object frame (articulation applied; HOI4D: the second
    part mapped into the base part's frame by the raw part poses);
  - the centre and radius of the object's minimum enclosing sphere, found by a convex
    program (scipy SLSQP) and made exact on its support set, then checked by the
    optimality criterion: every vertex inside, the centre in the convex hull of the
    support points (barycentric weights >= 0).
Written to data/output_reference.npz (np.savez_compressed). The same frames' raw world
hands (before the mapping) and the object-to-world pose (R row-major, t: v_world = R v + t)
go to data/output_reference_world.npz, for the world-frame prep (`frame = world`).

Part 2, given a prep output of data/configs/check.toml: the embedding's loss recomputed
from its stored values (hand_embedding.parquet, read by pyarrow) and exact geodesics of
the template from pygeodesic (an independent MMP implementation):
mean over pairs i != j of BCE(exp(-|E_i - E_j|), exp(-G^2 / 2 sigma^2)).
Written to data/embedding_reference.json with the embedding's hash.

    python3 -m venv /tmp/refvenv && /tmp/refvenv/bin/pip install numpy scipy trimesh pyarrow pygeodesic
    cargo run --release -- prep --config data/configs/check.toml
    /tmp/refvenv/bin/python data/make_output_reference.py out/check
"""

import io
import json
import os
import pickle
import sys
import zipfile

import numpy as np
import trimesh
from scipy.optimize import minimize
from scipy.spatial import ConvexHull, cKDTree

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import make_sample  # noqa: E402  (builds the stand-in hand model in memory; writes nothing)
from numpy_mano import rodrigues  # noqa: E402

SAMPLE = os.path.join(HERE, "sample")
MANO = make_sample.MANO
CONTACT = 0.005


# --- minimum enclosing sphere -----------------------------------------------------------
def circumsphere(points):
    """Smallest sphere through all of 1..4 points (centre in their affine hull)."""
    p0 = points[0]
    if len(points) == 1:
        return p0.copy()
    A = points[1:] - p0
    # centre = p0 + A^T x with |c - p_i|^2 equal: 2 A A^T x = |A_i|^2
    x = np.linalg.solve(2.0 * A @ A.T, (A * A).sum(axis=1))
    return p0 + A.T @ x


def barycentric(points, c):
    """Weights w >= 0?, sum 1, with sum w_i p_i = c (least squares)."""
    M = np.vstack([points.T, np.ones(len(points))])
    w, *_ = np.linalg.lstsq(M, np.append(c, 1.0), rcond=None)
    return w


def minimum_enclosing_sphere(v):
    hull = v[ConvexHull(v).vertices]
    c0 = hull.mean(axis=0)
    r0 = np.sqrt(((hull - c0) ** 2).sum(axis=1)).max()
    # min s + |c|^2  s.t.  |v|^2 - 2 v.c <= s   (then r^2 = s + |c|^2), in centimetres
    h = hull * 100.0
    sq = (h * h).sum(axis=1)
    x0 = np.append(c0 * 100.0, (r0 * 100.0) ** 2 - (c0 * 100.0) @ (c0 * 100.0))
    res = minimize(lambda x: x[3] + x[:3] @ x[:3], x0, jac=lambda x: np.append(2 * x[:3], 1.0), method="SLSQP",
                   constraints=[{"type": "ineq", "fun": lambda x: x[3] - sq + 2 * h @ x[:3],
                                 "jac": lambda x: np.column_stack([2 * h, np.ones(len(h))])}],
                   options={"ftol": 1e-14, "maxiter": 500})
    c = res.x[:3] / 100.0
    d = np.sqrt(((hull - c) ** 2).sum(axis=1))
    # exact on the support set: the smallest subset (by distance order) whose circumsphere
    # encloses everything and holds its centre inside the subset's hull
    order = np.argsort(-d)
    candidates = order[: min(12, len(order))]
    from itertools import combinations
    best = None
    for k in (2, 3, 4):
        for subset in combinations(candidates, k):
            pts = hull[list(subset)]
            try:
                centre = circumsphere(pts)
            except np.linalg.LinAlgError:
                continue
            radius = np.sqrt(((pts - centre) ** 2).sum(axis=1)).max()
            if np.sqrt(((v - centre) ** 2).sum(axis=1)).max() > radius * (1 + 1e-12) + 1e-15:
                continue
            w = barycentric(pts, centre)
            if w.min() < -1e-9:
                continue
            if best is None or radius < best[1]:
                best = (centre, radius, pts, w)
        if best is not None:
            break
    assert best is not None, "no support set found"
    centre, radius, pts, w = best
    assert abs(radius - d.max()) < 1e-6, f"SLSQP and the support set disagree: {radius} vs {d.max()}"
    # the criterion, checked: all inside, centre in the hull of the points on the sphere
    assert np.sqrt(((v - centre) ** 2).sum(axis=1)).max() <= radius * (1 + 1e-12) + 1e-15
    assert w.min() >= -1e-9 and abs(w.sum() - 1) < 1e-9 and np.abs(w @ pts - centre).max() < 1e-12
    return centre, radius


# --- raw readers ---------------------------------------------------------------------------
def load_mesh(path):
    return np.asarray(trimesh.load(path, process=False).vertices, dtype=np.float64)


def torch_load(path):
    """A torch.save zip read with pickle: tensors become numpy arrays, nothing else runs
    than the trimesh and numpy classes the file names."""
    z = zipfile.ZipFile(path)
    pkl = [n for n in z.namelist() if n.endswith("/data.pkl")][0]
    prefix = pkl[: -len("data.pkl")]
    dtypes = {"FloatStorage": np.float32, "DoubleStorage": np.float64, "LongStorage": np.int64,
              "IntStorage": np.int32}

    def rebuild(storage, offset, size, stride, *_):
        item = storage.itemsize
        return np.lib.stride_tricks.as_strided(storage[offset:], shape=size,
                                               strides=[s * item for s in stride]).copy()

    class Unpickler(pickle.Unpickler):
        def find_class(self, module, name):
            if module == "torch._utils" and name == "_rebuild_tensor_v2":
                return rebuild
            if module == "torch":
                return name
            return super().find_class(module, name)

        def persistent_load(self, pid):
            _, cls, key, _, _ = pid
            return np.frombuffer(z.read(f"{prefix}data/{key}"), dtype=np.dtype(dtypes[cls]).newbyteorder("<"))

    return Unpickler(io.BytesIO(z.read(pkl))).load()


# --- the sequences -------------------------------------------------------------------------
def arctic():
    root = os.path.join(SAMPLE, "arctic_data", "data")
    for subject in sorted(os.listdir(os.path.join(root, "raw_seqs"))):
        folder = os.path.join(root, "raw_seqs", subject)
        for name in sorted(f for f in os.listdir(folder) if f.endswith(".mano.npy")):
            stem = name[: -len(".mano.npy")]
            mano = np.load(os.path.join(folder, name), allow_pickle=True).item()
            obj = np.load(os.path.join(folder, f"{stem}.object.npy")).astype(np.float64)
            objname = stem.split("_")[0]
            tpl = load_mesh(os.path.join(root, "meta", "object_vtemplates", objname, "mesh.obj")) / 1000.0
            labels = np.array(json.load(open(os.path.join(root, "meta", "object_vtemplates", objname, "parts.json"))))

            def frame(k, mano=mano, obj=obj, tpl=tpl, labels=labels):
                R, t = rodrigues(obj[k, 1:4]), obj[k, 4:7] / 1000.0
                hands = []
                for side in ("left", "right"):
                    m = {key: np.asarray(v, dtype=np.float64) for key, v in mano[side].items()}
                    shape = m["shape"] if m["shape"].ndim == 1 else m["shape"][k]
                    v, _ = MANO[side].forward(shape, m["rot"][k], m["pose"][k] + MANO[side].hands_mean,
                                              m["trans"][k], True)
                    hands.append(v)
                v = tpl.copy()
                art = labels == 0
                v[art] = v[art] @ rodrigues([0, 0, -obj[k, 0]]).T
                return np.stack(hands), v, R, t

            yield f"arctic/{subject}/{stem}", len(obj), 1, frame


def grab():
    root = os.path.join(SAMPLE, "grab")
    for subject in sorted(os.listdir(os.path.join(root, "grab"))):
        folder = os.path.join(root, "grab", subject)
        for name in sorted(os.listdir(folder)):
            data = np.load(os.path.join(folder, name), allow_pickle=True)
            item = {k: data[k].item() if data[k].dtype == object else data[k] for k in data.files}
            T = int(item["n_frames"])
            o = item["object"]
            mesh = load_mesh(os.path.join(root, o["object_mesh"]))
            hands_in = {}
            for side, key in (("left", "lhand"), ("right", "rhand")):
                p = {k: np.asarray(v, dtype=np.float64) for k, v in item[key]["params"].items()}
                vt = load_mesh(os.path.join(root, item[key]["vtemp"]))
                hands_in[side] = (p, make_sample.numpy_mano.Mano(
                    make_sample.left_model if side == "left" else make_sample.right_model,
                    make_sample.standin_hand.PARENTS, make_sample.TIPS, v_template=vt))

            def frame(k, o=o, mesh=mesh, hands_in=hands_in):
                # GRAB's row-vector convention: v_world = v @ R(global_orient) + transl
                Rg = rodrigues(np.asarray(o["params"]["global_orient"][k], dtype=np.float64))
                t = np.asarray(o["params"]["transl"][k], dtype=np.float64)
                hands = []
                for side in ("left", "right"):
                    p, mano = hands_in[side]
                    v, _ = mano.forward(np.zeros(10), p["global_orient"][k], p["fullpose"][k], p["transl"][k], True)
                    hands.append(v)
                # v_world = v_object @ Rg + t: the object-to-world rotation is Rg^T
                return np.stack(hands), mesh, Rg.T, t

            yield f"grab/{subject}/{name[:-4]}", T, 4, frame


def hoi4d():
    meta = torch_load(os.path.join(SAMPLE, "hoi4d", "pliers_meta.torch"))
    for key in sorted(meta):
        d = meta[key]["data"]
        T = int(d["length"])
        theta = np.asarray(d["hand_theta"], dtype=np.float64)
        trans = np.asarray(d["hand_trans"], dtype=np.float64)
        beta = np.asarray(d["beta_mano"], dtype=np.float64)
        parts = [d["obj"][p] for p in (0, 1)]
        meshes = [np.asarray(p["obj_mesh"].vertices, dtype=np.float64) for p in parts]
        rots = [np.asarray(np.stack(p["obj_rot"]) if isinstance(p["obj_rot"], list) else p["obj_rot"], np.float64)
                for p in parts]
        transs = [np.asarray(np.stack(p["obj_trans"]) if isinstance(p["obj_trans"], list) else p["obj_trans"],
                             np.float64) for p in parts]

        def frame(k, theta=theta, trans=trans, beta=beta, meshes=meshes, rots=rots, transs=transs):
            R0, t0 = rots[0][k], transs[0][k]
            transl = trans[k] - MANO["right"].rest_joints(beta)[0]
            v, _ = MANO["right"].forward(beta, theta[k, :3], theta[k, 3:], transl, True)
            second = (meshes[1] @ rots[1][k].T + transs[1][k] - t0) @ R0
            return np.stack([np.full_like(v, np.nan), v]), np.vstack([meshes[0], second]), R0, t0

        video = key[:-3] if key.endswith(".pt") else key
        yield f"hoi4d/{video.split('_')[1]}/{video}", T, 1, frame


def object_frame(frame):
    """A frame function's hands mapped into the object frame: v_object = R^T (v_world - t)."""
    def mapped(k):
        world, obj, R, t = frame(k)
        return (world - t) @ R, obj
    return mapped


def main():
    arrays = {}
    world = {}
    index = []
    for source in (arctic(), grab(), hoi4d()):
        for seq_id, T, step, in_world in source:
            frame = object_frame(in_world)
            kept = range(0, T, step)
            contact = []
            for k in kept:
                hands, obj = frame(k)
                tree = cKDTree(obj)
                d = [tree.query(h)[0].min() for h in hands if not np.isnan(h).any()]
                if min(d) < CONTACT:
                    contact.append(k)
            assert contact, seq_id
            for k in sorted({contact[0], contact[len(contact) // 2]}):
                hands, obj = frame(k)
                centre, radius = minimum_enclosing_sphere(obj)
                tag = f"{len(index)}"
                arrays[f"hands_{tag}"] = hands
                arrays[f"object_{tag}"] = obj
                arrays[f"sphere_{tag}"] = np.append(centre, radius)
                world_hands, _, R, t = in_world(k)
                world[f"hands_{tag}"] = world_hands
                world[f"pose_{tag}"] = np.append(R.reshape(9), t)
                index.append(f"{seq_id}|{k}")
                print(f"{seq_id} source frame {k}: sphere radius {radius:.6f} m, {len(obj)} object vertices")
    arrays["index"] = np.array(index)
    np.savez_compressed(os.path.join(HERE, "output_reference.npz"), **arrays)
    print("wrote data/output_reference.npz:", len(index), "frames")
    world["index"] = arrays["index"]
    np.savez_compressed(os.path.join(HERE, "output_reference_world.npz"), **world)
    print("wrote data/output_reference_world.npz: the same frames' raw world hands and object poses")
    if len(sys.argv) > 1:
        embedding_reference(sys.argv[1])


def embedding_reference(out):
    import pyarrow.parquet as pq
    import pygeodesic.geodesic as geodesic
    path = os.path.join(out, "hand_embedding.parquet")
    table = pq.read_table(path)
    meta = {k.decode(): v.decode() for k, v in (pq.ParquetFile(path).metadata.metadata or {}).items()}
    config = json.loads(meta["manidext.embedding.config"])
    E = np.asarray(table.column("embedding").to_pylist(), dtype=np.float32).astype(np.float64)
    vertices = make_sample.right_model["v_template"]
    faces = np.asarray(make_sample.right_model["f"], dtype=np.int32)
    algorithm = geodesic.PyGeodesicAlgorithmExact(vertices, faces)
    n = len(vertices)
    G = np.stack([algorithm.geodesicDistances(np.array([i]), None)[0] for i in range(n)])
    G = 0.5 * (G + G.T)
    target = np.exp(-G ** 2 / (2 * config["sigma"] ** 2))
    diff = E[:, None, :] - E[None, :, :]
    dist = np.sqrt((diff ** 2).sum(axis=2))
    # BCE with p = exp(-d): -log p = d, log(1 - p) = log(-expm1(-d))
    with np.errstate(divide="ignore"):
        log1mp = np.maximum(np.log(-np.expm1(-dist)), -100.0)  # clamped like torch's BCE
    bce = -(target * -dist + (1 - target) * log1mp)
    off = ~np.eye(n, dtype=bool)
    loss = float(bce[off].mean())
    ref = {"embedding_hash": meta["manidext.embedding_hash"], "config": config, "bce": loss,
           "final_loss_stored": float(meta["manidext.embedding.final_loss"]),
           "geodesics": "pygeodesic exact, all pairs, symmetrised"}
    with open(os.path.join(HERE, "embedding_reference.json"), "w") as fh:
        json.dump(ref, fh, indent=1, sort_keys=True)
    print(f"embedding BCE (numpy, pygeodesic) {loss:.9e}, stored final_loss {ref['final_loss_stored']:.9e}")


if __name__ == "__main__":
    main()
