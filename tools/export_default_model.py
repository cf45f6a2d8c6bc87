"""Export streamcap's embedded default body model from the `anny` package (run once, offline).

    pip install anny==0.6.2            # export-time only; streamcap never imports anny at run time
    python tools/export_default_model.py

Writes streamcap/body/data/default_model.npz (+ PROVENANCE.md beside it). What it does (see
docs/BODY_MODELS.md for the tables):

1. Builds `anny.Anny(rig="soma", topology="soma", facial_actions="all")` (18 056 vertices, 78
   bones) and samples phenotypes from anny's WHO-calibrated `SimpleShapeDistribution` restricted to
   adults (morphological age uniform in [18, 80] years), fixed torch seed.
2. Converts anny's frame (z up, facing -y, subject's left +x) to the SMPL-X frame (y up, facing
   +z, subject's left +x): p_smplx = (x, z, -y).
3. Maps the 78 soma bones onto the 55 SMPL-X joints (SOMA_TO_SMPLX): every soma bone's skinning
   weight goes to one SMPL-X joint (merged bones sum); SMPL-X joint positions are the heads of
   the primary soma bones (soma's first finger bone is the metacarpal, so SMPL-X `index1` is
   soma `Index2`, etc.).
4. Re-poses every sampled rest mesh from anny's A-pose into the SMPL-X T-pose (upper arm, forearm
   and hand along +-x; one fixed set of rotations computed on the mean shape, applied with LBS on
   the merged weights), so SMPL-X pose parameters mean the same on both models.
5. Linear shape space: PCA of the T-posed sample meshes, scaled so betas are unit variance over
   the sampled population; held-out meshes measure its error.
6. J_regressor: per joint, least-squares weights (sum 1) over the vertices skinned to that joint
   or its parent, fitted so joints follow the shape.
7. Expression space: anny's 52 facial-action blendshapes (ARKit names, meaningful in [0, 1]),
   as-is, in the SMPL-X frame.
8. wholebody135 keypoint map (BODY_25, 2 x 21 hand points, 68 face points) by the geometric rules
   in `keypoint_map` (documented there and in docs/BODY_MODELS.md).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # torch is imported lazily at export time
    import torch

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
from streamcap.body.skeleton import JOINT_NAMES, PARENTS  # noqa: E402
from streamcap.keypoints import wholebody135 as wb  # noqa: E402
from streamcap.console import run_tool  # noqa: E402

DATA_DIR = REPO / "streamcap" / "body" / "data"
J = {n: i for i, n in enumerate(JOINT_NAMES)}

# anny (z up, facing -y) -> SMPL-X (y up, facing +z); left stays +x.
AXES = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def _both_sides(table: dict[str, str]) -> dict[str, str]:
    """Expand "{S}" (soma: Left/Right) and "{s}" (SMPL-X: left_/right_) in keys and values."""
    out = {}
    for key, value in table.items():
        for big, small in (("Left", "left_"), ("Right", "right_")):
            out[key.replace("{S}", big).replace("{s}", small)] = value.replace("{S}", big).replace("{s}", small)
    return out


FINGERS = ("index", "middle", "ring", "pinky")
# soma bone -> SMPL-X joint that receives its skinning weight (merged bones add up).
SOMA_TO_SMPLX = {
    "Root": "pelvis", "Hips": "pelvis", "Spine1": "spine1", "Spine2": "spine2", "Chest": "spine3",
    "Neck1": "neck", "Neck2": "neck", "Head": "head", "HeadEnd": "head", "Jaw": "jaw",
    "LeftEye": "left_eye", "RightEye": "right_eye",
    **_both_sides({
        "{S}Shoulder": "{s}collar", "{S}Arm": "{s}shoulder", "{S}ForeArm": "{s}elbow",
        "{S}Hand": "{s}wrist", "{S}HandThumb1": "{s}thumb1", "{S}HandThumb2": "{s}thumb2",
        "{S}HandThumb3": "{s}thumb3", "{S}HandThumbEnd": "{s}thumb3",
        # soma's first finger bone is the metacarpal (inside the palm): it moves with the wrist.
        **{f"{{S}}Hand{f.capitalize()}1": "{s}wrist" for f in FINGERS},
        **{f"{{S}}Hand{f.capitalize()}{k + 1}": f"{{s}}{f}{k}" for f in FINGERS for k in (1, 2, 3)},
        **{f"{{S}}Hand{f.capitalize()}End": f"{{s}}{f}3" for f in FINGERS},
        "{S}Leg": "{s}hip", "{S}Shin": "{s}knee", "{S}Foot": "{s}ankle", "{S}ToeBase": "{s}foot",
        "{S}ToeEnd": "{s}foot",
    }),
}
# SMPL-X joint -> the soma bone whose head is its position.
PRIMARY = {
    "pelvis": "Hips", "spine1": "Spine1", "spine2": "Spine2", "spine3": "Chest", "neck": "Neck1",
    "head": "Head", "jaw": "Jaw", "left_eye": "LeftEye", "right_eye": "RightEye",
    **_both_sides({
        "{s}collar": "{S}Shoulder", "{s}shoulder": "{S}Arm", "{s}elbow": "{S}ForeArm", "{s}wrist": "{S}Hand",
        "{s}thumb1": "{S}HandThumb1", "{s}thumb2": "{S}HandThumb2", "{s}thumb3": "{S}HandThumb3",
        **{f"{{s}}{f}{k}": f"{{S}}Hand{f.capitalize()}{k + 1}" for f in FINGERS for k in (1, 2, 3)},
        "{s}hip": "{S}Leg", "{s}knee": "{S}Shin", "{s}ankle": "{S}Foot", "{s}foot": "{S}ToeBase",
    }),
}
assert sorted(PRIMARY) == sorted(JOINT_NAMES) and set(SOMA_TO_SMPLX.values()) == set(JOINT_NAMES)


# ----------------------------------------------------------------------------------------------
# Linear blend skinning with world-aligned joint frames (the SMPL-X formulation).

def rodrigues(v: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(v)
    if theta < 1e-12:
        return np.eye(3)
    k = v / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx


def align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking direction a onto direction b."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    return rodrigues(axis / max(s, 1e-12) * np.arctan2(s, c))


def lbs(vertices: np.ndarray, joints: np.ndarray, local_rot: np.ndarray, weights: np.ndarray):
    """vertices (N, V, 3), joints (N, 55, 3) at rest, local_rot (55, 3, 3), weights (V, 55) ->
    posed (vertices (N, V, 3), joints (N, 55, 3)); x -> sum_j w_j (G_j (x - j_j) + posed j_j)."""
    g_rot = np.zeros((55, 3, 3))
    posed = np.zeros_like(joints)
    for j in range(55):
        p = PARENTS[j]
        if p < 0:
            g_rot[j], posed[:, j] = local_rot[j], joints[:, j]
        else:
            g_rot[j] = g_rot[p] @ local_rot[j]
            posed[:, j] = posed[:, p] + (joints[:, j] - joints[:, p]) @ g_rot[p].T
    t = posed - np.einsum("jab,njb->nja", g_rot, joints)  # (N, 55, 3)
    blended = (weights @ g_rot.reshape(55, 9)).reshape(-1, 3, 3)  # (V, 3, 3)
    out = np.einsum("vab,nvb->nva", blended, vertices) + np.einsum("vj,nja->nva", weights, t)
    return out, posed


# ----------------------------------------------------------------------------------------------
# anny access (export time only).

def load_anny():
    import anny
    import torch

    model = anny.Anny(rig="soma", topology="soma", facial_actions="all", phenotype_blendshapes="original")
    return model.to(dtype=torch.float64)


def sample_phenotypes(model, n: int, seed: int) -> "torch.Tensor":
    """(n, P) anny phenotype parameters of adults (morphological age 18-80 y), fixed seed."""
    import torch
    from anny.shape_distribution import SimpleShapeDistribution

    torch.manual_seed(seed)
    age = torch.distributions.Uniform(torch.tensor(18.0, dtype=model.dtype), torch.tensor(80.0, dtype=model.dtype))
    _, kw = SimpleShapeDistribution(model, morphological_age_distribution=age).sample(n)
    return torch.stack([kw[k] for k in model.phenotype_labels], dim=1)


def anny_rest(model, phenotypes, facial_actions=None):
    """phenotypes (N, P) -> rest vertices (N, V, 3) and soma bone heads (N, 78, 3), SMPL-X frame."""
    import torch

    n = phenotypes.shape[0]
    fa = torch.zeros(n, len(model.facial_action_labels), dtype=model.dtype) if facial_actions is None else facial_actions
    with torch.no_grad():
        coeffs = model._get_phenotype_blendshape_coefficients(phenotypes, torch.zeros(n, 0, dtype=model.dtype), fa)
        rest = model.get_rest_model(coeffs)
    return rest["rest_vertices"].numpy() @ AXES.T, rest["rest_bone_heads"].numpy() @ AXES.T


def merged_weights(model) -> np.ndarray:
    """(V, 55) LBS weights: each soma bone's weight summed into its SMPL-X joint."""
    idx = model.vertex_bone_indices.numpy()
    w = model.vertex_bone_weights.numpy()
    bone_to_joint = np.array([J[SOMA_TO_SMPLX[b]] for b in model.bone_labels])
    out = np.zeros((idx.shape[0], 55))
    np.add.at(out, (np.repeat(np.arange(idx.shape[0]), idx.shape[1]), bone_to_joint[idx].ravel()), w.ravel())
    return out / out.sum(1, keepdims=True)


