"""Run the peer methods on a pair list and write their maps for `srif eval --maps`.

Peers (all from PyPI, in their own virtual environment, see bench/peers/README.md):
  pyfm  functional maps (pyfmaps): WKS descriptors, Laplacian commutativity, descriptor
        commutativity and the orientation-preserving term, then ZoomOut refinement;
  cpd   coherent point drift (biocpd): rigid, then deformable (low-rank), on farthest-point
        subsets, then applied to every source vertex;
  nicp  trimesh's optimal-step non-rigid ICP (Amberg et al. 2007) of the source mesh onto the target;
  nicp-sumner  trimesh's deformation-transfer style non-rigid ICP (Sumner and Popovic 2004).

For every pair and method the script writes OUT/<method>/<source>__<target>/s2t.txt
(target vertex for each source vertex), t2s.txt (source vertex for each target vertex)
and time.txt (seconds of wall time for that method on that pair).

    bench/peers/.venv/bin/python bench/peers/run_peers.py bench/pairs.txt bench/peers/out
"""
import argparse
import os
import sys
import time

import numpy as np
from scipy.spatial import cKDTree


def read_pairs(path):
    base = os.path.dirname(os.path.abspath(path))
    pairs = []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.split()
            if len(parts) not in (2, 3, 4):
                sys.exit(f"{path}:{n}: expected 'source target [gt-map | src-landmarks tgt-landmarks]'")
            resolve = lambda p: p if os.path.isabs(p) else os.path.join(base, p)
            pairs.append((resolve(parts[0]), resolve(parts[1])))
    return pairs


def stem(path):
    return os.path.splitext(os.path.basename(path))[0]


def read_mesh(path):
    """Vertices and triangles in the file's own vertex order (trimesh's loaders may reorder)."""
    if path.lower().endswith(".obj"):
        verts, faces = [], []
        with open(path) as f:
            for line in f:
                parts = line.split()
                if not parts:
                    continue
                if parts[0] == "v":
                    verts.append([float(x) for x in parts[1:4]])
                elif parts[0] == "f":
                    idx = [int(p.split("/")[0]) for p in parts[1:]]
                    idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                    for k in range(1, len(idx) - 1):
                        faces.append([idx[0], idx[k], idx[k + 1]])
        return np.array(verts, dtype=np.float64), np.array(faces, dtype=np.int64)
    import trimesh

    m = trimesh.load(path, process=False, force="mesh")
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def normalise(v):
    """Into the unit sphere around the bounding-box centre, as srif does before registering."""
    c = 0.5 * (v.min(0) + v.max(0))
    r = np.linalg.norm(v - c, axis=1).max()
    return (v - c) / max(r, 1e-12)


def farthest_points(v, count, seed=0):
    count = min(count, len(v))
    chosen = np.empty(count, dtype=np.int64)
    chosen[0] = seed
    d = np.linalg.norm(v - v[seed], axis=1)
    for k in range(1, count):
        chosen[k] = int(np.argmax(d))
        d = np.minimum(d, np.linalg.norm(v - v[chosen[k]], axis=1))
    return chosen


def nearest_maps(deformed_source, target):
    s2t = cKDTree(target).query(deformed_source)[1]
    t2s = cKDTree(deformed_source).query(target)[1]
    return s2t, t2s


def run_pyfm(vs, fs, vt, ft):
    from pyFM.functional import FunctionalMapping
    from pyFM.mesh import TriMesh
    from pyFM.spectral import mesh_FM_to_p2p

    target = TriMesh(vt, ft, area_normalize=True, center=True)
    source = TriMesh(vs, fs, area_normalize=True, center=True)
    # mesh1 = target, mesh2 = source: the p2p map pyFM returns (mesh2 -> mesh1) is then s2t.
    model = FunctionalMapping(target, source)
    model.preprocess(n_descr=100, descr_type="WKS", subsample_step=5, k_process=100)
    model.fit(K=(35, 35), w_descr=1.0, w_lap=1e-2, w_dcomm=1e-1, w_orient=1e-1)
    model.zoomout_refine(nit=15, step=1)
    s2t = model.get_p2p()
    # For a near-isometry the inverse functional map is close to the transpose.
    t2s = mesh_FM_to_p2p(model.FM_12.T, model.mesh2, model.mesh1)
    return s2t, t2s


