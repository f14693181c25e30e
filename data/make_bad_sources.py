#!/usr/bin/env python3
"""Writes broken GRAB and HOI4D (CAMS) datasets for the bad-input tests, into
pipeline/tests/fixtures/bad_sources/. Each case is a small dataset root in the real
layout, written with numpy (GRAB: the sample's npz loaded with numpy, one field
corrupted, saved again with np.savez_compressed) and with writers.torch_save plus real
trimesh objects (HOI4D), so that the readers meet files as the real writers make them.

    pip install numpy trimesh
    python3 data/make_bad_sources.py

The file `cases.json` beside them says, per case, which file and field the error must
name. Also writes pipeline/tests/fixtures/hoi4d_lists/: one good HOI4D sequence twice, its
part poses stacked and as lists of per-frame tensors.
"""

import json
import os
import shutil
import sys

import numpy as np
import trimesh

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from numpy_mano import rodrigues  # noqa: E402
from writers import mark_stand_in, tensor, torch_save  # noqa: E402

OUT = os.path.join(HERE, "..", "pipeline", "tests", "fixtures", "bad_sources")
GRAB = os.path.join(HERE, "sample", "grab")
SEQ = "s1/cubesmall_lift.npz"


def grab_root():
    """One GRAB root (the sample's s1 templates and cube mesh) for every broken sequence."""
    root = os.path.join(OUT, "grab")
    for rel in ("tools/subject_meshes/male/s1_rhand.ply", "tools/subject_meshes/male/s1_lhand.ply",
                "tools/subject_meshes/male/s1_rhand_betas.npy", "tools/subject_meshes/male/s1_lhand_betas.npy",
                "tools/object_meshes/contact_meshes/cubesmall.ply"):
        os.makedirs(os.path.dirname(os.path.join(root, rel)), exist_ok=True)
        shutil.copyfile(os.path.join(GRAB, rel), os.path.join(root, rel))
    return root


def grab_case(root, name, edit):
    """The sample's s1/cubesmall_lift with `edit` applied, saved as s1/<name>.npz."""
    with np.load(os.path.join(GRAB, "grab", SEQ), allow_pickle=True) as f:
        data = {k: f[k] for k in f.files}
    # members are 0-d arrays; the dicts come out as 0-d object arrays
    data = {k: (v.item() if v.dtype == object else v) for k, v in data.items()}
    edit(data)
    os.makedirs(os.path.join(root, "grab", "s1"), exist_ok=True)
    np.savez_compressed(os.path.join(root, "grab", "s1", name + ".npz"), **data)


def pca_disagrees(data):
    full = data["rhand"]["params"]["fullpose"].copy()
    full[17, 4] += 0.05  # 0.05 rad off at frame 17
    data["rhand"]["params"]["fullpose"] = full


def nan_transl(data):
    t = data["object"]["params"]["transl"].copy()
    t[30, 1] = np.nan
    data["object"]["params"]["transl"] = t


def short_pose(data):
    data["lhand"]["params"]["hand_pose"] = data["lhand"]["params"]["hand_pose"][:-3]


def missing_mesh(data):
    data["obj_name"] = np.array("missingobj")
    data["object"]["object_mesh"] = "tools/object_meshes/contact_meshes/missingobj.ply"


def contact_width(data):
    data["contact"]["object"] = data["contact"]["object"][:, :-1]


