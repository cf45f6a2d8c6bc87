#!/usr/bin/env python
"""Write a synthetic SMPL-X model file (SMPLX_NEUTRAL.npz / .pkl) in the exact official layout.

For tests and development only: it is NOT SMPL-X and ships nowhere. The body is a plausible
1.7 m human in SMPL-X's rest T-pose (y up, x = subject's left, z forward): the SMPL-X 55-joint
tree at human joint positions, 10475 vertices on closed tubes around the bones (torso, head,
limbs, feet, fingers, eyeballs), skinning weights blended along each bone, a J_regressor whose
rows reproduce the joints from nearby vertices, smooth shape directions (stature, girth, limb
length, then low-frequency fields), expression directions on the face, small smooth pose blend
shapes, 20908 triangles, the standard keypoint vertex ids (nose, eyes, ears, toes, heels,
fingertips) placed where they belong, 51 face landmarks and a 79-bin x 17 dynamic contour.

    python tools/make_synthetic_smplx.py OUT_DIR [--betas 10|300] [--expr 10|100]
        [--format npz|pkl|both] [--chumpy] [--seed 0]

Library use (tests): `write_synthetic_smplx(out_dir, fmt="npz")` -> path;
`make_synthetic_smplx_arrays(num_betas, num_expression, seed)` -> dict in the file layout.
"""

from __future__ import annotations

import argparse
import pickle
import sys
import types
from pathlib import Path

import numpy as np
from streamcap.console import run_tool

NUM_VERTICES = 10475
NUM_FACES = 20908
NUM_JOINTS = 55
PARENTS = np.array(
    [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15,
     20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35, 20, 37, 38,
     21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50, 21, 52, 53], dtype=np.int64)
# SMPL-X's template puts the pelvis about 0.35 m below the origin; keep that offset.
FLOOR_Y = -1.27

# Standard SMPL-X keypoint vertex ids (these must land at the right body places).
VERTEX_IDS = {
    "nose": 9120, "reye": 9929, "leye": 9448, "rear": 616, "lear": 6,
    "LBigToe": 5770, "LSmallToe": 5780, "LHeel": 8846, "RBigToe": 8463, "RSmallToe": 8474,
    "RHeel": 8635, "lthumb": 5361, "lindex": 4933, "lmiddle": 5058, "lring": 5169,
    "lpinky": 5286, "rthumb": 8079, "rindex": 7669, "rmiddle": 7794, "rring": 7905, "rpinky": 8022,
}


def _rest_joints() -> tuple[np.ndarray, dict]:
    """(55, 3) rest joints (floor at y=0) and fingertip end points per finger name."""
    j = np.zeros((NUM_JOINTS, 3))
    left = {
        0: (0, 0.92, 0), 1: (0.09, 0.84, 0), 3: (0, 1.03, -0.01), 4: (0.10, 0.48, 0.01),
        6: (0, 1.16, -0.01), 7: (0.11, 0.08, -0.02), 9: (0, 1.22, 0), 10: (0.12, 0.02, 0.10),
        12: (0, 1.45, -0.01), 13: (0.07, 1.37, 0), 15: (0, 1.53, 0.01), 16: (0.18, 1.40, -0.01),
        18: (0.44, 1.40, -0.02), 20: (0.69, 1.40, -0.01), 22: (0, 1.52, 0.03), 23: (0.032, 1.60, 0.075),
    }
    fingers = {  # name: (first joint index, x of its 3 joints and tip, z)
        "index": (25, (0.79, 0.83, 0.855, 0.878), 0.030),
        "middle": (28, (0.795, 0.84, 0.868, 0.892), 0.008),
        "pinky": (31, (0.78, 0.81, 0.83, 0.848), -0.032),
        "ring": (34, (0.79, 0.83, 0.855, 0.876), -0.012),
    }
    tips = {}
    for name, (j0, xs, z) in fingers.items():
        for k in range(3):
            left[j0 + k] = (xs[k], 1.40, z)
        tips[name] = np.array((xs[3], 1.40, z))
    for k, p in enumerate(((0.72, 1.39, 0.03), (0.75, 1.385, 0.05), (0.775, 1.38, 0.065))):
        left[37 + k] = p
    tips["thumb"] = np.array((0.80, 1.38, 0.075))
    mirror = {0: 0, 3: 3, 6: 6, 9: 9, 12: 12, 15: 15, 22: 22}
    right_of = {1: 2, 4: 5, 7: 8, 10: 11, 13: 14, 16: 17, 18: 19, 20: 21, 23: 24}
    right_of.update({25 + k: 40 + k for k in range(15)})
    for i, p in left.items():
        j[i] = p
        if i not in mirror:
            j[right_of[i]] = (-p[0], p[1], p[2])
    return j, tips


