"""Exact geodesic distances on a mesh, stored once as a test fixture.

Uses pygeodesic (the Mitchell-Mount-Papadimitriou exact algorithm as implemented by
Kirsanov) on the mesh exactly as the OBJ file orders its vertices, so the Rust test can
compare vertex by vertex.

    bench/peers/.venv/bin/python bench/peers/exact_geodesics.py \
        tests/data/gt-dev/mh_base.obj tests/data/gt-dev/mh_base_exact_geodesics.json
"""
import json
import sys

import os

import numpy as np
import pygeodesic.geodesic as geodesic

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from run_peers import read_mesh  # noqa: E402  (the file's own vertex order)


def main():
    mesh_path, out_path = sys.argv[1], sys.argv[2]
    verts, faces = read_mesh(mesh_path)
    rng = np.random.default_rng(7)
    sources = sorted(rng.choice(len(verts), size=4, replace=False).tolist())
    probes = sorted(rng.choice(len(verts), size=600, replace=False).tolist())
    solver = geodesic.PyGeodesicAlgorithmExact(verts, faces)
    rows = []
    for s in sources:
        dist, _ = solver.geodesicDistances(np.array([s]), None)
        rows.append([float(dist[p]) for p in probes])
    fixture = {
        "mesh": mesh_path.split("/")[-1],
        "tool": "pygeodesic 0.1.11, PyGeodesicAlgorithmExact",
        "vertices": int(len(verts)),
        "sources": sources,
        "probes": probes,
        "distances": rows,
    }
    with open(out_path + ".tmp", "w") as f:
        json.dump(fixture, f)
    os.replace(out_path + ".tmp", out_path)
    print(f"wrote {out_path}: {len(sources)} sources x {len(probes)} probes")


if __name__ == "__main__":
    main()
