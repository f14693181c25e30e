#!/usr/bin/env python3
"""Writes the reader fixtures in pipeline/tests/fixtures/ with the real writers.

Every file here is produced by numpy, pickle, scipy or zipfile, never by manidext, so
that the Rust readers are tested against bytes they did not write themselves. Facts the
tests check (values, shapes, dtypes, posed MANO vertices from a numpy LBS written from
smplx's lbs.py) go to expected.json beside the files.

Run (not needed to build or test; the outputs are committed):
    pip install numpy scipy
    python3 data/make_fixtures.py

Two files are written with stand-ins, said here plainly:
  * torch_layout.pt: the torch.save zip layout (archive/data.pkl protocol 2 with
    persistent ids ('storage', torch.FloatStorage, key, 'cpu', numel), archive/data/<key>,
    archive/version, archive/byteorder) written with pickle + zipfile, because torch
    itself (a very large wheel) is not installed here. Stand-in classes named
    torch.FloatStorage etc. and torch._utils._rebuild_tensor_v2 make pickle emit the
    same globals torch does.
  * mano_py2.pkl: a py2-style pickle. Python 3's pickle writes str as BINUNICODE; py2
    wrote BINSTRING. A pure-Python Pickler subclass writes str and bytes as py2 did
    (BINSTRING/SHORT_BINSTRING, latin1), module names go through fix_imports
    (copy_reg, __builtin__), and stand-in classes named chumpy.ch.Ch,
    chumpy.reordering.Select and scipy.sparse.csc.csc_matrix carry the globals and
    __dict__ layouts of the originals.
"""

import collections
import json
import os
import pickle
import struct
import sys
import zipfile

import numpy as np
import scipy.sparse

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from writers import Storage, Tensor, mano_py2_layout, py2_dump, stand_in_class, torch_save  # noqa: E402
import numpy_mano  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "pipeline", "tests", "fixtures")
expected = {}


def path(*parts):
    p = os.path.join(OUT, *parts)
    os.makedirs(os.path.dirname(p), exist_ok=True)
    return p


def listify(a):
    return np.asarray(a).tolist()


# --- .npy: every plain dtype, both byte orders, C and Fortran order -------------------
DTYPES = ["<f2", "<f4", ">f4", "<f8", ">f8", "|i1", "<i2", ">i2", "<i4", ">i4", "<i8", ">i8",
          "|u1", "<u2", ">u2", "<u4", ">u4", "<u8", ">u8", "|b1"]
npy_facts = []
for descr in DTYPES:
    for order in ("C", "F"):
        base = np.array([[0, 1, 2], [3, 4, 5]], dtype=np.float64) - (2 if descr[1] in "if" else 0)
        if descr == "|b1":
            a = np.array([[True, False, True], [False, False, True]])
        else:
            a = (base * (1.5 if descr[1] == "f" else 1)).astype(descr)
        a = np.asfortranarray(a) if order == "F" else np.ascontiguousarray(a)
        name = f"npy/{descr.replace('<', 'le_').replace('>', 'be_').replace('|', 'na_')}_{order}.npy"
        np.save(path(name), a)
        npy_facts.append({"file": name, "descr": a.dtype.str, "shape": list(a.shape), "fortran": order == "F",
                          "values": [float(x) for x in a.ravel(order="C")]})
# strings, 0-d, empty, 3-d Fortran, npy format versions 2 and 3
strings = {
    "npy/unicode.npy": np.array(["wrist", "índex", "ünicode", ""], dtype="<U7"),
    "npy/unicode_be.npy": np.array(["ab", "c"], dtype=">U2"),
    "npy/bytes.npy": np.array([b"ab", b"c", b""], dtype="|S3"),
}
for name, a in strings.items():
    np.save(path(name), a)
expected["strings"] = {k: [x.decode() if isinstance(x, bytes) else x for x in v.tolist()] for k, v in strings.items()}
np.save(path("npy/scalar_0d.npy"), np.array(2.5))
np.save(path("npy/empty.npy"), np.zeros((0, 3), dtype="<f4"))
cube = np.asfortranarray(np.arange(24, dtype="<i8").reshape(2, 3, 4))
np.save(path("npy/fortran_3d.npy"), cube)
expected["fortran_3d"] = [int(x) for x in cube.ravel(order="C")]
for version in [(2, 0), (3, 0)]:
    with open(path(f"npy/version_{version[0]}.npy"), "wb") as f:
        np.lib.format.write_array(f, np.arange(5, dtype="<f8"), version=version)