class _Mesh:
    """Accumulates closed tubes: vertices, triangles, per-vertex weights, axis points, part id."""

    def __init__(self):
        self.v, self.f, self.w, self.axis, self.part = [], [], [], [], []
        self.n = 0
        self.ring_starts = []  # (first vertex id, ring size) of interior rings, for padding faces
        self.tips = {}

    def tube(self, part: str, points, owners, radii, ref, samples_per_m: float, n_around: int,
             blend: float = 0.25):
        """Closed tube along a polyline; segment k is skinned to joint owners[k], blended with the
        neighbouring segments' joints near its ends. radii: per point (ra, rb) along ref, ref x axis."""
        pts = np.asarray(points, float)
        radii = np.asarray(radii, float)
        centers, rads, weights = [], [], []
        nseg = len(pts) - 1
        for k in range(nseg):
            length = np.linalg.norm(pts[k + 1] - pts[k])
            m = max(2, int(np.ceil(length * samples_per_m)))
            for s in np.linspace(0.0, 1.0, m, endpoint=(k == nseg - 1)):
                centers.append(pts[k] + s * (pts[k + 1] - pts[k]))
                rads.append(radii[k] + s * (radii[k + 1] - radii[k]))
                w = np.zeros(NUM_JOINTS)
                w[owners[k]] += 1.0
                if s < blend and k > 0:
                    a = 0.5 * (1 - s / blend)
                    w *= 1 - a
                    w[owners[k - 1]] += a
                if s > 1 - blend and k < nseg - 1:
                    a = 0.5 * (s - (1 - blend)) / blend
                    w *= 1 - a
                    w[owners[k + 1]] += a
                weights.append(w)
        centers, rads, weights = np.array(centers), np.array(rads), np.array(weights)
        r = len(centers)
        # Ring frame: u along the reference direction projected off the local axis.
        tang = np.gradient(centers, axis=0)
        tang /= np.linalg.norm(tang, axis=1, keepdims=True)
        ref = np.asarray(ref, float)
        u = ref[None] - (tang @ ref)[:, None] * tang
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        b = np.cross(tang, u)
        ang = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
        ring = (rads[:, 0, None, None] * np.cos(ang)[None, :, None] * u[:, None]
                + rads[:, 1, None, None] * np.sin(ang)[None, :, None] * b[:, None])
        verts = (centers[:, None] + ring).reshape(-1, 3)
        base = self.n
        ids = base + np.arange(r * n_around).reshape(r, n_around)
        nxt = np.roll(ids, -1, axis=1)
        quads_a = np.stack([ids[:-1], nxt[:-1], ids[1:]], -1).reshape(-1, 3)
        quads_b = np.stack([nxt[:-1], nxt[1:], ids[1:]], -1).reshape(-1, 3)
        cap0, cap1 = base + r * n_around, base + r * n_around + 1
        fan0 = np.stack([np.full(n_around, cap0), nxt[0], ids[0]], -1)
        fan1 = np.stack([np.full(n_around, cap1), ids[-1], nxt[-1]], -1)
        self.v += [verts, centers[:1] - tang[:1] * rads[0].min() * 0.5, centers[-1:] + tang[-1:] * rads[-1].min() * 0.5]
        self.f += [quads_a, quads_b, fan0, fan1]
        self.w += [np.repeat(weights, n_around, axis=0), weights[:1], weights[-1:]]
        self.axis += [np.repeat(centers, n_around, axis=0), centers[:1], centers[-1:]]
        self.part += [part] * (r * n_around + 2)
        self.ring_starts += [(int(i), n_around) for i in ids[1:-1, 0]]
        self.tips[part] = cap1
        self.n += r * n_around + 2


