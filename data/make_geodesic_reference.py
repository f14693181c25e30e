#!/usr/bin/env python3
"""Exact geodesic distances on the stand-in hand from an independent implementation:
pygeodesic (Kirsanov's C++ implementation of the exact MMP algorithm), for 64 seeded
source vertices. The Rust geodesic tests measure their error against these.

    pip install numpy scipy pygeodesic
    python3 data/make_geodesic_reference.py
"""

import os

import numpy as np
import pygeodesic.geodesic as geodesic

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "..", "pipeline", "tests", "fixtures", "geodesic")


def load_hand():
    import sys
    sys.path.insert(0, HERE)
    import standin_hand
    model, _ = standin_hand.build_model()
    return model["v_template"], np.asarray(model["f"], dtype=np.int32)


def main():
    vertices, faces = load_hand()
    algorithm = geodesic.PyGeodesicAlgorithmExact(vertices, faces)
    sources = np.sort(np.random.default_rng(4).choice(len(vertices), 64, replace=False))
    rows = np.stack([algorithm.geodesicDistances(np.array([s]), None)[0] for s in sources])
    os.makedirs(OUT, exist_ok=True)
    np.savez(os.path.join(OUT, "hand_exact.npz"), sources=sources.astype(np.int64), distances=rows)
    print("wrote", rows.shape, "exact distances")


if __name__ == "__main__":
    main()