expected["npy"] = npy_facts

# --- |O object arrays -----------------------------------------------------------------
seq = {"right": {"rot": np.zeros((4, 3), np.float32), "pose": np.ones((4, 45), np.float32) * 0.25,
                 "trans": np.arange(12, dtype=np.float64).reshape(4, 3) / 10, "shape": np.zeros(10, np.float32),
                 "fitting_err": np.zeros(4, np.float32)},
       "left": {"rot": np.zeros((4, 3), np.float32), "pose": np.zeros((4, 44), np.int32)}}
np.save(path("npy/object_dict.npy"), np.array(seq, dtype=object), allow_pickle=True)
mixed = np.empty(3, dtype=object)
mixed[0], mixed[1], mixed[2] = "text", 7, np.arange(3, dtype="<i4")
np.save(path("npy/object_1d.npy"), mixed, allow_pickle=True)

# --- .npz stored and deflated, with pickled dict members (GRAB style) -------------------
npz_members = dict(framerate=np.array(120.0), n_comps=np.array(24), gender="male",
                   rhand={"params": {"transl": np.arange(6, dtype=np.float64).reshape(2, 3)}, "vtemp": "tools/x.ply"},
                   table=np.arange(6, dtype=np.float32).reshape(3, 2))
np.savez(path("npz/stored.npz"), **npz_members)
np.savez_compressed(path("npz/deflated.npz"), **npz_members)
with zipfile.ZipFile(path("npz/stored.npz")) as z:
    expected["npz_stored_methods"] = sorted({i.compress_type for i in z.infolist()})
with zipfile.ZipFile(path("npz/deflated.npz")) as z:
    expected["npz_deflated_methods"] = sorted({i.compress_type for i in z.infolist()})


# --- pickles, protocols 2, 3, 4, 5 --------------------------------------------------------
Thing = stand_in_class("fixtures", "Thing")
thing = Thing()
thing.name, thing.values = "thing", [1, 2, 3]
big_positive, big_negative = 2 ** 100 + 7, -(2 ** 70)
tree = collections.OrderedDict()
tree["none"] = None
tree["flags"] = (True, False)
tree["int"] = -123456789
tree["big"] = [big_positive, big_negative]
tree["float"] = 0.1
tree["bytes"] = b"\x00\xffraw"
tree["str"] = "héllo wörld"
tree["set"] = {1, 2, 3}
tree["frozenset"] = frozenset({"a"})
tree["ordered"] = collections.OrderedDict([("b", 1), ("a", 2)])
tree["f4"] = np.arange(6, dtype="<f4").reshape(2, 3) / 4
tree["f8_fortran"] = np.asfortranarray(np.arange(6, dtype="<f8").reshape(2, 3))
tree["i8_be"] = np.arange(3, dtype=">i8")
tree["scalar_f8"] = np.float64(1.5)
tree["scalar_i4"] = np.int32(-7)
tree["csc"] = scipy.sparse.csc_matrix(np.array([[1.0, 0, 2], [0, 0, 3], [4, 5, 0]]))
tree["shared"] = [tree["f4"], tree["f4"]]
tree["object"] = thing
for protocol in (2, 3, 4, 5):
    with open(path(f"pickle/tree_p{protocol}.pkl"), "wb") as f:
        pickle.dump(tree, f, protocol=protocol)
expected["tree"] = {"int": tree["int"], "big": [str(big_positive), str(big_negative)], "float": tree["float"],
                    "str": tree["str"], "f4": listify(tree["f4"].ravel()), "f8_fortran": listify(tree["f8_fortran"].ravel()),
                    "i8_be": listify(tree["i8_be"]), "csc_dense": listify(tree["csc"].toarray().ravel()),
                    "csc_class": type(tree["csc"]).__module__ + "." + type(tree["csc"]).__name__}