def _build_body(joints: np.ndarray, tips: dict) -> _Mesh:
    J = joints
    mesh = _Mesh()
    X, Y, Z = np.eye(3)
    dens = 40.0  # rings per metre on the big parts
    mesh.tube("torso", [(0, 0.80, 0), J[0], J[3], J[6], J[9], J[12]], [0, 0, 3, 6, 9],
              [(0.13, 0.10), (0.16, 0.11), (0.15, 0.10), (0.15, 0.105), (0.16, 0.11), (0.06, 0.055)],
              X, dens, 44)
    head_c = J[15] + (0, 0, 0.01)
    mesh.tube("head", [J[12], head_c, head_c + (0, 0.10, 0), head_c + (0, 0.21, 0)], [12, 15, 15],
              [(0.055, 0.055), (0.075, 0.095), (0.085, 0.10), (0.02, 0.03)], X, 95.0, 40)
    for side, sgn in (("left", 1), ("right", -1)):
        hip, knee, ankle, foot = (1, 4, 7, 10) if sgn > 0 else (2, 5, 8, 11)
        top = (J[hip][0] * 0.8, 0.94, 0)
        mesh.tube(f"{side}_leg", [top, J[hip], J[knee], J[ankle]], [0, hip, knee],
                  [(0.08, 0.08), (0.085, 0.085), (0.05, 0.05), (0.04, 0.04)], Z, dens * 1.1, 30)
        x = J[ankle][0]
        mesh.tube(f"{side}_foot", [(x, 0.05, -0.075), (x, 0.045, 0.0), J[foot], (x + sgn * 0.005, 0.025, 0.21)],
                  [ankle, ankle, foot], [(0.035, 0.035), (0.045, 0.04), (0.045, 0.025), (0.035, 0.012)],
                  X, 70.0, 20)
        col, sho, elb, wri = (13, 16, 18, 20) if sgn > 0 else (14, 17, 19, 21)
        start = (sgn * 0.02, 1.36, 0)
        palm = (sgn * 0.775, 1.40, 0.0)
        mesh.tube(f"{side}_arm", [start, J[col], J[sho], J[elb], J[wri], palm], [9, col, sho, elb, wri],
                  [(0.05, 0.05), (0.055, 0.06), (0.05, 0.05), (0.038, 0.04), (0.022, 0.03), (0.014, 0.045)],
                  Y, dens * 1.1, 24)
        off = 0 if sgn > 0 else 15
        for name, j0 in (("index", 25), ("middle", 28), ("pinky", 31), ("ring", 34), ("thumb", 37)):
            js = [j0 + off + k for k in range(3)]
            tip = tips[name] * (sgn, 1, 1)
            base = J[wri] + 0.4 * (J[js[0]] - J[wri])
            r = 0.0085 if name != "pinky" else 0.0075
            mesh.tube(f"{side}_{name}", [base, J[js[0]], J[js[1]], J[js[2]], tip], [wri] + js,
                      [(r * 1.2, r * 1.2), (r, r), (r * 0.95, r * 0.95), (r * 0.85, r * 0.85), (r * 0.7, r * 0.7)],
                      Y, 140.0, 10)
        eye = 23 if sgn > 0 else 24
        c = J[eye]
        mesh.tube(f"{side}_eye", [c - (0, 0, 0.012), c - (0, 0, 0.006), c, c + (0, 0, 0.006), c + (0, 0, 0.012)],
                  [eye] * 4, [(0.002, 0.002), (0.010, 0.010), (0.012, 0.012), (0.010, 0.010), (0.002, 0.002)],
                  X, 300.0, 12)
    return mesh


