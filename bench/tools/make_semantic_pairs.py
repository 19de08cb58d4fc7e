"""Make the cross-category benchmark of issue #26 in bench/semantic: meshes of different species
(and of different humans) turned to one frame, semantic landmarks on each, a picture of every
landmark set, and the pair list `srif eval` reads.

Frame: quadrupeds face +x with +y up; humans face +z with +y up (both humans already do).
Only proper rotations are applied (no mirroring), so "the +z side" is the same side of every
animal and the left/right landmarks match across files.

The landmarks are picked by rules on the turned meshes, then checked by eye on the pictures:

quadrupeds (9): foot_front_pz, foot_front_nz, foot_hind_pz, foot_hind_nz (the lowest vertex of
  each of the four low clusters, split front/hind by x and side by z), snout (the front-most
  vertex), head_top (the highest vertex within 0.25 body lengths of the snout), tail_tip (of the
  vertices behind the hind feet and above the lowest quarter, the one geodesically farthest
  from the body centre), back_top and belly (the highest and lowest vertex of the slab midway
  between the front and hind feet, the belly within the middle third of the width).
humans (10): head_top, nose, hand_px, hand_nx (the extreme |x| vertex of each side), toe_px,
  toe_nx, heel_px, heel_nx (front-most / back-most of each foot's lowest 4 %), crotch (the
  lowest midline vertex above the lowest 30 %), navel (the front-most midline vertex 15 % of the
  height above the crotch).

Per-vertex part labels for the dense score are written beside the landmarks (`.parts`, one
label per vertex: body, head, tail, leg_*, arm_*), from the same rules (see part_labels).

Reads ../shared/data (the CGAL and MakeHuman meshes, see bench/semantic/README.md);
deterministic; rerun to regenerate. Needs numpy, matplotlib and potpourri3d (bench/peers's
requirements).
Usage: python3 make_semantic_pairs.py SHARED_DATA_DIR OUT_DIR
"""
import os
import sys

import numpy as np

shared = sys.argv[1] if len(sys.argv) > 1 else "../shared/data"
out = sys.argv[2] if len(sys.argv) > 2 else "bench/semantic"

# name: (file under shared, rotation taking the file's frame to the benchmark's, kind)
ROT_Y180 = np.array([[-1, 0, 0], [0, 1, 0], [0, 0, -1]], float)
ROT_Z_TO_X = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float)  # +z forward becomes +x
MESHES = {
    "cow": ("meshes/cow.obj", np.eye(3), "quadruped"),
    "bull": ("meshes/bull.obj", ROT_Y180, "quadruped"),
    "camel": ("meshes/camel.obj", ROT_Z_TO_X, "quadruped"),
    "triceratops": ("meshes/triceratops.obj", np.eye(3), "quadruped"),
    "homer": ("meshes/homer.obj", np.eye(3), "human"),
    "mh_base": ("gt-dev/mh_base.obj", np.eye(3), "human"),
    "mh_female_young": ("gt-dev/mh_female_young.obj", np.eye(3), "human"),
}
PAIRS = [
    ("cow", "bull"),
    ("cow", "camel"),
    ("cow", "triceratops"),
    ("bull", "camel"),
    ("bull", "triceratops"),
    ("camel", "triceratops"),
    ("homer", "mh_base"),
    ("mh_female_young", "homer"),
]
QUADRUPED = ["foot_front_pz", "foot_front_nz", "foot_hind_pz", "foot_hind_nz", "snout", "head_top", "tail_tip",
             "back_top", "belly"]
HUMAN = ["head_top", "nose", "hand_px", "hand_nx", "toe_px", "toe_nx", "heel_px", "heel_nx", "crotch", "navel"]


def load_obj(path):
    vertices, faces = [], []
    for line in open(path):
        t = line.split()
        if not t:
            continue
        if t[0] == "v":
            vertices.append([float(x) for x in t[1:4]])
        elif t[0] == "f":
            idx = [int(s.split("/")[0]) for s in t[1:]]
            idx = [i - 1 if i > 0 else len(vertices) + i for i in idx]
            for k in range(1, len(idx) - 1):
                faces.append([idx[0], idx[k], idx[k + 1]])
    return np.array(vertices, float), np.array(faces, int)


def write_atomic(path, text):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def geodesic_from(vertices, faces, index):
    import potpourri3d as pp3d

    solver = pp3d.MeshHeatMethodDistanceSolver(vertices, faces)
    return solver.compute_distance(index)


