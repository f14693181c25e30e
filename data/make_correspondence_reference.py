#!/usr/bin/env python3
"""The Tab. 3 hand representations of the stand-in hand, from numpy alone, for the Rust
tests of `correspondence = "parts" | "vertex"` (pipeline/tests/it/correspondence.rs):

- parts: MANO joint of each vertex's largest skinning weight (numpy's argmax: the first
  maximum, i.e. the lowest joint on ties), read from data/hand_model/MANO_RIGHT.pkl as
  released (chumpy-classed arrays, unpickled with stand-in classes; nothing executed);
- vertex: (v_template - mean(v_template)) / 0.01 m for 12 seeded vertices.

    pip install numpy
    python3 data/make_correspondence_reference.py
"""

import json
import os
import pickle

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


class _Stub:
    """Receives the state of chumpy.ch.Ch, chumpy.reordering.Select, scipy csc."""

    def __setstate__(self, state):
        self.__dict__.update(state)


class _Unpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if module.startswith("chumpy") or module.startswith("scipy"):
            return _Stub
        if module in ("numpy.core.multiarray", "numpy._core.multiarray") and name == "_reconstruct":
            return getattr(np, "_core", None).multiarray._reconstruct if hasattr(np, "_core") else np.core.multiarray._reconstruct
        if module == "numpy" and name in ("ndarray", "dtype"):
            return getattr(np, name)
        if module in ("copy_reg", "copyreg") and name == "_reconstructor":
            import copyreg
            return copyreg._reconstructor
        if module in ("__builtin__", "builtins") and name in ("object", "set"):
            return {"object": object, "set": set}[name]
        raise pickle.UnpicklingError(f"{module}.{name} is not allowed")


def array(value):
    return np.asarray(value.x if isinstance(value, _Stub) else value, dtype=np.float64)


def main():
    with open(os.path.join(HERE, "hand_model", "MANO_RIGHT.pkl"), "rb") as f:
        model = _Unpickler(f, encoding="latin1").load()
    weights = array(model["weights"])
    v_template = array(model["v_template"])
    labels = weights.argmax(axis=1)
    top = np.sort(weights, axis=1)
    tied = np.nonzero(top[:, -1] == top[:, -2])[0]
    mean = v_template.mean(axis=0)
    picks = np.sort(np.random.default_rng(7).choice(len(v_template), 12, replace=False))
    out = {
        "source": "data/hand_model/MANO_RIGHT.pkl",
        "vertices": int(len(v_template)),
        "part_labels": labels.tolist(),
        "part_counts": np.bincount(labels, minlength=weights.shape[1]).tolist(),
        "tied_vertices": tied.tolist(),
        "vertex_unit_m": 0.01,
        "vertex_picks": picks.tolist(),
        "vertex_coordinates": ((v_template[picks] - mean) / 0.01).tolist(),
    }
    path = os.path.join(HERE, "correspondence_reference.json")
    with open(path, "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")
    print(f"wrote {path}: {len(tied)} tied vertices, counts {out['part_counts']}")


if __name__ == "__main__":
    main()
