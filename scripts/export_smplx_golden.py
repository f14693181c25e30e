#!/usr/bin/env python3
"""smplx's own vertices for `manidext export --format npz` (issue 39), the golden files of
train/tests/it/export.rs (train/tests/fixtures/export_smplx/):

    scripts/export_smplx_golden.sh        # makes the npz files with the test, then runs this

For each exported npz in DIR: smplx.create(model_path, model_type="mano", is_rhand=...,
use_pca=False, flat_hand_mean=True, num_betas=10, dtype=float64, v_template=<side>_v_template
when the file has one) posed with the file's <side>_global_orient, <side>_hand_pose,
<side>_betas and <side>_transl, frame by frame; the golden npz holds those parameters and
<side>_vertices (T, 778, 3), NaN where the hand is absent. The model is the repository's
stand-in hand (data/hand_model, py2 pickles with chumpy-classed arrays), converted to the
chumpy-free npz smplx also reads (nothing of the pickle is executed: stand-in classes).
"""

import os
import sys
import tempfile

import numpy as np
import smplx
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
MODEL = os.path.join(HERE, "..", "data", "hand_model")
OUT = os.path.join(HERE, "..", "train", "tests", "fixtures", "export_smplx")


# the allow-list unpickler of the stand-in's chumpy-classed py2 pickles (nothing executed)
sys.path.insert(0, os.path.join(HERE, "..", "data"))
from make_correspondence_reference import _Stub, _Unpickler  # noqa: E402


def plain(value):
    """A chumpy Ch / Select or an old scipy csc matrix as a numpy array."""
    if not isinstance(value, _Stub):
        return np.asarray(value)
    d = value.__dict__
    if "x" in d:  # chumpy.ch.Ch
        return np.asarray(d["x"], dtype=np.float64)
    if "idxs" in d:  # chumpy.reordering.Select: a.ravel()[idxs] reshaped
        return plain(d["a"]).ravel()[np.asarray(d["idxs"]).ravel()].reshape(d["preferred_shape"])
    if "indptr" in d:  # scipy csc
        shape = d.get("_shape", d.get("shape"))
        dense = np.zeros(shape, dtype=np.float64)
        for col in range(shape[1]):
            for k in range(d["indptr"][col], d["indptr"][col + 1]):
                dense[d["indices"][k], col] = d["data"][k]
        return dense
    raise ValueError(f"unknown stand-in object with {sorted(d)}")


def convert(folder):
    for side in ("RIGHT", "LEFT"):
        with open(os.path.join(MODEL, f"MANO_{side}.pkl"), "rb") as f:
            model = _Unpickler(f, encoding="latin1").load()
        keys = ["v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table", "f",
                "hands_components", "hands_mean", "J"]
        np.savez(os.path.join(folder, f"MANO_{side}.npz"), **{k: plain(model[k]) for k in keys if k in model})


def main(src):
    os.makedirs(OUT, exist_ok=True)
    with tempfile.TemporaryDirectory() as models:
        # smplx.create(DIR, model_type="mano") reads DIR/mano/MANO_<SIDE>.<ext>
        os.makedirs(os.path.join(models, "mano"))
        convert(os.path.join(models, "mano"))
        for name in sorted(n for n in os.listdir(src) if n.endswith(".npz")):
            z = np.load(os.path.join(src, name))
            out = {}
            for side, right in (("left", False), ("right", True)):
                params = {k: z[f"{side}_{k}"] for k in ("global_orient", "hand_pose", "betas", "transl")}
                out.update({f"{side}_{k}": v for k, v in params.items()})
                extra = {}
                if f"{side}_v_template" in z:
                    extra["v_template"] = torch.tensor(z[f"{side}_v_template"], dtype=torch.float64)
                layer = smplx.create(models, model_type="mano", is_rhand=right, use_pca=False, flat_hand_mean=True,
                                     num_betas=10, dtype=torch.float64, ext="npz", **extra)
                present = z[f"{side}_present"].astype(bool)
                t = torch.tensor
                vertices = np.full((len(present), 778, 3), np.nan)
                if present.any():
                    with torch.no_grad():
                        posed = layer(betas=t(params["betas"][present]), global_orient=t(params["global_orient"][present]),
                                      hand_pose=t(params["hand_pose"][present]), transl=t(params["transl"][present]))
                    vertices[present] = posed.vertices.numpy()
                out[f"{side}_vertices"] = vertices
            np.savez_compressed(os.path.join(OUT, name), **out)
            print(f"{name}: smplx posed {sum(int(z[f'{s}_present'].sum()) for s in ('left', 'right'))} hands")


if __name__ == "__main__":
    main(sys.argv[1])
