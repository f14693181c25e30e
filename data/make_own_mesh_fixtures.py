#!/usr/bin/env python3
"""Own-mesh fixtures for train/tests/it/sample.rs (issue 39), written by trimesh from the
embedded sample's own object files, as a user would export their objects:

- ARCTIC's box (meta/object_vtemplates/box/mesh.obj, millimetres, with parts.json: 0 = the
  part that turns about -z through the template origin) scaled to metres and split into its
  two parts by the labels: box_base.obj (label 1) and box_lid.obj (label 0), OBJ by trimesh;
- GRAB's cubesmall contact mesh (metres) as binary PLY by trimesh: cubesmall.ply.

The test derives its bad meshes (open, not manifold, millimetres, no faces, NaN) from these.

    target/synth-venv/bin/python data/make_own_mesh_fixtures.py   # (numpy, trimesh)
"""

import json
import os

import numpy as np
import trimesh

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "..", "train", "tests", "fixtures", "own_mesh")


def part(mesh, keep):
    sub = trimesh.Trimesh(mesh.vertices, mesh.faces[keep], process=False)
    sub.remove_unreferenced_vertices()
    return sub


def main():
    os.makedirs(OUT, exist_ok=True)
    box_dir = os.path.join(HERE, "sample", "arctic_data", "data", "meta", "object_vtemplates", "box")
    box = trimesh.load(os.path.join(box_dir, "mesh.obj"), process=False)
    box = trimesh.Trimesh(np.asarray(box.vertices) / 1000.0, box.faces, process=False)
    labels = np.array(json.load(open(os.path.join(box_dir, "parts.json"))))
    per_face = labels[box.faces]
    assert ((per_face == 0).all(1) | (per_face == 1).all(1)).all(), "a face across the parts"
    base, lid = part(box, (per_face == 1).all(1)), part(box, (per_face == 0).all(1))
    base.export(os.path.join(OUT, "box_base.obj"))
    lid.export(os.path.join(OUT, "box_lid.obj"))
    cube = trimesh.load(os.path.join(HERE, "sample", "grab", "tools", "object_meshes", "contact_meshes", "cubesmall.ply"),
                        process=False)
    cube.export(os.path.join(OUT, "cubesmall.ply"))
    for name in sorted(os.listdir(OUT)):
        m = trimesh.load(os.path.join(OUT, name), process=False)
        print(f"{name}: {len(m.vertices)} vertices, {len(m.faces)} faces, watertight {m.is_watertight}")


if __name__ == "__main__":
    main()