def _nonneg_regressor(verts: np.ndarray, joints: np.ndarray, k: int = 40) -> np.ndarray:
    """(J, V) rows that reproduce each joint as a convex (else affine) blend of its nearest vertices."""
    from scipy.optimize import nnls

    reg = np.zeros((len(joints), len(verts)))
    for j, p in enumerate(joints):
        nn = np.argsort(np.linalg.norm(verts - p, axis=1))[:k]
        a = np.vstack([verts[nn].T, 10.0 * np.ones(k)])
        b = np.append(p, 10.0)
        w, res = nnls(a, b)
        if res > 1e-9:
            w = np.linalg.lstsq(a, b, rcond=None)[0]
        reg[j, nn] = w
    return reg


def _closest_face(v: np.ndarray, faces: np.ndarray, candidates: np.ndarray, centroids: np.ndarray,
                  target: np.ndarray):
    """Face id (among candidates, with their centroids) nearest to target, and the target's
    clipped barycentrics in it."""
    d2 = ((centroids - target) ** 2).sum(axis=1)
    i = candidates[np.argmin(d2)]
    a, b, c = v[faces[i]]
    m = np.stack([b - a, c - a], axis=1)
    st = np.linalg.lstsq(m, target - a, rcond=None)[0]
    bary = np.clip(np.array([1 - st.sum(), st[0], st[1]]), 0, None)
    if bary.sum() < 1e-9:
        bary = np.ones(3)
    return int(i), bary / bary.sum()