def yaw_to_x(v):
    """The turn about +y that lays the body's long axis (the principal axis of x, z) on x,
    keeping the front at +x: the bull stands about 40 degrees off its file's axes."""
    xz = v[:, [0, 2]] - v[:, [0, 2]].mean(0)
    w, vec = np.linalg.eigh(xz.T @ xz)
    ax = vec[:, np.argmax(w)]
    if ax[0] < 0:
        ax = -ax
    c, s = ax[0], ax[1]
    # Rotating by the axis' angle about +y takes (c, s) in (x, z) to (1, 0).
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def four_feet(v):
    """Cluster the lowest vertices into four feet (k-means on x, z from the corners)."""
    y0, h = v[:, 1].min(), np.ptp(v[:, 1])
    low = np.where(v[:, 1] < y0 + 0.12 * h)[0]
    xz = v[low][:, [0, 2]]
    centres = np.array([[xz[:, 0].max(), xz[:, 1].max()], [xz[:, 0].max(), xz[:, 1].min()],
                        [xz[:, 0].min(), xz[:, 1].max()], [xz[:, 0].min(), xz[:, 1].min()]])
    for _ in range(50):
        label = np.argmin(((xz[:, None, :] - centres[None]) ** 2).sum(-1), axis=1)
        centres = np.array([xz[label == k].mean(0) if (label == k).any() else centres[k] for k in range(4)])
    clusters = [low[label == k] for k in range(4)]
    # Front two by x, then the +z one first within each pair.
    order = np.argsort([-centres[k, 0] for k in range(4)])
    front, hind = sorted(order[:2], key=lambda k: -centres[k, 1]), sorted(order[2:], key=lambda k: -centres[k, 1])
    feet = [clusters[k][np.argmin(v[clusters[k], 1])] for k in [*front, *hind]]
    return feet, [clusters[k] for k in [*front, *hind]]


def quadruped_landmarks(v, f):
    length = np.ptp(v[:, 0])
    feet, _ = four_feet(v)
    snout = int(np.argmax(v[:, 0]))
    near_snout = np.where(np.linalg.norm(v - v[snout], axis=1) < 0.25 * length)[0]
    head_top = int(near_snout[np.argmax(v[near_snout, 1])])
    x_front = v[feet[:2], 0].mean()
    x_hind = v[feet[2:], 0].mean()
    x_mid = 0.5 * (x_front + x_hind)
    slab = np.where(np.abs(v[:, 0] - x_mid) < 0.05 * length)[0]
    back_top = int(slab[np.argmax(v[slab, 1])])
    zc, width = np.median(v[slab, 2]), np.ptp(v[slab, 2])
    middle = slab[np.abs(v[slab, 2] - zc) < width / 6]
    belly = int(middle[np.argmin(v[middle, 1])])
    centre = int(np.argmin(np.linalg.norm(v - np.array([x_mid, v[back_top, 1] * 0.5 + v[belly, 1] * 0.5, zc]), axis=1)))
    g = geodesic_from(v, f, centre)
    y0, h = v[:, 1].min(), np.ptp(v[:, 1])
    behind = np.where((v[:, 0] < x_hind) & (v[:, 1] > y0 + 0.25 * h))[0]
    tail_tip = int(behind[np.argmax(g[behind])])
    return [int(i) for i in feet] + [snout, head_top, tail_tip, back_top, belly]


def human_landmarks(v, f):
    y0, h = v[:, 1].min(), np.ptp(v[:, 1])
    width = np.ptp(v[:, 0])
    head_top = int(np.argmax(v[:, 1]))
    top = np.where(v[:, 1] > v[head_top, 1] - 0.1 * h)[0]
    nose = int(top[np.argmax(v[top, 2])])
    hand_px, hand_nx = int(np.argmax(v[:, 0])), int(np.argmin(v[:, 0]))
    low = v[:, 1] < y0 + 0.04 * h
    out = []
    for side in (1, -1):
        foot = np.where(low & (side * v[:, 0] > 0))[0]
        out.append((int(foot[np.argmax(v[foot, 2])]), int(foot[np.argmin(v[foot, 2])])))
    midline = np.abs(v[:, 0] - np.median(v[:, 0])) < 0.02 * width
    above = np.where(midline & (v[:, 1] > y0 + 0.3 * h))[0]
    crotch = int(above[np.argmin(v[above, 1])])
    band = np.where(midline & (np.abs(v[:, 1] - (v[crotch, 1] + 0.15 * h)) < 0.02 * h))[0]
    navel = int(band[np.argmax(v[band, 2])])
    return [head_top, nose, hand_px, hand_nx, out[0][0], out[1][0], out[0][1], out[1][1], crotch, navel]


