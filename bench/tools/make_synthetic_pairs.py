"""Make the synthetic ground-truth pairs in tests/data/gt-synth: shapes where a registration can
slide along thin parts or mix up limbs, each pair with the same vertex order (ground truth is
the identity). Deterministic; rerun to regenerate. Needs numpy.

- tube_straight / tube_bent: a closed tube 40 times longer than thick (1 026 vertices), skinned
  to three bones with smooth weights and bent at its two joints (55 and -40 degrees).
- rope_a / rope_slid: a tube along a sine curve; the second is the same tube slid along its own
  centreline by 4 % of its length (every vertex moves along the curve, the shape barely changes
  except at the ends): the case where only the ends say how far it slid.
- figure_a / figure_b: a stick figure of ten closed parts (torso, head, upper and lower arms and
  legs), the second in another pose (arms raised and bent, one knee bent, hips turned).
Usage: python3 make_synthetic_pairs.py OUT_DIR
"""
import math
import os
import sys

import numpy as np

out_dir = sys.argv[1] if len(sys.argv) > 1 else "tests/data/gt-synth"
os.makedirs(out_dir, exist_ok=True)


def write_obj(path, vertices, faces, comment):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(f"# {comment}\n# made by bench/tools/make_synthetic_pairs.py\n")
        for v in vertices:
            f.write(f"v {v[0]:.6f} {v[1]:.6f} {v[2]:.6f}\n")
        for a, b, c in faces:
            f.write(f"f {a + 1} {b + 1} {c + 1}\n")
    os.replace(tmp, path)


def tube(rings, segments, length, radius):
    """A closed tube along +x from 0 to length: rings of `segments` vertices, a centre vertex
    capping each end. Returns vertices, faces, and each vertex's position along the axis."""
    verts, along = [], []
    for i in range(rings):
        x = length * i / (rings - 1)
        for j in range(segments):
            a = 2 * math.pi * j / segments
            verts.append((x, radius * math.cos(a), radius * math.sin(a)))
            along.append(x)
    faces = []
    for i in range(rings - 1):
        for j in range(segments):
            a, b = i * segments + j, i * segments + (j + 1) % segments
            c, d = a + segments, b + segments
            faces += [(a, c, b), (b, c, d)]
    start = len(verts)
    verts.append((0.0, 0.0, 0.0)); along.append(0.0)
    end = len(verts)
    verts.append((length, 0.0, 0.0)); along.append(length)
    last = (rings - 1) * segments
    for j in range(segments):
        faces.append((start, j, (j + 1) % segments))
        faces.append((end, last + (j + 1) % segments, last + j))
    return np.array(verts), faces, np.array(along)