# --- HOI4D ------------------------------------------------------------------------------
def hoi4d_sequence(fault, storages, as_lists=False):
    T = 12
    rng = np.random.default_rng(7)
    box = trimesh.creation.box(extents=[0.1, 0.02, 0.05])
    theta = rng.normal(scale=0.2, size=(T, 48)).astype(np.float32)
    trans = np.tile(np.array([0.1, 0.3, 0.5], np.float32), (T, 1))
    rot0 = np.array([rodrigues([0.1 * k / T, 0.0, 0.2]) for k in range(T)], np.float32)
    t0 = np.tile(np.array([0.1, 0.3, 0.45], np.float32), (T, 1))
    rot1 = np.array([rot0[k] @ rodrigues([0.0, 0.0, 0.02 * k]) for k in range(T)], np.float32)
    parts = {0: {"obj_mesh": box, "obj_rot": rot0, "obj_trans": t0},
             1: {"obj_mesh": box.copy(), "obj_rot": rot1, "obj_trans": t0.copy()}}
    data = {"length": T, "hand_theta": theta, "hand_trans": trans,
            "beta_mano": np.zeros(10, np.float32), "obj": parts, "global_rot": None, "global_trans": None}
    if fault == "nan_rotation":
        parts[1]["obj_rot"] = parts[1]["obj_rot"].copy()
        parts[1]["obj_rot"][5, 0, 0] = np.nan
    elif fault == "theta_shape":
        data["hand_theta"] = theta[:, :45]
    elif fault == "missing_part":
        del parts[1]
    elif fault == "length":
        data["length"] = T + 4
    for p in parts.values():
        if as_lists:  # per-frame tensors in lists, as CAMS' synthesizer also accepts
            p["obj_rot"] = [tensor(r, storages) for r in p["obj_rot"]]
            p["obj_trans"] = [tensor(t, storages) for t in p["obj_trans"]]
        else:
            p["obj_rot"] = tensor(p["obj_rot"], storages)
            p["obj_trans"] = tensor(p["obj_trans"], storages)
    data["hand_theta"] = tensor(data["hand_theta"], storages)
    data["hand_trans"] = tensor(data["hand_trans"], storages)
    data["beta_mano"] = tensor(data["beta_mano"], storages)
    return {"data": data}


def main():
    if os.path.isdir(OUT):
        shutil.rmtree(OUT)
    cases = {}
    root = grab_root()
    for name, edit, field in (("cubesmall_pca_1", pca_disagrees, "rhand.params.hand_pose and fullpose disagree at frame 17"),
                              ("cubesmall_nan_1", nan_transl, "object.params.transl"),
                              ("cubesmall_short_1", short_pose, "lhand.params.hand_pose"),
                              ("missingobj_lift_1", missing_mesh, "missingobj.ply"),
                              ("cubesmall_width_1", contact_width, "contact.object")):
        grab_case(root, name, edit)
        cases[f"grab/s1/{name}"] = {"file": f"{name}.npz", "field": field}
    storages = []
    meta = {}
    for n, (fault, field) in enumerate((("nan_rotation", "obj_rot"), ("theta_shape", "hand_theta"),
                                        ("missing_part", "key 1"), ("length", "length"))):
        video = f"ZY2021080000{n}_H2_C11_N1{n}_S100_s01_T2_00"
        meta[video + ".pt"] = hoi4d_sequence(fault, storages)
        cases[f"hoi4d/H2/{video}"] = {"file": "pliers_meta.torch", "field": field}
    os.makedirs(os.path.join(OUT, "hoi4d"), exist_ok=True)
    torch_save(meta, os.path.join(OUT, "hoi4d", "pliers_meta.torch"), storages)
    with open(os.path.join(OUT, "cases.json"), "w") as fh:
        json.dump(cases, fh, indent=1, sort_keys=True)
    # a good sequence twice: part poses stacked, and as lists of per-frame tensors
    storages = []
    meta = {"ZY20210800020_H2_C11_N20_S100_s01_T2_00.pt": hoi4d_sequence(None, storages),
            "ZY20210800021_H2_C11_N21_S100_s01_T2_00.pt": hoi4d_sequence(None, storages, as_lists=True)}
    lists = os.path.join(OUT, "..", "hoi4d_lists")
    os.makedirs(lists, exist_ok=True)
    torch_save(meta, os.path.join(lists, "pliers_meta.torch"), storages)
    for r in (root, os.path.join(OUT, "hoi4d"), lists):
        mark_stand_in(r, "data/make_bad_sources.py")


if __name__ == "__main__":
    main()