def make_synthetic_smplx_arrays(num_betas: int = 10, num_expression: int = 10, seed: int = 0) -> dict:
    """Arrays in the SMPL-X .npz layout (keys v_template, f, shapedirs, posedirs, J_regressor,
    weights, kintree_table, lmk_*, dynamic_lmk_*, hands_*); shapedirs = betas then expression."""
    if (num_betas, num_expression) not in ((10, 10), (300, 100), (300, 10), (10, 100)):
        raise ValueError("num_betas must be 10 or 300 and num_expression 10 or 100")
    rng = np.random.default_rng(seed)
    joints, tips = _rest_joints()
    mesh = _build_body(joints, tips)
    v = np.concatenate(mesh.v)
    f = np.concatenate(mesh.f)
    w = np.concatenate(mesh.w)
    axis = np.concatenate(mesh.axis)
    part = np.array(mesh.part)
    if len(v) > NUM_VERTICES:
        raise AssertionError(f"synthetic body has {len(v)} vertices, more than {NUM_VERTICES}")

    # Reach exactly 10475 vertices by splitting torso/leg triangles at their centroids.
    body_faces = np.flatnonzero(np.isin(part[f[:, 0]], ["torso", "left_leg", "right_leg"]))
    n_add = NUM_VERTICES - len(v)
    split = rng.choice(body_faces, size=n_add, replace=False)
    new_ids = len(v) + np.arange(n_add)
    tri = f[split]
    v = np.concatenate([v, v[tri].mean(axis=1)])
    w = np.concatenate([w, w[tri].mean(axis=1)])
    axis = np.concatenate([axis, axis[tri].mean(axis=1)])
    part = np.concatenate([part, part[tri[:, 0]]])
    keep = np.ones(len(f), bool)
    keep[split] = False
    f = np.concatenate([f[keep]] + [np.stack([tri[:, a], tri[:, b], new_ids], -1) for a, b in ((0, 1), (1, 2), (2, 0))])
    # Reach exactly 20908 faces: close interior rings with fans (like the neck seam), or open
    # a small hole in the torso's back when over.
    diff = NUM_FACES - len(f)
    extra = []
    for start, n in mesh.ring_starts:
        if len(extra) >= diff:
            break
        extra += [(start, start + i, start + i + 1) for i in range(1, n - 1)]
    if diff > 0:
        f = np.concatenate([f, np.array(extra[:diff])])
    elif diff < 0:
        back = np.flatnonzero((part[f[:, 0]] == "torso") & (v[f[:, 0], 2] < -0.05))
        f = np.delete(f, back[: -diff], axis=0)

    # Nose: a smooth bump on the head front below the eyes.
    nose_tip = joints[15] + (0, 0.03, 0.12)
    head = part == "head"
    d = np.linalg.norm(v - nose_tip, axis=1)
    bump = head & (d < 0.03) & (v[:, 2] > 0)
    v[bump, 2] += 0.02 * (1 - d[bump] / 0.03) ** 2
    # Lower face follows the jaw.
    jaw_zone = head & (v[:, 1] < joints[22][1] + 0.005) & (v[:, 2] > 0.0)
    s = np.clip((joints[22][1] + 0.005 - v[jaw_zone, 1]) / 0.03, 0, 1)
    w[jaw_zone] *= (1 - s)[:, None]
    w[jaw_zone, 22] += s

    # Place the named keypoint vertices: pick the best vertex, then permute ids so it gets its id.
    def pick(mask, target):
        idx = np.flatnonzero(mask)
        return idx[np.argmin(np.linalg.norm(v[idx] - target, axis=1))]

    chosen = {"nose": pick(head, nose_tip + (0, 0, 0.05))}
    for s_, sgn in (("l", 1), ("r", -1)):
        side = "left" if sgn > 0 else "right"
        e = joints[23 if sgn > 0 else 24]
        chosen[f"{s_}eye"] = pick(part == f"{side}_eye", e + (0, 0, 0.02))
        chosen[f"{s_}ear"] = pick(head, joints[15] + (sgn * 0.12, 0.05, 0.0))
        ank = joints[7 if sgn > 0 else 8]
        foot = part == f"{side}_foot"
        S = s_.upper()
        chosen[f"{S}BigToe"] = pick(foot, (ank[0] - sgn * 0.025, 0.02, 0.22))
        chosen[f"{S}SmallToe"] = pick(foot, (ank[0] + sgn * 0.04, 0.02, 0.17))
        chosen[f"{S}Heel"] = pick(foot, (ank[0], 0.0, -0.09))
        for name in ("thumb", "index", "middle", "ring", "pinky"):
            chosen[f"{s_}{name}"] = mesh.tips[f"{side}_{name}"]
    order = np.full(NUM_VERTICES, -1)
    for name, vid in VERTEX_IDS.items():
        order[vid] = chosen[name]
    rest = np.setdiff1d(np.arange(NUM_VERTICES), list(chosen.values()))
    order[order < 0] = rest
    inv = np.empty_like(order)
    inv[order] = np.arange(NUM_VERTICES)
    v, w, axis, part = v[order], w[order], axis[order], part[order]
    f = inv[f]

    v_world = v + (0, FLOOR_Y, 0)
    joints_world = joints + (0, FLOOR_Y, 0)
    reg = _nonneg_regressor(v_world, joints_world)

    # Shape directions (metres per unit beta): stature, girth, limb length, then smooth fields.
    radial = v - axis
    arms = np.array(["arm" in p or p.split("_")[-1] in ("index", "middle", "ring", "pinky", "thumb") for p in part])
    sd = np.zeros((NUM_VERTICES, 3, num_betas))
    sd[:, 1, 0] = 0.04 * v[:, 1]
    sd[:, [0, 2], 0] = 0.01 * v[:, [0, 2]]
    sd[:, :, 1] = 0.12 * radial
    sd[arms, 0, 2] = 0.03 * (v[arms, 0] - np.sign(v[arms, 0]) * 0.15)
    k = np.arange(3, num_betas)
    freq = rng.normal(size=(len(k), 3)) * 2.0
    phase = rng.uniform(0, 2 * np.pi, len(k))
    amp = 0.012 / (1 + 0.1 * (k - 3))
    field = np.sin(v @ freq.T + phase) * amp  # (V, K)
    sd[:, :, 3:] = radial[:, :, None] / 0.1 * field[:, None, :] * 0.3
    # Expression directions: smooth fields on the face, strongest at the mouth.
    face_mask = head * np.clip(v[:, 2] / 0.06, 0, 1) * np.clip((1.64 - v[:, 1]) / 0.06, 0, 1)
    ed = np.zeros((NUM_VERTICES, 3, num_expression))
    ed[:, 1, 0] = -0.01 * face_mask * np.clip((joints[22][1] - v[:, 1]) / 0.03, 0, 1)  # mouth open
    ke = np.arange(1, num_expression)
    freq_e = rng.normal(size=(len(ke), 3)) * 25.0
    dirs_e = rng.normal(size=(len(ke), 3))
    dirs_e /= np.linalg.norm(dirs_e, axis=1, keepdims=True)
    amp_e = 0.004 / (1 + 0.05 * (ke - 1))
    fe = np.sin(v @ freq_e.T + rng.uniform(0, 2 * np.pi, len(ke))) * amp_e * face_mask[:, None]
    ed[:, :, 1:] = fe[:, None, :] * dirs_e.T[None]
    # Pose blend shapes: a few millimetres along the surface normal per unit (R - I) entry,
    # on the vertices each joint moves.
    coef = rng.normal(size=(NUM_JOINTS - 1, 9)) * 0.004
    nrm = radial / np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-6)
    pd = (w[:, 1:, None] * coef[None]).reshape(NUM_VERTICES, 1, -1) * nrm[:, :, None]

    # Face landmarks (51 iBUG inner points) and the dynamic contour, on the head front.
    head_faces = np.flatnonzero(head[f[:, 0]] & head[f[:, 1]] & head[f[:, 2]])
    front = head_faces[v[f[head_faces]].mean(axis=1)[:, 2] > 0.0]
    hc = joints[15]
    eye_y, nose_y, mouth_y = 1.60, 1.555, 1.525
    pts2d = []
    pts2d += [(-0.065 + 0.012 * i, eye_y + 0.022 + 0.004 * np.sin(np.pi * i / 4)) for i in range(5)]
    pts2d += [(0.017 + 0.012 * i, eye_y + 0.022 + 0.004 * np.sin(np.pi * i / 4)) for i in range(5)]
    pts2d += [(0.0, eye_y - 0.012 * i) for i in range(4)]
    pts2d += [(-0.016 + 0.008 * i, nose_y - 0.002 * (2 - abs(i - 2))) for i in range(5)]
    for cx in (-0.032, 0.032):
        pts2d += [(cx + 0.014 * np.cos(a), eye_y + 0.006 * np.sin(a))
                  for a in np.pi - np.linspace(0, 2 * np.pi, 6, endpoint=False)]
    for n, rx, ry in ((12, 0.025, 0.010), (8, 0.016, 0.004)):  # outer then inner lip
        pts2d += [(rx * np.cos(a), mouth_y + ry * np.sin(a)) for a in np.pi - np.linspace(0, 2 * np.pi, n, endpoint=False)]
    lmk_faces, lmk_bary = [], []
    front_c = v[f[front]].mean(axis=1)
    head_c = v[f[head_faces]].mean(axis=1)
    for x, y in pts2d:
        fi, bc = _closest_face(v, f, front, front_c, np.array((x, y, hc[2] + 0.12)))
        lmk_faces.append(fi)
        lmk_bary.append(bc)
    n_bins, half = 79, 39
    dyn_faces = np.zeros((n_bins, 17), np.int64)
    dyn_bary = np.zeros((n_bins, 17, 3))
    for b in range(n_bins):
        yaw = b if b <= half else -(b - half)
        for i in range(17):
            phi = np.deg2rad(np.clip(-80 + 10 * i + 0.5 * yaw, -88, 88))
            y = 1.48 + 0.10 * abs(np.cos(np.pi * i / 16))
            target = hc + (0.09 * np.sin(phi), y - hc[1], 0.11 * np.cos(phi))
            dyn_faces[b, i], dyn_bary[b, i] = _closest_face(v, f, head_faces, head_c, target)

    # Hand PCA: an orthonormal basis and a mildly curled mean pose.
    comps = {s_: np.linalg.qr(rng.normal(size=(45, 45)))[0].T for s_ in "lr"}
    mean_l = np.tile([0.0, 0.0, 0.15], 15) + rng.normal(size=45) * 0.02
    kintree = np.stack([np.where(PARENTS < 0, 2**32 - 1, PARENTS), np.arange(NUM_JOINTS)]).astype(np.int64)
    return {
        "v_template": v_world.astype(np.float64),
        "f": f.astype(np.uint32),
        "shapedirs": np.concatenate([sd, ed], axis=2).astype(np.float32),
        "posedirs": pd.astype(np.float32),
        "J_regressor": reg,
        "weights": w / w.sum(axis=1, keepdims=True),
        "kintree_table": kintree,
        "lmk_faces_idx": np.array(lmk_faces, np.int64),
        "lmk_bary_coords": np.array(lmk_bary),
        "dynamic_lmk_faces_idx": dyn_faces,
        "dynamic_lmk_bary_coords": dyn_bary,
        "hands_componentsl": comps["l"], "hands_componentsr": comps["r"],
        "hands_meanl": mean_l, "hands_meanr": mean_l * np.tile([1.0, -1.0, -1.0], 15),
        "hands_coeffsl": rng.normal(size=(16, 45)) * 0.3, "hands_coeffsr": rng.normal(size=(16, 45)) * 0.3,
    }