def rot_z(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = math.radians(deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * k @ k


# --- the bent tube: linear blend skinning over three bones.
length, radius = 4.0, 0.05
v, f, s = tube(64, 16, length, radius)
joints = [length / 3, 2 * length / 3]
angles = [55.0, -40.0]
# Bone transforms: each bone rotates about its joint, composed along the chain.
bones = [np.eye(4)]
for jx, ang in zip(joints, angles):
    t = np.eye(4)
    t[:3, :3] = rot_z(ang)
    pivot = np.array([jx, 0, 0])
    t[:3, 3] = pivot - rot_z(ang) @ pivot
    bones.append(bones[-1] @ t)
# Smooth weights: a logistic step at each joint, about a tube diameter wide.
width = 4 * radius
w1 = 1 / (1 + np.exp(-(s - joints[0]) / width))
w2 = 1 / (1 + np.exp(-(s - joints[1]) / width))
weights = np.stack([1 - w1, w1 - w2, w2], axis=1)
vh = np.concatenate([v, np.ones((len(v), 1))], axis=1)
bent = sum(weights[:, k:k + 1] * (vh @ bones[k].T)[:, :3] for k in range(3))
write_obj(os.path.join(out_dir, "tube_straight.obj"), v, f, "a closed tube, 40:1, straight")
write_obj(os.path.join(out_dir, "tube_bent.obj"), bent, f, "the same tube skinned to three bones and bent 55 and -40 degrees")


# --- the rope slid along its own curve.
def rope(shift):
    rings, segments, rlen, rrad = 96, 12, 4.0, 0.06
    verts, along = [], []
    for i in range(rings):
        u = rlen * i / (rings - 1) + shift
        # Centreline (u, 0.35 sin(1.6 u), 0); a frame from its tangent and +z.
        c = np.array([u, 0.35 * math.sin(1.6 * u), 0.0])
        tng = np.array([1.0, 0.35 * 1.6 * math.cos(1.6 * u), 0.0])
        tng /= np.linalg.norm(tng)
        nrm = np.array([-tng[1], tng[0], 0.0])
        bin_ = np.array([0.0, 0.0, 1.0])
        for j in range(segments):
            a = 2 * math.pi * j / segments
            verts.append(c + rrad * (math.cos(a) * nrm + math.sin(a) * bin_))
    faces = []
    for i in range(rings - 1):
        for j in range(segments):
            a, b = i * segments + j, i * segments + (j + 1) % segments
            faces += [(a, a + segments, b), (b, a + segments, b + segments)]
    start = len(verts)
    u0, u1 = shift, rlen + shift
    verts.append(np.array([u0, 0.35 * math.sin(1.6 * u0), 0.0]))
    verts.append(np.array([u1, 0.35 * math.sin(1.6 * u1), 0.0]))
    last = (rings - 1) * segments
    for j in range(segments):
        faces.append((start, j, (j + 1) % segments))
        faces.append((start + 1, last + (j + 1) % segments, last + j))
    return np.array(verts), faces


ra, rf = rope(0.0)
rb, _ = rope(0.16)
write_obj(os.path.join(out_dir, "rope_a.obj"), ra, rf, "a rope along a sine curve")
write_obj(os.path.join(out_dir, "rope_slid.obj"), rb, rf, "the same rope slid 4 % of its length along its centreline")


# --- the stick figure: ten closed capsule-like tubes in a hierarchy.
def part(length, radius, rings=20, segments=12):
    v, f, s = tube(rings, segments, length, radius)
    # Round the ends: shrink the radius towards each cap.
    t = s / length
    taper = np.sqrt(np.clip(np.minimum(t, 1 - t) / 0.15, 0, 1)) * 0.7 + 0.3
    v[:, 1:] *= taper[:, None]
    return v, f


def figure(pose):
    """pose: joint name -> rotation matrix (local). Parts hang from their joints; +y up."""
    eye = np.eye(3)
    r = lambda name: pose.get(name, eye)
    parts = []  # (vertices in world, faces)

    def place(verts, direction_matrix, origin):
        return verts @ direction_matrix.T + origin

    # Local frames: a part's axis is its local +x; these matrices turn +x to the rest direction.
    down = rot_z(-90)
    up = rot_z(90)
    left = np.eye(3)
    right = rot_z(180)
    hips = r("hips")
    torso_base = np.array([0.0, 0.0, 0.0])
    specs = []
    # torso and head
    specs.append(("torso", 1.0, 0.18, hips @ up, torso_base))
    neck = torso_base + hips @ np.array([0, 1.05, 0])
    specs.append(("head", 0.32, 0.14, hips @ r("neck") @ up, neck))
    # arms
    for side, rest, sx in (("l", left, 1), ("r", right, -1)):
        shoulder = torso_base + hips @ np.array([0.22 * sx, 0.92, 0])
        upper = hips @ r(f"{side}_shoulder") @ rest @ rot_z(-70 * sx if sx > 0 else 70)
        specs.append((f"{side}_upper_arm", 0.45, 0.06, upper, shoulder))
        elbow = shoulder + upper @ np.array([0.47, 0, 0])
        lower = upper @ r(f"{side}_elbow")
        specs.append((f"{side}_lower_arm", 0.42, 0.05, lower, elbow))
    # legs
    for side, sx in (("l", 1), ("r", -1)):
        hip = torso_base + hips @ np.array([0.1 * sx, -0.04, 0])
        thigh = r(f"{side}_hip") @ down
        specs.append((f"{side}_thigh", 0.55, 0.08, thigh, hip))
        knee = hip + thigh @ np.array([0.57, 0, 0])
        shin = thigh @ r(f"{side}_knee")
        specs.append((f"{side}_shin", 0.52, 0.065, shin, knee))
    verts, faces, offset = [], [], 0
    for name, ln, rad, m, origin in specs:
        v, f = part(ln, rad)
        verts.append(place(v, m, origin))
        faces += [(a + offset, b + offset, c + offset) for a, b, c in f]
        offset += len(v)
    return np.concatenate(verts), faces


rest_pose = {}
moved = {
    "l_shoulder": rot([0, 0, 1], 80), "l_elbow": rot([0, 0, 1], 70),
    "r_shoulder": rot([0, 0, 1], -30), "r_elbow": rot([0, 1, 0], 60),
    "l_hip": rot([0, 0, 1], 35), "l_knee": rot([0, 0, 1], -75),
    "r_hip": rot([1, 0, 0], -20),
    "hips": rot([0, 1, 0], 25), "neck": rot([1, 0, 0], 20),
}
fa, ff = figure(rest_pose)
fb, _ = figure(moved)
write_obj(os.path.join(out_dir, "figure_a.obj"), fa, ff, "a stick figure of ten closed parts, rest pose")
write_obj(os.path.join(out_dir, "figure_b.obj"), fb, ff, "the same figure posed: arms raised and bent, a knee bent, hips turned")
print("wrote", out_dir)
