"""Exact geodesic distances on a mesh, stored once as a test fixture.

Uses pygeodesic (the Mitchell-Mount-Papadimitriou exact algorithm as implemented by
Kirsanov) on the mesh exactly as the OBJ file orders its vertices, so the Rust test can
compare vertex by vertex.

    bench/peers/.venv/bin/python bench/peers/exact_geodesics.py \
        tests/data/gt-dev/mh_base.obj tests/data/gt-dev/mh_base_exact_geodesics.json
"""
import json
import sys

import numpy as np
import pygeodesic.geodesic as geodesic


def read_obj(path):
    verts, faces = [], []
    with open(path) as f:
        for line in f:
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "v":
                verts.append([float(x) for x in parts[1:4]])
            elif parts[0] == "f":
                idx = [int(p.split("/")[0]) - 1 for p in parts[1:]]
                for k in range(1, len(idx) - 1):
                    faces.append([idx[0], idx[k], idx[k + 1]])
    return np.array(verts, dtype=np.float64), np.array(faces, dtype=np.int32)


def main():
    mesh_path, out_path = sys.argv[1], sys.argv[2]
    verts, faces = read_obj(mesh_path)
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
    import os
    os.replace(out_path + ".tmp", out_path)
    print(f"wrote {out_path}: {len(sources)} sources x {len(probes)} probes")


if __name__ == "__main__":
    main()