class _FakeChumpy:
    """Pickles like chumpy.ch.Ch (object state {'x': array}) so loaders meet chumpy-style pickles."""

    def __init__(self, x):
        self.x = x


def _dump_pkl(arrays: dict, path: Path, chumpy: bool) -> None:
    import scipy.sparse

    data = dict(arrays)
    data["J_regressor"] = scipy.sparse.csc_matrix(arrays["J_regressor"])
    if not chumpy:
        with open(path, "wb") as fh:
            pickle.dump(data, fh, protocol=2)
        return
    # Register a stand-in chumpy.ch module for the duration of the dump only.
    mod_pkg, mod = types.ModuleType("chumpy"), types.ModuleType("chumpy.ch")
    _FakeChumpy.__module__, _FakeChumpy.__qualname__, _FakeChumpy.__name__ = "chumpy.ch", "Ch", "Ch"
    mod.Ch = _FakeChumpy
    saved = {k: sys.modules.get(k) for k in ("chumpy", "chumpy.ch")}
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = mod_pkg, mod
    try:
        for key in ("shapedirs", "posedirs", "v_template", "weights"):
            data[key] = _FakeChumpy(arrays[key])
        with open(path, "wb") as fh:
            pickle.dump(data, fh, protocol=2)
    finally:
        for k, m in saved.items():
            if m is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = m