def smplx_joints(model, heads: np.ndarray) -> np.ndarray:
    """(N, 78, 3) soma bone heads -> (N, 55, 3) SMPL-X joints (PRIMARY table)."""
    return heads[:, [model.bone_labels.index(PRIMARY[n]) for n in JOINT_NAMES]]


# ----------------------------------------------------------------------------------------------
# Model construction.

def tpose_rotations(joints: np.ndarray) -> tuple[np.ndarray, dict]:
    """(55, 3) A-pose joints of the mean shape -> local rotations (55, 3, 3) putting upper arm,
    forearm and hand along +-x with the palm facing down (SMPL-X rest)."""
    rot = np.tile(np.eye(3), (55, 1, 1))
    report = {}
    for side, sx in (("left", 1.0), ("right", -1.0)):
        x = np.array([sx, 0.0, 0.0])
        sh, el, wr = (J[f"{side}_{n}"] for n in ("shoulder", "elbow", "wrist"))
        g_sh = align(joints[el] - joints[sh], x)
        g_el = align(joints[wr] - joints[el], x)
        hand = joints[J[f"{side}_middle1"]] - joints[wr]
        g_wr = align(hand, x)
        across = joints[J[f"{side}_index1"]] - joints[J[f"{side}_pinky1"]]
        palm = sx * np.cross(hand, across)  # palm normal, -y when the palm faces down
        p = g_wr @ palm
        twist = np.arctan2(p[2], -p[1]) * sx  # rotation about x that brings p onto -y
        g_wr = rodrigues(x * twist) @ g_wr
        rot[sh], rot[el], rot[wr] = g_sh, g_sh.T @ g_el, g_el.T @ g_wr
        report[side] = {n: float(np.degrees(np.linalg.norm(_rotvec(r)))) for n, r in
                        (("shoulder", rot[sh]), ("elbow", rot[el]), ("wrist", rot[wr]))}
    return rot, report