# copyreg._reconstructor (what object.__reduce_ex__ gives below protocol 2) and REDUCE of
# an allowed class with arguments
Old = stand_in_class("fixtures", "Old")
old = Old()
old.kind = "reconstructed"
Called = stand_in_class("fixtures", "Called")
Called.__reduce__ = lambda self: (Called, (1, "two"), {"extra": 3.5})
with open(path("pickle/reconstructor_p1.pkl"), "wb") as f:
    pickle.dump({"old": old}, f, protocol=1)
with open(path("pickle/reconstructor_p2.pkl"), "wb") as f:
    pickle.dump({"called": Called.__new__(Called)}, f, protocol=2)
with open(path("pickle/unknown_global.pkl"), "wb") as f:
    pickle.dump({"ok": 1, "bad": os.system}, f, protocol=2)


# --- a MANO-structured model, saved three ways, plus posed vertices from numpy LBS ------
rng = np.random.default_rng(20261212)
V, NB = 60, 10
PARENTS = [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]
v_template = rng.normal(scale=0.03, size=(V, 3))
shapedirs = rng.normal(scale=0.002, size=(V, 3, NB))
posedirs = rng.normal(scale=0.001, size=(V, 3, 135))
j_dense = np.zeros((16, V))
for j in range(16):
    idx = rng.choice(V, size=6, replace=False)
    w = rng.uniform(0.5, 1.0, size=6)
    j_dense[j, idx] = w / w.sum()
J_regressor = scipy.sparse.csc_matrix(j_dense)
weights = rng.uniform(size=(V, 16)) ** 4
weights /= weights.sum(axis=1, keepdims=True)
kintree = np.asfortranarray(np.array([[4294967295] + PARENTS[1:], list(range(16))], dtype=np.int64))
q, _ = np.linalg.qr(rng.normal(size=(45, 45)))
hands_components = q.T.copy()
hands_mean = rng.normal(scale=0.2, size=45)
faces = np.array([[i, (i + 1) % V, (i + 2) % V] for i in range(0, V - 2, 2)], dtype=np.uint32)
tips = [5, 10, 15, 20, 25]


mano = numpy_mano.Mano({"v_template": v_template, "shapedirs": shapedirs, "posedirs": posedirs, "J_regressor": j_dense,
                        "weights": weights, "hands_components": hands_components, "hands_mean": hands_mean}, PARENTS, tips)


def lbs(betas, global_orient, hand_pose, transl, flat_hand_mean, n_comps=None):
    """smplx.lbs for MANO, in numpy (float64): see numpy_mano.py."""
    return mano.forward(betas, global_orient, hand_pose, transl, flat_hand_mean, n_comps)


cases = []
for k in range(4):
    betas = rng.normal(size=NB)
    go = rng.normal(scale=0.8, size=3)
    transl = rng.normal(scale=0.1, size=3)
    flat = bool(k % 2)
    if k == 3:
        pca = rng.normal(size=12)
        verts, joints = lbs(betas, go, pca, transl, flat, n_comps=12)
        cases.append({"betas": betas.tolist(), "global_orient": go.tolist(), "pca": pca.tolist(), "n_comps": 12,
                      "transl": transl.tolist(), "flat_hand_mean": flat, "vertices": verts.tolist(), "joints": joints.tolist()})
    else:
        pose = rng.normal(scale=0.5, size=45)
        verts, joints = lbs(betas, go, pose, transl, flat)
        cases.append({"betas": betas.tolist(), "global_orient": go.tolist(), "hand_pose": pose.tolist(),
                      "transl": transl.tolist(), "flat_hand_mean": flat, "vertices": verts.tolist(), "joints": joints.tolist()})
expected["mano"] = {"vertices": V, "tips": tips, "cases": cases, "v_template": v_template.tolist(),
                    "J": (j_dense @ v_template).tolist()}

plain = {"v_template": v_template, "f": faces, "shapedirs": shapedirs, "posedirs": posedirs,
         "J_regressor": J_regressor, "weights": weights, "kintree_table": kintree,
         "hands_components": hands_components, "hands_mean": hands_mean, "bs_style": "lbs", "bs_type": "lrotmin"}
# chumpy-free conversion: plain arrays, numpy 2 module names, protocol 4; extra keys ignored.
with open(path("mano/mano_plain.pkl"), "wb") as f:
    pickle.dump(dict(plain, pose=np.zeros(48), betas=np.zeros(10), trans=np.zeros(3)), f, protocol=4)