def write_synthetic_smplx(out: str | Path, fmt: str = "npz", num_betas: int = 10, num_expression: int = 10,
                          seed: int = 0, chumpy: bool = False, gender: str = "NEUTRAL",
                          arrays: dict | None = None) -> Path:
    """Write SMPLX_{gender}.{fmt} into folder `out` (created); returns the file path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    arrays = arrays if arrays is not None else make_synthetic_smplx_arrays(num_betas, num_expression, seed)
    path = out / f"SMPLX_{gender.upper()}.{fmt}"
    if fmt == "npz":
        np.savez(path, **arrays)
    elif fmt == "pkl":
        _dump_pkl(arrays, path, chumpy)
    else:
        raise ValueError(f"format must be npz or pkl, got {fmt!r}")
    return path


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out_dir")
    ap.add_argument("--betas", type=int, default=10, choices=(10, 300))
    ap.add_argument("--expr", type=int, default=10, choices=(10, 100))
    ap.add_argument("--format", default="npz", choices=("npz", "pkl", "both"))
    ap.add_argument("--chumpy", action="store_true", help="pkl: store some arrays as chumpy-style objects")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    arrays = make_synthetic_smplx_arrays(a.betas, a.expr, a.seed)
    for fmt in (("npz", "pkl") if a.format == "both" else (a.format,)):
        print(write_synthetic_smplx(a.out_dir, fmt, chumpy=a.chumpy, arrays=arrays))


if __name__ == "__main__":
    sys.exit(run_tool("tools/make_synthetic_smplx.py", main))