def _rotvec(r: np.ndarray) -> np.ndarray:
    angle = np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))
    if angle < 1e-9:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * np.sin(angle))
    return axis * angle


def pca_shape_space(train: np.ndarray, num: int):
    """train (N, V, 3) -> mean (V, 3), shapedirs (V, 3, num) scaled to unit-variance betas."""
    x = train.reshape(train.shape[0], -1)
    mean = x.mean(0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    scale = s[:num] / np.sqrt(x.shape[0] - 1)
    dirs = (vt[:num] * scale[:, None]).T.reshape(train.shape[1], 3, num)
    return mean.reshape(-1, 3), dirs, s


def shape_errors_mm(mean, dirs, test: np.ndarray, counts) -> dict:
    """Held-out reconstruction error of the shape space (least-squares betas), mm."""
    d = dirs.reshape(-1, dirs.shape[2])
    out = {}
    for k in counts:
        a = d[:, :k]
        betas = np.linalg.lstsq(a, (test.reshape(len(test), -1) - mean.reshape(-1)).T, rcond=None)[0]
        rec = (a @ betas).T + mean.reshape(-1)
        err = np.linalg.norm((rec - test.reshape(len(test), -1)).reshape(len(test), -1, 3), axis=2) * 1e3
        out[k] = {"mean_mm": float(err.mean()), "max_mm": float(err.max())}
    return out


def fit_joint_regressor(verts: np.ndarray, joints: np.ndarray, weights: np.ndarray, support_size: int = 96):
    """verts (N, V, 3), joints (N, 55, 3) -> J_regressor (55, V): per joint, weights summing to 1
    over the `support_size` vertices nearest to it (mean shape) among those skinned (> 0.1) to the
    joint, its parent or a child; least squares over the samples with a small ridge."""
    n, v, _ = verts.shape
    reg = np.zeros((55, v))
    mean_v, mean_j = verts.mean(0), joints.mean(0)
    for j in range(55):
        family = [j] + ([PARENTS[j]] if PARENTS[j] >= 0 else []) + [c for c in range(55) if PARENTS[c] == j]
        cand = np.flatnonzero(weights[:, family].sum(1) > 0.1)
        if cand.size < support_size:
            cand = np.arange(v)
        dist = np.linalg.norm(mean_v[cand] - mean_j[j], axis=1)
        sup = cand[np.argsort(dist)[:support_size]]
        a = verts[:, sup].transpose(0, 2, 1).reshape(3 * n, -1)  # rows: (sample, coord)
        b = joints[:, j].reshape(3 * n)
        k = sup.size
        ata = a.T @ a
        lam = 1e-8 * np.trace(ata) / k
        kkt = np.zeros((k + 1, k + 1))
        kkt[:k, :k] = 2 * (ata + lam * np.eye(k))
        kkt[:k, k] = kkt[k, :k] = 1.0
        rhs = np.concatenate([2 * (a.T @ b + lam / k), [1.0]])
        reg[j, sup] = np.linalg.solve(kkt, rhs)[:k]
    return reg


# ----------------------------------------------------------------------------------------------
# wholebody135 keypoint map (on the T-posed mean shape, SMPL-X frame: x left, y up, z front).

# Canonical 2D layouts (x toward the subject's left, y up; iBUG order, image-left first).
# Eye points in units of the eye's half width, centred on the eye (36-41 right eye, 42-47 left).
EYE_UV = ((-1.0, 0.0), (-0.35, 0.32), (0.35, 0.32), (1.0, 0.0), (0.35, -0.28), (-0.35, -0.28))
# Outer lips 48-59 and inner lips 60-67, in units of the mouth's half width (corner to centre).
MOUTH_UV = ((-1.0, 0.0), (-0.6, 0.25), (-0.25, 0.36), (0.0, 0.3), (0.25, 0.36), (0.6, 0.25),
            (1.0, 0.0), (0.6, -0.3), (0.3, -0.42), (0.0, -0.45), (-0.3, -0.42), (-0.6, -0.3),
            (-0.85, 0.0), (-0.35, 0.08), (0.0, 0.08), (0.35, 0.08), (0.85, 0.0), (0.35, -0.08),
            (0.0, -0.08), (-0.35, -0.08))
# Nose base 31-35: x in units of the inter-ocular distance.
NOSE_BASE_X = (-0.2, -0.1, 0.0, 0.1, 0.2)


def keypoint_map(v: np.ndarray, joints: np.ndarray, w: np.ndarray, expr: np.ndarray, expr_labels):
    """Returns keypoint_vertex_weights (135, V), keypoint_joint_weights (135, 55), and a dict of
    the rule used per keypoint. v (V, 3) mean T-pose mesh, joints (55, 3), w (V, 55) weights,
    expr (V, 3, E) facial actions."""
    kv = np.zeros((135, v.shape[0]))
    kj = np.zeros((135, 55))
    rule = {}

    def set_joint(name, joint):
        kj[wb.index(name), J[joint]] = 1.0
        rule[name] = f"joint {joint}"

    def set_vertices(name, ids, why):
        ids = np.atleast_1d(ids)
        kv[wb.index(name), ids] = 1.0 / ids.size
        rule[name] = why

    for kp, joint in (("neck", "neck"), ("mid_hip", "pelvis")):
        set_joint(kp, joint)
    for side in ("left", "right"):
        for kp, joint in (("shoulder", "shoulder"), ("elbow", "elbow"), ("wrist", "wrist"),
                          ("hip", "hip"), ("knee", "knee"), ("ankle", "ankle")):
            set_joint(f"{side}_{kp}", f"{side}_{joint}")

    disp = {name: np.linalg.norm(expr[:, :, i], axis=1) for i, name in enumerate(expr_labels)}
    head = w[:, [J["head"], J["jaw"], J["left_eye"], J["right_eye"]]].sum(1) > 0.5
    eye_r, eye_l = joints[J["right_eye"]], joints[J["left_eye"]]
    iod = np.linalg.norm(eye_l - eye_r)
    mid = 0.5 * (eye_l + eye_r)
    front = head & (v[:, 2] > mid[2] - 0.5 * iod)
    front_ids = np.flatnonzero(front)

    def front_vertex(x, y, k=8):
        """The visible (max z) vertex among the k front-face vertices nearest to (x, y) in the front view."""
        d = (v[front_ids, 0] - x) ** 2 + (v[front_ids, 1] - y) ** 2
        near = front_ids[np.argsort(d)[:k]]
        return int(near[np.argmax(v[near, 2])])

    def region(label, frac, sign):
        """Front vertices on one side of the midline (sign +1: subject's left) that the facial
        action `label` moves by at least `frac` of its maximum."""
        side = sign * (v[:, 0] - mid[0]) > 0
        return np.flatnonzero(front & side & (disp[label] >= frac * disp[label][front & side].max()))

    # Nose tip (face 30, BODY_25 nose): most anterior front vertex near the midline, below the eyes.
    cand = front_ids[(np.abs(v[front_ids, 0] - mid[0]) < 0.15 * iod) & (v[front_ids, 1] < mid[1])
                     & (v[front_ids, 1] > mid[1] - 1.0 * iod)]
    tip = int(cand[np.argmax(v[cand, 2])])
    # Mouth corners: the vertices each smile blendshape moves most; the one at -x is the right corner.
    corners = sorted((int(np.argmax(np.where(front, disp[f"mouthSmile{s}"], 0))) for s in ("Left", "Right")),
                     key=lambda i: v[i, 0])
    mouth_c = 0.5 * (v[corners[0]] + v[corners[1]])
    mouth_half = 0.5 * abs(v[corners[1], 0] - v[corners[0], 0])

    face = {}
    # Eyes: centred on the eye joint; half width = distance from it to the outer end of the region
    # the eye's blink moves (>= 20 % of its maximum; its inner end also covers the nose side, so it
    # is not used). anny's "Left" is the subject's left, checked below.
    for first, side, label in ((36, "right", "eyeBlinkRight"), (42, "left", "eyeBlinkLeft")):
        sign = 1.0 if side == "left" else -1.0
        if sign * (v[np.argmax(np.where(front, disp[label], 0)), 0] - mid[0]) <= 0:
            raise SystemExit(f"{label} moves the other eye most: check anny's left/right naming")
        lid = region(label, 0.2, sign)
        c = joints[J[f"{side}_eye"]]
        half = np.max(sign * (v[lid, 0] - c[0]))
        for i, (u, t) in enumerate(EYE_UV):
            face[first + i] = (front_vertex(c[0] + u * half, c[1] + t * half),
                               f"eye {side}: joint-centred, blink-region half width, canonical ({u}, {t})")
    # Brows: 5 points per brow evenly over the x extent of the browDown region, each the vertex
    # that blendshape moves most within its x slice (17-21 right brow outer->inner, 22-26 left inner->outer).
    for first, label, sign in ((17, "browDownRight", -1.0), (22, "browDownLeft", 1.0)):
        reg = region(label, 0.3, sign)
        x0, x1 = v[reg, 0].min(), v[reg, 0].max()
        for i, x in enumerate(np.linspace(x0, x1, 5)):
            sl = reg[np.abs(v[reg, 0] - x) <= (x1 - x0) / 8 + 1e-9]
            face[first + i] = (int(sl[np.argmax(disp[label][sl])]), f"brow: max {label} in x slice {i}")
    # Nose bridge 27-30 from the nasion (midline at eye height) down to the tip; base 31-35 at
    # 40 % of the way from the tip to the mouth-corner line.
    for i, t in enumerate((0.0, 1 / 3, 2 / 3)):
        face[27 + i] = (front_vertex(mid[0], mid[1] + t * (v[tip, 1] - mid[1])), f"nose bridge {t:.2f}")
    face[30] = (tip, "nose tip: most anterior midline vertex below the eyes")
    y_base = v[tip, 1] - 0.4 * (v[tip, 1] - mouth_c[1])
    for i, x in enumerate(NOSE_BASE_X):
        face[31 + i] = (front_vertex(mid[0] + x * iod, y_base), f"nose base x={x} iod")
    for i, (u, t) in enumerate(MOUTH_UV):
        idx = 48 + i
        vid = corners[0] if idx == 48 else corners[1] if idx == 54 else \
            front_vertex(mouth_c[0] + u * mouth_half, mouth_c[1] + t * mouth_half)
        face[idx] = (vid, "mouth corner: argmax mouthSmile" if idx in (48, 54) else f"lips canonical ({u}, {t})")
    # Jaw contour 0-16: chin (8) = lowest jaw-skinned midline vertex in front of the ears; the others
    # are the front-view silhouette (extreme x) at heights from 0.15 iod below the eyes down to the
    # chin, spaced by an ellipse (sin of 0..90 deg), restricted to vertices in front of the ear tragus.
    jawv = np.flatnonzero((w[:, J["jaw"]] + w[:, J["head"]] > 0.5) & (v[:, 2] > mid[2] - 0.5 * iod))
    midline = jawv[np.abs(v[jawv, 0] - mid[0]) < 0.05 * iod]
    chin = int(midline[np.argmin(v[midline, 1])])
    face[8] = (chin, "chin: lowest midline head/jaw vertex")
    y_top = mid[1] - 0.15 * iod
    for i in range(8):
        y = y_top - (y_top - v[chin, 1]) * np.sin(np.radians(90.0 * i / 8))
        band = jawv[np.abs(v[jawv, 1] - y) < 0.04 * iod]
        face[i] = (int(band[np.argmin(v[band, 0])]), f"contour: silhouette min x at height {i}/8")
        face[16 - i] = (int(band[np.argmax(v[band, 0])]), f"contour: silhouette max x at height {i}/8")
    for i in range(68):
        vid, why = face[i]
        set_vertices(f"face_{i:02d}", vid, why)
    set_vertices("nose", tip, "= face 30")

    # BODY_25 eyes: the visible surface in front of the eyeball centre.
    for side in ("left", "right"):
        c = joints[J[f"{side}_eye"]]
        set_vertices(f"{side}_eye", front_vertex(c[0], c[1]), "visible vertex in front of the eye joint")
    # Ears: mean of the head vertices within 1 cm of the most lateral point, between 0.5 iod below
    # and the eye height.
    band = np.flatnonzero(head & (v[:, 1] < mid[1]) & (v[:, 1] > mid[1] - 0.5 * iod))
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        x = sgn * v[band, 0]
        set_vertices(f"{side}_ear", band[x >= x.max() - 0.01], "mean of vertices within 1 cm of the most lateral head point")
    # Feet: big/small toe = most anterior vertex of the medial/lateral third of the toe segment;
    # heel = most posterior ankle-skinned vertex within 3 cm of the sole.
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        toe = np.flatnonzero(w[:, J[f"{side}_foot"]] > 0.5)
        lat = sgn * v[toe, 0]  # larger = more lateral
        lo, hi = lat.min(), lat.max()
        med = toe[lat <= lo + (hi - lo) / 3]
        lateral = toe[lat >= hi - (hi - lo) / 3]
        set_vertices(f"{side}_big_toe", med[np.argmax(v[med, 2])], "most anterior vertex, medial third of the toes")
        set_vertices(f"{side}_small_toe", lateral[np.argmax(v[lateral, 2])], "most anterior vertex, lateral third of the toes")
        foot = np.flatnonzero(w[:, J[f"{side}_ankle"]] + w[:, J[f"{side}_foot"]] > 0.5)
        sole = foot[v[foot, 1] < v[foot, 1].min() + 0.03]
        set_vertices(f"{side}_heel", sole[np.argmin(v[sole, 2])], "most posterior vertex within 3 cm of the sole")
    # Hands: joints, and fingertips = the distal-segment vertex farthest along the segment.
    for side in ("left", "right"):
        set_joint(f"{side}_hand_wrist", f"{side}_wrist")
        for f in ("thumb", "index", "middle", "ring", "pinky"):
            for k in (1, 2, 3):
                set_joint(f"{side}_hand_{f}{k}", f"{side}_{f}{k}")
            seg = np.flatnonzero(w[:, J[f"{side}_{f}3"]] > 0.5)
            d = joints[J[f"{side}_{f}3"]] - joints[J[f"{side}_{f}2"]]
            along = (v[seg] - joints[J[f"{side}_{f}3"]]) @ (d / np.linalg.norm(d))
            set_vertices(f"{side}_hand_{f}4", seg[np.argmax(along)], "fingertip: farthest distal vertex along the segment")
    missing = [n for n in wb.NAMES if n not in rule]
    if missing:
        raise SystemExit(f"keypoints without a rule: {missing}")
    return kv, kj, rule


# ----------------------------------------------------------------------------------------------

def _sparse(name: str, m: np.ndarray, out: dict, tol: float = 0.0) -> None:
    r, c = np.nonzero(np.abs(m) > tol)
    out[f"{name}_shape"] = np.array(m.shape, dtype=np.int64)
    out[f"{name}_rows"], out[f"{name}_cols"] = r.astype(np.int32), c.astype(np.int32)
    out[f"{name}_values"] = m[r, c].astype(np.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(DATA_DIR / "default_model.npz"))
    ap.add_argument("--train", type=int, default=300, help="sampled phenotypes for the PCA")
    ap.add_argument("--test", type=int, default=50, help="held-out phenotypes for the error report")
    ap.add_argument("--betas", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    import anny
    import torch

    torch.set_num_threads(max(1, os.cpu_count() // 2))
    t0 = time.time()
    model = load_anny()
    weights = merged_weights(model)
    phen = sample_phenotypes(model, args.train + args.test, args.seed)
    verts_a, heads = anny_rest(model, phen)
    joints_a = smplx_joints(model, heads)
    rot, tpose_report = tpose_rotations(joints_a.mean(0))
    verts, joints = lbs(verts_a, joints_a, rot, weights)
    train, test = verts[: args.train], verts[args.train:]
    mean, shapedirs, sing = pca_shape_space(train, args.betas)
    errors = shape_errors_mm(mean, shapedirs, test, (10, args.betas))
    jreg = fit_joint_regressor(train, joints[: args.train], weights)
    jerr = np.linalg.norm(np.einsum("jv,nvc->njc", jreg, test) - joints[args.train:], axis=2) * 1e3
    heights = verts[..., 1].max(1) - verts[..., 1].min(1)

    fa_idx = [i for i, l in enumerate(model.blendshape_labels) if str(l).startswith("facial_action:")]
    expr_labels = [str(model.blendshape_labels[i]).split(":", 1)[1] for i in fa_idx]
    expr = model.blendshapes[fa_idx].numpy() @ AXES.T  # (E, V, 3)
    expr = expr.transpose(1, 2, 0)  # (V, 3, E)
    # The head is not re-posed (only the arms), so the offsets hold in the T-pose too.
    moved = np.flatnonzero(np.abs(expr).max(axis=(1, 2)) > 1e-7)
    kv, kj, rules = keypoint_map(mean, jreg @ mean, weights, expr, expr_labels)

    lbs_w = np.where(weights > 1e-4, weights, 0.0)
    lbs_w /= lbs_w.sum(1, keepdims=True)
    metrics = {
        "anny_version": anny.__version__, "vertices": int(mean.shape[0]), "faces": int(model.faces.shape[0]),
        "betas": args.betas, "expression": len(expr_labels), "train": args.train, "test": args.test,
        "shape_error_heldout": errors, "joint_regressor_error_heldout_mm": {"mean": float(jerr.mean()), "max": float(jerr.max())},
        "sample_height_m": {"min": float(heights.min()), "mean": float(heights.mean()), "max": float(heights.max())},
        "explained_variance_10": float((sing[:10] ** 2).sum() / (sing ** 2).sum()),
        "explained_variance_all_kept": float((sing[: args.betas] ** 2).sum() / (sing ** 2).sum()),
        "tpose_rotation_deg": tpose_report,
    }
    provenance = (
        f"Derived from anny {anny.__version__} (Anny(rig='soma', topology='soma', facial_actions='all', "
        f"phenotype_blendshapes='original')) by tools/export_default_model.py --train {args.train} --test {args.test} "
        f"--betas {args.betas} --seed {args.seed}. anny code: Apache-2.0 (NAVER Corp.); MakeHuman/MPFB2 assets "
        "and Face Units facial actions: CC0 1.0; SOMA topology adapted from NVlabs SOMA-X: Apache-2.0. "
        "See streamcap/body/data/LICENSES/ and PROVENANCE.md."
    )
    out = {
        "name": np.array("default"), "provenance": np.array(provenance),
        "joint_names": np.array(JOINT_NAMES), "parents": PARENTS.astype(np.int64),
        "v_template": mean.astype(np.float32), "faces": model.faces.numpy().astype(np.int32),
        "shapedirs": shapedirs.astype(np.float32),
        "expr_vertex_ids": moved.astype(np.int32), "expr_values": expr[moved].astype(np.float32),
        "expression_labels": np.array(expr_labels), "keypoint_joint_weights": kj.astype(np.float32),
        "keypoint_valid": np.ones(135, bool), "keypoint_rules": np.array(json.dumps(rules)),
        "metrics": np.array(json.dumps(metrics)),
        # anny A-pose -> T-pose local rotations (kept so tests can re-pose fresh anny meshes).
        "anny_tpose_rotations": rot.astype(np.float64),
    }
    _sparse("J_regressor", jreg, out, tol=1e-7)
    _sparse("lbs_weights", lbs_w, out)
    _sparse("keypoint_vertex_weights", kv, out)
    np.savez_compressed(args.out, **out)
    metrics["file_mb"] = os.path.getsize(args.out) / 1e6
    metrics["export_s"] = time.time() - t0
    with open(args.out, "rb") as f:
        metrics["sha256"] = hashlib.sha256(f.read()).hexdigest()
    print(json.dumps(metrics, indent=1))
    out_dir = Path(args.out).parent
    (out_dir / "default_model_metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    write_licences(out_dir / "LICENSES", Path(anny.__file__).parent, anny.__version__)
    write_provenance(out_dir / "PROVENANCE.md", provenance, metrics, args)


def write_licences(dest: Path, anny_root: Path, version: str) -> None:
    """Copy the licence texts shipped in the anny wheel and write the attribution NOTICE."""
    import importlib.metadata

    dest.mkdir(parents=True, exist_ok=True)
    dist = importlib.metadata.distribution("anny")
    licence = next(f for f in dist.files if f.name == "LICENSE")
    (dest / "anny-LICENSE-Apache-2.0.txt").write_text(Path(dist.locate_file(licence)).read_text())
    (dest / "MakeHuman-MPFB2-CC0-1.0.md").write_text((anny_root / "data" / "mpfb2" / "LICENSE.md").read_text())
    (dest / "NOTICE.txt").write_text(NOTICE.format(version=version))


NOTICE = """streamcap/body/data/default_model.npz is derived from the anny package, version {version}
(https://github.com/naver/anny, https://pypi.org/project/anny/), by tools/export_default_model.py.

- anny code: Copyright (C) 2025 NAVER Corp., Apache License 2.0 (anny-LICENSE-Apache-2.0.txt).
  Citation: R. Bregier et al., "Human Mesh Modeling for Anny Body", ECCV 2026.
- Body shape and skinning assets: MakeHuman (https://static.makehumancommunity.org/), adapted from
  MPFB2 (https://github.com/makehumancommunity/mpfb2/), CC0 1.0 Universal (MakeHuman-MPFB2-CC0-1.0.md).
- Facial actions (the expression space): Face Units asset pack by Mika Suominen, CC0 1.0 Universal.
- Mesh topology ("soma"): adapted by anny from SOMA-X (https://github.com/NVlabs/SOMA-X),
  Apache License 2.0 (same text as anny-LICENSE-Apache-2.0.txt).

Changes made by streamcap: resampled into a PCA shape space, re-posed from A-pose to T-pose,
converted to the SMPL-X frame and 55-joint skeleton, joint regressor and keypoint map fitted.
"""


def write_provenance(path: Path, provenance: str, metrics: dict, args) -> None:
    e = metrics["shape_error_heldout"]
    lines = [
        "# Provenance of the files in this folder", "",
        "## default_model.npz", "",
        provenance, "",
        "Reproduce (about a minute once anny's cache exists; the first anny build takes ~4 min):", "",
        "    pip install anny==0.6.2",
        f"    python tools/export_default_model.py --train {args.train} --test {args.test} --betas {args.betas} --seed {args.seed}", "",
        f"- sha256 {metrics['sha256']}, {metrics['file_mb']:.1f} MB, {metrics['vertices']} vertices, "
        f"{metrics['betas']} betas, {metrics['expression']} expression components",
        f"- held-out shape error ({args.test} anny meshes): 10 betas mean {e[10]['mean_mm']:.2f} / max {e[10]['max_mm']:.1f} mm; "
        f"{args.betas} betas mean {e[args.betas]['mean_mm']:.2f} / max {e[args.betas]['max_mm']:.1f} mm",
        f"- joint regressor held-out error: mean {metrics['joint_regressor_error_heldout_mm']['mean']:.2f} / "
        f"max {metrics['joint_regressor_error_heldout_mm']['max']:.2f} mm",
        "- all metrics: default_model_metrics.json; licences: LICENSES/", "",
    ]
    # the pose prior's section belongs to tools/learn_pose_prior.py: kept as it is
    old = path.read_text() if path.exists() else ""
    prior = old[old.index("## pose_prior.npz"):] if "## pose_prior.npz" in old else ""
    path.write_text("\n".join(lines) + prior)


if __name__ == "__main__":
    sys.exit(run_tool("tools/export_default_model.py", main))