def run_cpd(vs, fs, vt, ft, subset=1500):
    # biocpd (a maintained pure-Python CPD); cycpd's Cython kernels fail under NumPy 2.
    from biocpd import DeformableRegistration, RigidRegistration

    xs, xt = normalise(vs), normalise(vt)
    ys = xs[farthest_points(xs, subset)]
    yt = xt[farthest_points(xt, subset)]
    rigid = RigidRegistration(X=yt, Y=ys)
    rigid.register()
    ys_r = rigid.transform_point_cloud(Y=ys)
    xs_r = rigid.transform_point_cloud(Y=xs)
    deform = DeformableRegistration(X=yt, Y=ys_r, alpha=2.0, beta=2.0, low_rank=True)
    deform.register()
    deformed = deform.transform_point_cloud(Y=xs_r)
    return nearest_maps(deformed, xt)


def run_nicp(vs, fs, vt, ft):
    import trimesh
    from trimesh.registration import nricp_amberg

    source = trimesh.Trimesh(normalise(vs), fs, process=False)
    target = trimesh.Trimesh(normalise(vt), ft, process=False)
    # Every connected component needs matches within the distance threshold, or its
    # per-vertex affine transforms are unconstrained (Wuson has 54 components): a generous
    # threshold in unit-sphere coordinates keeps the system solvable.
    deformed = nricp_amberg(source, target, distance_threshold=1.0)
    return nearest_maps(np.asarray(deformed), np.asarray(target.vertices))


def run_nicp_sumner(vs, fs, vt, ft):
    import trimesh
    from trimesh.registration import nricp_sumner

    source = trimesh.Trimesh(normalise(vs), fs, process=False)
    target = trimesh.Trimesh(normalise(vt), ft, process=False)
    deformed = nricp_sumner(source, target)
    return nearest_maps(np.asarray(deformed), np.asarray(target.vertices))


METHODS = {"pyfm": run_pyfm, "cpd": run_cpd, "nicp": run_nicp, "nicp-sumner": run_nicp_sumner}


def write_lines(path, values):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.writelines(f"{int(v)}\n" for v in values)
    os.replace(tmp, path)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pairs")
    ap.add_argument("out")
    ap.add_argument("--methods", default="pyfm,cpd,nicp,nicp-sumner")
    args = ap.parse_args()
    for source, target in read_pairs(args.pairs):
        vs, fs = read_mesh(source)
        vt, ft = read_mesh(target)
        name = f"{stem(source)}__{stem(target)}"
        for method in args.methods.split(","):
            out = os.path.join(args.out, method, name)
            os.makedirs(out, exist_ok=True)
            start = time.perf_counter()
            try:
                s2t, t2s = METHODS[method](vs, fs, vt, ft)
            except Exception as e:  # a peer failing on one pair should not stop the others
                print(f"{method} {name}: failed: {e}", flush=True)
                with open(os.path.join(out, "failed.txt"), "w") as f:
                    f.write(f"{type(e).__name__}: {e}\n")
                continue
            seconds = time.perf_counter() - start
            if os.path.exists(os.path.join(out, "failed.txt")):
                os.remove(os.path.join(out, "failed.txt"))
            write_lines(os.path.join(out, "s2t.txt"), s2t)
            write_lines(os.path.join(out, "t2s.txt"), t2s)
            with open(os.path.join(out, "time.txt"), "w") as f:
                f.write(f"{seconds:.3f}\n")
            print(f"{method} {name}: {seconds:.1f} s", flush=True)


if __name__ == "__main__":
    main()