def part_labels(v, f, kind, marks):
    """One coarse part per vertex, from the landmarks: a researcher's 'did the legs go to the
    legs' score, not an anatomical segmentation."""
    labels = np.array(["body"] * len(v), dtype=object)
    if kind == "quadruped":
        belly_y = v[marks[8], 1]
        _, clusters = four_feet(v)
        names = ["leg_front_pz", "leg_front_nz", "leg_hind_pz", "leg_hind_nz"]
        # A leg: below the belly and nearer (in x, z) to its foot's cluster than to the others.
        centres = np.array([v[c][:, [0, 2]].mean(0) for c in clusters])
        below = v[:, 1] < belly_y
        nearest = np.argmin(((v[:, None, [0, 2]] - centres[None]) ** 2).sum(-1), axis=1)
        for k, n in enumerate(names):
            labels[below & (nearest == k)] = n
        g_snout = geodesic_from(v, f, marks[4])
        g_tail = geodesic_from(v, f, marks[6])
        labels[g_snout < 0.22 * np.ptp(v[:, 0])] = "head"
        tail_reach = 0.12 * np.ptp(v[:, 0])
        labels[(g_tail < tail_reach) & (v[:, 0] < v[marks[2], 0])] = "tail"
    else:
        crotch_y = v[marks[8], 1]
        head_top_y = v[marks[0], 1]
        h = head_top_y - v[:, 1].min()
        labels[(v[:, 1] < crotch_y)] = np.where(v[v[:, 1] < crotch_y, 0] > v[marks[8], 0], "leg_px", "leg_nx")
        labels[v[:, 1] > head_top_y - 0.13 * h] = "head"
        # Arms: the hand's side within a quarter of the height (along the surface) of the hand.
        for k, n in ((2, "arm_px"), (3, "arm_nx")):
            labels[(geodesic_from(v, f, marks[k]) < 0.25 * h) & (v[:, 1] > crotch_y)] = n
    return labels


def picture(path, name, v, marks, names, labels):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    parts = sorted(set(labels))
    colour = {p: plt.cm.tab10(k % 10) for k, p in enumerate(parts)}
    fig = plt.figure(figsize=(15, 5.5))
    for k, (elev, azim) in enumerate([(15, -70), (15, 110), (75, -90)]):
        ax = fig.add_subplot(1, 3, k + 1, projection="3d")
        ax.scatter(v[:, 0], v[:, 2], v[:, 1], c=[colour[p] for p in labels], s=0.6, alpha=0.35)
        m = v[marks]
        ax.scatter(m[:, 0], m[:, 2], m[:, 1], c="red", s=40, depthshade=False)
        for i, n in enumerate(names):
            ax.text(m[i, 0], m[i, 2], m[i, 1], f" {i}:{n}", fontsize=7)
        ax.view_init(elev, azim)
        ax.set_box_aspect(np.ptp(v[:, [0, 2, 1]], 0))
        ax.set_xlabel("x")
        ax.set_ylabel("z")
        ax.set_zlabel("y")
    handles = [plt.Line2D([], [], marker="o", ls="", color=colour[p], label=p) for p in parts]
    fig.legend(handles=handles, loc="lower center", ncol=len(parts), fontsize=8)
    fig.suptitle(f"{name}: landmarks (red, line k of {name}.vts) and part labels")
    plt.tight_layout()
    fig.savefig(path + ".tmp.png", dpi=60)
    plt.close(fig)
    os.replace(path + ".tmp.png", path)


def main():
    for sub in ("meshes", "landmarks", "pictures"):
        os.makedirs(os.path.join(out, sub), exist_ok=True)
    for name, (rel, rotation, kind) in MESHES.items():
        v, f = load_obj(os.path.join(shared, rel))
        v = v @ rotation.T
        if kind == "quadruped":
            v = v @ yaw_to_x(v).T
        lines = [f"# {name}: {rel} from the shared data, rotated into the benchmark frame\n",
                 "# made by bench/tools/make_semantic_pairs.py\n"]
        lines += [f"v {a:.6f} {b:.6f} {c:.6f}\n" for a, b, c in v]
        lines += [f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f]
        write_atomic(os.path.join(out, "meshes", f"{name}.obj"), "".join(lines))
        marks = quadruped_landmarks(v, f) if kind == "quadruped" else human_landmarks(v, f)
        names = QUADRUPED if kind == "quadruped" else HUMAN
        text = f"# {name}: 0-based vertex index, then the landmark's name (line k matches line k of every {kind})\n"
        text += "".join(f"{i} # {n}\n" for i, n in zip(marks, names))
        write_atomic(os.path.join(out, "landmarks", f"{name}.vts"), text)
        labels = part_labels(v, f, kind, marks)
        write_atomic(os.path.join(out, "landmarks", f"{name}.parts"),
                     f"# {name}: one part label per vertex, in the file's vertex order\n" + "\n".join(labels) + "\n")
        picture(os.path.join(out, "pictures", f"{name}.png"), name, v, marks, names, labels)
        counts = {p: int((labels == p).sum()) for p in sorted(set(labels))}
        print(name, len(v), "vertices;", dict(zip(names, marks)), counts)
    text = ("# Cross-category pairs with semantic landmarks (issue #26), made by\n"
            "# bench/tools/make_semantic_pairs.py; paths relative to this file.\n")
    for s, t in PAIRS:
        text += f"meshes/{s}.obj meshes/{t}.obj landmarks/{s}.vts landmarks/{t}.vts\n"
    write_atomic(os.path.join(out, "pairs.txt"), text)


main()