npz_model = {k: v for k, v in plain.items() if k not in ("J_regressor", "bs_style", "bs_type")}
npz_model["J_regressor"] = j_dense
np.savez(path("mano/mano.npz"), **npz_model)

# py2-style: chumpy Ch/Select, scipy.sparse.csc path, BINSTRING strings, copy_reg/__builtin__.
py2_model = mano_py2_layout(plain, rng)
py2_dump(py2_model, path("mano/mano_py2.pkl"))
py2_dump({"name": "caf\xe9", "data": np.arange(4, dtype="<f4")}, path("pickle/py2_strings.pkl"))
expected["py2_strings"] = {"name": "caf\xe9", "data": [0.0, 1.0, 2.0, 3.0]}


# --- torch.save layout ----------------------------------------------------------------------
s0 = Storage("0", np.arange(12, dtype=np.float32) * 0.5)
s1 = Storage("1", np.arange(5, dtype=np.int64) - 2)
s2 = Storage("2", np.linspace(0, 1, 6))
obj_meta = {"ZY2021_C11_N08_T4": {"data": {"length": 3, "hand_theta": Tensor(s0, 0, (3, 4), (4, 1)),
                                           "transposed": Tensor(s0, 0, (4, 3), (1, 4)),
                                           "offset_view": Tensor(s0, 2, (2, 3), (3, 1)),
                                           "ints": Tensor(s1, 0, (5,), (1,)),
                                           "doubles": Tensor(s2, 1, (5,), (1,)),
                                           "name": "pliers", "global_rot": None}}}
torch_save(obj_meta, path("torch/torch_layout.pt"), [s0, s1, s2])
full = s0.array
expected["torch"] = {"hand_theta": listify(full.reshape(3, 4).ravel()),
                     "transposed": listify(full[:12].reshape(3, 4).T.ravel()),
                     "offset_view": listify(full[2:8].reshape(2, 3).ravel()),
                     "ints": listify(s1.array), "doubles": listify(s2.array[1:6])}


# --- meshes ---------------------------------------------------------------------------------
tet_v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0.25, 0.25, 0.25]], dtype=np.float64)
tet_f = [[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]]
with open(path("mesh/quad.obj"), "w") as f:
    f.write("# written by make_fixtures.py\nmtllib none.mtl\no quad\n")
    for v in tet_v:
        f.write("v %.6f %.6f %.6f\n" % tuple(v))
    f.write("vt 0 0\nvn 0 0 1\n")
    f.write("f 1/1/1 3/1/1 2/1/1\nf -5 -4 -2\nf 2 3 4 5\n")
expected["obj"] = {"vertices": tet_v.tolist(), "faces": [[0, 2, 1], [0, 1, 3], [1, 2, 3], [1, 3, 4]]}


def write_ply(name, fmt):
    header = ["ply", f"format {fmt} 1.0", "comment made by make_fixtures.py", f"element vertex {len(tet_v)}",
              "property float x", "property float y", "property float z", "property uchar red",
              f"element face {len(tet_f)}", "property list uchar int vertex_indices",
              "element edge 1", "property int vertex1", "property int vertex2", "end_header"]
    with open(path(name), "wb") as f:
        f.write(("\n".join(header) + "\n").encode())
        if fmt == "ascii":
            for v in tet_v:
                f.write(("%r %r %r 200\n" % tuple(float(np.float32(c)) for c in v)).encode())
            for face in tet_f:
                f.write(("3 %d %d %d\n" % tuple(face)).encode())
            f.write(b"0 1\n")
        else:
            e = "<" if fmt == "binary_little_endian" else ">"
            for v in tet_v:
                f.write(struct.pack(e + "fffB", *v, 200))
            for face in tet_f:
                f.write(struct.pack(e + "Biii", 3, *face))
            f.write(struct.pack(e + "ii", 0, 1))


write_ply("mesh/tet_ascii.ply", "ascii")
write_ply("mesh/tet_le.ply", "binary_little_endian")
write_ply("mesh/tet_be.ply", "binary_big_endian")
expected["ply"] = {"vertices": tet_v.astype(np.float32).astype(np.float64).tolist(), "faces": tet_f}

with open(path("expected.json"), "w") as f:
    json.dump(expected, f, indent=1, sort_keys=True)
    f.write("\n")
print("wrote fixtures to", OUT)
