"""Learn the body-pose prior (a Gaussian mixture over SMPL-X `body_pose`) from real motion capture.

Data: the curated CMU Graphics Lab Motion Capture Database clips of the shared `motion-prior`
folder (113 BVH clips, 24 fps: sitting, crouching/squatting, kneeling, bending to pick up,
reaching overhead, lying down / getting up, two-person interaction, walking and turning; see its
README.txt and index.csv). The data used in this project was obtained from mocap.cs.cmu.edu. The
database was created with funding from NSF EIA-0196217. CMU: "This data is free for use in
research projects. You may include this data in commercially-sold products, but you may not resell
this data directly, even in converted form." Only the fitted mixture ships with streamcap.

    python tools/learn_pose_prior.py                       # --data ../shared/data/motion-prior
    python tools/learn_pose_prior.py --report --baseline old_prior.npz   # + validation tables

BVH (parsed here with numpy): Y up, the character faces +Z at rest, its left is +X; rest pose (all
rotations 0) = the cgspeed Daz T-pose. A joint's local rotation is the product of its channel
rotations in the listed order (column vectors: ZYX root -> Rz Ry Rx, ZXY joints -> Rz Rx Ry),
expressed in world-aligned rest frames; world = parent * T(OFFSET) * R.

Retargeting to SMPL-X (same axes, local rotations also in world-aligned rest frames, T-pose): the
SMPL-X world rotation of a joint is the world rotation of its BVH counterpart times a fixed rest
correction C_j, the smallest rotation that turns the SMPL-X rest bone of that joint (in the
default body model) onto the Daz rest bone, so that posed bone DIRECTIONS agree (e.g. the Daz
forearm points 17 deg forwards of the SMPL-X one, the shin 6 deg inwards); the local rotation is
then G_parent^T G_j. Counterparts (`WORLD_MATCHED`): hip -> pelvis (global_orient), chest ->
spine3 (the thorax), head -> head, rShldr/lShldr -> shoulders, rForeArm/lForeArm -> elbows,
rHand/lHand -> wrists, rThigh/lThigh -> hips (rButtock/lButtock carry no rotation), rShin/lShin ->
knees, rFoot/lFoot -> ankles. spine1/spine2/spine3 share the pelvis-to-thorax rotation (Daz
abdomen * chest) in equal parts, neck/head the thorax-to-head rotation (Daz neck * head)
(`SPLIT_CHAINS`). Collars copy the (constant, uncaptured) BVH collar rotation and the SMPL-X toe
joints (left_foot/right_foot) stay at zero. The upper arm and forearm corrections also carry a
fixed twist (`ARM_TWIST_DEG`) that turns the Daz elbow hinge axis onto the SMPL-X one.
`validate_retarget` checks the bone directions against the BVH forward kinematics, and
`report_index_check` this parser's forward kinematics against index.csv's own pose metrics.

Training set: every frame except index.csv's glitch ranges (pose_suspect_frame_ranges), CMU
subject 114 (`EXCLUDED_SUBJECTS`) and frames with a joint in an impossible state
(`implausible_frames`: undetected Euler flips), plus the left/right mirror image of each; every
`--stride`-th frame is fitted (24 fps frames are highly redundant). The mixture is fitted by EM
(k-means++ and Lloyd initialisation, fixed seed; `--reg` added to every covariance; directions
the capture skeleton hardly moves (knee/elbow off-hinge axes, the wrists' uncaptured axes) get
`--weak-var` instead and never-moved DOFs (collars, toes) the variance `--unobserved-var`, see
`fit_prior`). K is
chosen from `--components` by the mean held-out log-likelihood of a clip-level split (`--holdout`
of the clips of each category, at least one, seeded); the shipped mixture is then refitted on
all clips with that K.

Writes streamcap/body/data/pose_prior.npz: weights (K,), means (K, 63), precisions_cholesky
(K, 63, 63) lower-triangular L with precision = L L^T, log_det_precision (K,), and a provenance
string. `--report` also prints the retarget validation, the per-category coverage (held-out GMM
cost under the split model and `--baseline`) and the joint-limit statistics with the limits
`suggest_limits` derives from them (for streamcap/body/priors.py).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.special import logsumexp
from scipy.spatial.transform import Rotation

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
from streamcap.body.skeleton import JOINT_NAMES, PARENTS  # noqa: E402
from streamcap.fitting.initialise import min_rotation  # noqa: E402
from streamcap.console import run_tool  # noqa: E402

OUT = REPO / "streamcap" / "body" / "data" / "pose_prior.npz"
DATA = REPO.parent / "shared" / "data" / "motion-prior"
CATEGORIES = ("sit", "crouch_squat", "kneel", "bend_pickup", "reach_overhead", "lie_getup",
              "two_person", "walk_turn")
BODY = JOINT_NAMES[1:22]
J = {n: i for i, n in enumerate(JOINT_NAMES)}
MIRROR = {n: n.replace("left_", "right_") if n.startswith("left_") else n.replace("right_", "left_") for n in BODY}

# SMPL-X joint -> BVH joint whose world rotation it follows (times its rest correction).
WORLD_MATCHED = {
    "pelvis": "hip", "spine3": "chest", "head": "head",
    **{f"{s}_{j}": f"{c}{b}" for s, c in (("left", "l"), ("right", "r"))
       for j, b in (("hip", "Thigh"), ("knee", "Shin"), ("ankle", "Foot"),
                    ("shoulder", "Shldr"), ("elbow", "ForeArm"), ("wrist", "Hand"))},
}
# Joints between world-matched ones share the rotation between them equally (same axis, equal
# angles): spine1/spine2/spine3 the rotation from the pelvis to the thorax (Daz abdomen * chest),
# neck/head the rotation from the thorax to the head (Daz neck * head). The Daz trunk joints sit
# at 21 and 32 cm above the pelvis (neck 55) where the default model's spine joints are at 4, 11
# and 18 cm (neck 44); an even split keeps pelvis->neck within a few degrees (validate_retarget)
# and each joint within the split trunk ranges of priors.JOINT_LIMITS; in the Daz data the head
# joint alone carries the extension of looking ahead from a bent trunk.
SPLIT_CHAINS = {"spine3": ("spine1", "spine2", "spine3"), "head": ("neck", "head")}
# SMPL-X joint -> BVH joint whose LOCAL rotation it copies (None: identity): the collars (CMU
# clavicles are not keyed: constant) and the toes (not articulated in the data).
LOCAL_COPIED = {"left_collar": "lCollar", "right_collar": "rCollar", "left_foot": None, "right_foot": None}
# Rest corrections: SMPL-X joint -> (SMPL-X bone end: child joint name(s), BVH bone end: child
# joint name or "<joint>/end" for its End Site). Several names: their mean.
REST_BONES = {
    "spine3": (("neck",), "neck"),
    "head": (("left_eye", "right_eye"), "head/end"),  # Daz head End Site = mean of the eye joints
    **{f"{s}_{j}": (child, bvh) for s, c in (("left", "l"), ("right", "r")) for j, child, bvh in (
        ("hip", (f"{s}_knee",), f"{c}Shin"), ("knee", (f"{s}_ankle",), f"{c}Foot"),
        ("ankle", (f"{s}_foot",), f"{c}Foot/end"), ("shoulder", (f"{s}_elbow",), f"{c}ForeArm"),
        ("elbow", (f"{s}_wrist",), f"{c}Hand"),
        # Daz hand End Site = mean of the dropped finger roots (thumb included).
        ("wrist", tuple(f"{s}_{f}1" for f in ("thumb", "index", "middle", "ring", "pinky")), f"{c}Hand/end"))},
}
# Twist (deg) about the SMPL-X rest bone added to the rest correction of the upper arm and the
# forearm (right arm: the mirror image). The Daz elbow hinges about an axis 28 deg off the SMPL-X
# one (left elbow flexion -y in the T-pose): after the direction corrections alone the elbow
# rotation vectors of all clips lie along (-0.01, -0.88, 0.48) (first principal axis, 99.9 % of
# their second moment). The twist turns that axis onto -y, so the elbow is a hinge as in SMPL-X;
# bone directions are unchanged and the hand keeps its world orientation.
ARM_TWIST_DEG = -28.4
TWISTED = ("shoulder", "elbow")
# Subjects left out: CMU subject 114 (pregnant) has 30-60 deg of lumbar extension against a
# forward-tilted pelvis in its seated and lying clips (median Daz abdomen x -0.57..-1.02 rad while
# seated), a marker artefact that would also inflate hip flexion; subject 111 (also pregnant, up to
# ~15 deg) is kept.
EXCLUDED_SUBJECTS = {"114"}
# Thresholds (rad) of implausible_frames: well past anatomical ranges (knee hyperextension
# ~5-10 deg, elbow ~10-15 deg, off-axis motion of either hinge a few deg).
HINGE_LIMITS = {"knee_hyperextension": 0.35, "knee_off_axis": 0.6, "elbow_hyperextension": 0.5, "elbow_off_axis": 0.6,
                "wrist_angle": 2.2, "hip_hyperextension": 1.0}
# Bones compared by validate_retarget: name -> ((SMPL-X from, to), (BVH from, to)).
CHECK_BONES = {
    **{f"{s}_{a}->{b}": ((f"{s}_{a}", f"{s}_{b}"), (f"{c}{x}", f"{c}{y}")) for s, c in (("left", "l"), ("right", "r"))
       for a, b, x, y in (("hip", "knee", "Thigh", "Shin"), ("knee", "ankle", "Shin", "Foot"),
                          ("shoulder", "elbow", "Shldr", "ForeArm"), ("elbow", "wrist", "ForeArm", "Hand"))},
    "pelvis->neck": (("pelvis", "neck"), ("hip", "neck")),
}


# ------------------------------------------------------------------------------ BVH

@dataclass
class Bvh:
    """names, parents (J,) (-1 root), offsets (J, 3), channels (per joint: names), end_sites
    {joint: offset (3,)}, frame_time (s), motion (F, C) in file order (degrees, BVH units)."""

    names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    channels: list[list[str]]
    end_sites: dict[int, np.ndarray]
    frame_time: float
    motion: np.ndarray


def read_bvh(path: str | Path) -> Bvh:
    text = Path(path).read_text()
    head, sep, motion = text.partition("MOTION")
    if not sep:
        raise ValueError(f"{path}: no MOTION section")
    tok = head.split()
    names, parents, offsets, channels, end_sites = [], [], [], [], {}
    stack: list[int] = []
    i = 0
    in_end = False
    while i < len(tok):
        t = tok[i]
        if t in ("ROOT", "JOINT"):
            names.append(tok[i + 1])
            parents.append(stack[-1] if stack else -1)
            offsets.append(np.zeros(3))
            channels.append([])
            i += 2
        elif t == "End":
            in_end = True
            i += 2
        elif t == "{":
            stack.append(-2 if in_end else len(names) - 1)
            i += 1
        elif t == "}":
            if stack.pop() == -2:
                in_end = False
            i += 1
        elif t == "OFFSET":
            v = np.array(tok[i + 1:i + 4], dtype=np.float64)
            if in_end:
                end_sites[stack[-2]] = v
            else:
                offsets[-1] = v
            i += 4
        elif t == "CHANNELS":
            n = int(tok[i + 1])
            channels[-1] = tok[i + 2:i + 2 + n]
            i += 2 + n
        else:  # HIERARCHY
            i += 1
    lines = motion.strip().split("\n", 2)
    n_frames = int(lines[0].split(":")[1])
    frame_time = float(lines[1].split(":")[1])
    values = np.array(lines[2].split(), dtype=np.float64) if n_frames else np.zeros(0)
    n_ch = sum(len(c) for c in channels)
    if values.size != n_frames * n_ch:
        raise ValueError(f"{path}: {values.size} motion values, expected {n_frames} x {n_ch}")
    return Bvh(names, np.array(parents), np.array(offsets), channels, end_sites, frame_time,
               values.reshape(n_frames, n_ch))


def _axis_rotation(axis: str, deg: np.ndarray) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    m = {"X": ((o, z, z), (z, c, -s), (z, s, c)),
         "Y": ((c, z, s), (z, o, z), (-s, z, c)),
         "Z": ((c, -s, z), (s, c, z), (z, z, o))}[axis]
    return np.stack([np.stack(r, -1) for r in m], -2)


def bvh_local_rotations(bvh: Bvh) -> tuple[np.ndarray, np.ndarray]:
    """-> local rotations (F, J, 3, 3) (product of the channel rotations in file order) and the
    root translation (F, 3)."""
    F = bvh.motion.shape[0]
    rots = np.tile(np.eye(3), (F, len(bvh.names), 1, 1))
    root_t = np.zeros((F, 3))
    col = 0
    for j, chans in enumerate(bvh.channels):
        for ch in chans:
            v = bvh.motion[:, col]
            col += 1
            if ch.endswith("rotation"):
                rots[:, j] = rots[:, j] @ _axis_rotation(ch[0], v)
            elif ch.endswith("position"):
                root_t[:, "XYZ".index(ch[0])] = v  # only the root has position channels here
    return rots, root_t


def bvh_forward_kinematics(bvh: Bvh, local: np.ndarray, root_t: np.ndarray | None = None):
    """world = parent * T(OFFSET) * R with 4x4 matrices -> (world rotations (F, J, 3, 3), joint
    positions (F, J, 3), End Site positions {joint: (F, 3)})."""
    F, nj = local.shape[:2]
    T = np.zeros((F, nj, 4, 4))
    for j in range(nj):
        m = np.zeros((F, 4, 4))
        m[:, :3, :3] = local[:, j]
        m[:, :3, 3] = bvh.offsets[j]
        m[:, 3, 3] = 1.0
        if bvh.parents[j] < 0:
            if root_t is not None:
                m[:, :3, 3] += root_t
            T[:, j] = m
        else:
            T[:, j] = T[:, bvh.parents[j]] @ m
    ends = {j: (T[:, j] @ np.append(off, 1.0))[:, :3] for j, off in bvh.end_sites.items()}
    return T[:, :, :3, :3], T[:, :, :3, 3], ends


# ------------------------------------------------------------------------------ retargeting

def _smplx_rest_joints() -> np.ndarray:
    from streamcap.body.default_model import load_default_model_data

    d = load_default_model_data()
    return np.asarray(d.J_regressor @ d.v_template, dtype=np.float64)


def _bvh_bone(bvh: Bvh, joint: str, end: str) -> np.ndarray:
    """Rest direction (offset) of the BVH bone from `joint` to `end` (a child joint, or
    "<joint>/end" for its End Site)."""
    if end.endswith("/end"):
        return bvh.end_sites[bvh.names.index(end[:-4])]
    child = bvh.names.index(end)
    assert bvh.names[bvh.parents[child]] == joint, (joint, end)
    return bvh.offsets[child]


def rest_corrections(bvh: Bvh, smplx_rest: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """SMPL-X joint -> C_j (3, 3): the SMPL-X rest bone (default body model) turned onto the BVH one
    (and, for the arms, the ARM_TWIST_DEG twist about the SMPL-X bone first)."""
    rest = _smplx_rest_joints() if smplx_rest is None else smplx_rest
    out = {}
    for j, (children, end) in REST_BONES.items():
        a = rest[[J[c] for c in children]].mean(0) - rest[J[j]]
        out[j] = min_rotation(a, _bvh_bone(bvh, WORLD_MATCHED[j], end))
        side, _, kind = j.partition("_")
        if kind in TWISTED:
            sign = 1.0 if side == "left" else -1.0
            out[j] = out[j] @ Rotation.from_rotvec(a / np.linalg.norm(a) * np.radians(sign * ARM_TWIST_DEG)).as_matrix()
    return out


def retarget(bvh: Bvh, local: np.ndarray, corrections: dict[str, np.ndarray] | None = None):
    """BVH local rotations (F, J_bvh, 3, 3) -> SMPL-X (global_orient (F, 3), body_pose (F, 21, 3))
    axis-angle (see the module docstring)."""
    C = rest_corrections(bvh) if corrections is None else corrections
    bw, _, _ = bvh_forward_kinematics(bvh, local)  # world rotations (translation not needed)
    bi = {n: i for i, n in enumerate(bvh.names)}
    F = local.shape[0]
    G = np.zeros((F, 22, 3, 3))
    for j in range(22):  # SMPL-X parents precede their children
        name = JOINT_NAMES[j]
        if name in WORLD_MATCHED:
            G[:, j] = bw[:, bi[WORLD_MATCHED[name]]] @ C.get(name, np.eye(3))
    for end, chain in SPLIT_CHAINS.items():
        top = PARENTS[J[chain[0]]]
        target = bw[:, bi[WORLD_MATCHED[end]]] @ C.get(end, np.eye(3))
        step = _rotation_power(np.swapaxes(G[:, top], -1, -2) @ target, 1.0 / len(chain))
        for k, name in enumerate(chain):
            G[:, J[name]] = (G[:, top] if k == 0 else G[:, J[chain[k - 1]]]) @ step
        G[:, J[end]] = target  # exact, not the product of the rounded steps
    for name, src in LOCAL_COPIED.items():
        j = J[name]
        G[:, j] = G[:, PARENTS[j]] if src is None else G[:, PARENTS[j]] @ local[:, bi[src]]
    loc = np.swapaxes(G[:, PARENTS[1:22]], -1, -2) @ G[:, 1:22]
    body = Rotation.from_matrix(loc.reshape(-1, 3, 3)).as_rotvec().reshape(F, 21, 3)
    return Rotation.from_matrix(G[:, 0]).as_rotvec(), body


def _rotation_power(m: np.ndarray, t: float) -> np.ndarray:
    """(F, 3, 3) rotations -> the same axes turned by t times the angle."""
    return Rotation.from_rotvec(Rotation.from_matrix(m).as_rotvec() * t).as_matrix()


def mirror(body_pose: np.ndarray) -> np.ndarray:
    """(N, 21, 3) -> the left/right mirrored poses (mirror plane x = 0)."""
    idx = [BODY.index(MIRROR[n]) for n in BODY]
    out = body_pose[:, idx].copy()
    out[..., 1:] *= -1.0
    return out


def _angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))


def validate_retarget(bvh: Bvh, local: np.ndarray, global_orient: np.ndarray, body_pose: np.ndarray,
                      model=None, chunk: int = 4096) -> dict[str, np.ndarray]:
    """Angle (deg, per frame) between each CHECK_BONES bone of the default body model posed with the
    retargeted parameters and the same bone in the BVH forward kinematics."""
    import torch

    if model is None:
        from streamcap.body import load_model
        model = load_model("default")
    _, pos, _ = bvh_forward_kinematics(bvh, local)
    bi = {n: i for i, n in enumerate(bvh.names)}
    joints = []
    with torch.no_grad():
        for s in range(0, len(body_pose), chunk):
            out = model.forward(global_orient=torch.as_tensor(global_orient[s:s + chunk], dtype=torch.float32),
                                body_pose=torch.as_tensor(body_pose[s:s + chunk].reshape(-1, 63), dtype=torch.float32),
                                keypoints_only=True)
            joints.append(out.joints.double().numpy())
    joints = np.concatenate(joints)
    return {name: _angles_deg(joints[:, J[b]] - joints[:, J[a]], pos[:, bi[y]] - pos[:, bi[x]])
            for name, ((a, b), (x, y)) in CHECK_BONES.items()}


# ------------------------------------------------------------------------------ data set

@dataclass
class Clip:
    """One clip's retargeted non-glitch frames: global_orient (F, 3), body_pose (F, 21, 3), the
    BVH, its local rotations (F, J, 3, 3) of the same frames, and the kept frame indices."""

    clip_id: str
    category: str
    global_orient: np.ndarray
    body_pose: np.ndarray
    bvh: Bvh
    local: np.ndarray
    frames: np.ndarray
    clean: bool = True  # no glitch ranges and root translation not suspect (index.csv)
    implausible: int = 0  # frames dropped by implausible_frames


def read_index(data: str | Path) -> list[dict[str, str]]:
    path = Path(data) / "index.csv"
    if not path.exists():
        raise SystemExit(f"{path} not found: pass --data (the motion-prior folder with index.csv and bvh/)")
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def glitch_frames(ranges: str) -> set[int]:
    """index.csv pose_suspect_frame_ranges ("30-88" or "159-159 316-453", 0-based, inclusive)."""
    out: set[int] = set()
    for part in (ranges or "").replace(",", " ").split():
        a, b = part.split("-")
        out.update(range(int(a), int(b) + 1))
    return out


def load_clip(data: str | Path, row: dict[str, str], corrections: dict[str, np.ndarray] | None = None,
              frames: slice | None = None) -> Clip:
    bvh = read_bvh(Path(data) / row["file"])
    if frames is not None:
        bvh.motion = bvh.motion[frames]
    idx = np.arange(bvh.motion.shape[0]) if frames is None else np.arange(int(row["frames"]))[frames]
    keep = ~np.isin(idx, sorted(glitch_frames(row["pose_suspect_frame_ranges"])))
    local, _ = bvh_local_rotations(bvh)
    local = local[keep]
    go, body = retarget(bvh, local, corrections)
    ok = ~implausible_frames(body)
    clean = not row["pose_suspect_frame_ranges"] and row["root_translation_suspect"] == "0"
    return Clip(row["clip_id"], row["category"], go[ok], body[ok], bvh, local[ok], idx[keep][ok], clean,
                int((~ok).sum()))


def implausible_frames(body_pose: np.ndarray) -> np.ndarray:
    """(F, 21, 3) -> (F,) frames with a hinge joint in an anatomically impossible state: a knee
    hyperextended by more than HINGE_LIMITS["knee_hyperextension"] or off its hinge axis (|y| or |z|)
    by more than "knee_off_axis", an elbow hyperextended by more than "elbow_hyperextension" or off
    its axis (|z|) by more than "elbow_off_axis", a wrist turned by more than "wrist_angle" (hands
    flipped by ~180 deg, e.g. all of 26_11) or a hip extended by more than "hip_hyperextension"
    (rad; thighs pointing up out of a flipped pelvis, e.g. 111_18). In positions the hinge cases these look like normal flexion
    with the thigh or upper arm twisted by ~180 deg: the Euler flips of the conversion that
    index.csv's glitch scan misses when they start at the first frame (e.g. 139_16, 143_19)."""
    both = np.concatenate([body_pose, mirror(body_pose)])
    k, e, w, hip = (both[:, J[f"left_{n}"] - 1] for n in ("knee", "elbow", "wrist", "hip"))
    h = HINGE_LIMITS
    bad = ((k[:, 0] < -h["knee_hyperextension"]) | (np.abs(k[:, 1:]) > h["knee_off_axis"]).any(1)
           | (e[:, 1] > h["elbow_hyperextension"]) | (np.abs(e[:, 2]) > h["elbow_off_axis"])
           | (np.linalg.norm(w, axis=1) > h["wrist_angle"]) | (hip[:, 0] > h["hip_hyperextension"]))
    n = len(body_pose)
    return bad[:n] | bad[n:]


def load_clips(data: str | Path) -> list[Clip]:
    rows = read_index(data)
    first = read_bvh(Path(data) / rows[0]["file"])
    corrections = rest_corrections(first)  # one standard skeleton for every clip
    clips = []
    for row in rows:
        if row["subject"] in EXCLUDED_SUBJECTS:
            continue
        clip = load_clip(data, row, corrections)
        if not np.allclose(clip.bvh.offsets, first.offsets):
            raise SystemExit(f"{row['clip_id']}: skeleton differs from {rows[0]['clip_id']}")
        clips.append(clip)
    return clips


def split_clips(clips: list[Clip], holdout: float, seed: int) -> tuple[list[Clip], list[Clip]]:
    """Clip-level split, stratified by category: round(holdout * n) clips of each category (at
    least one) are held out, drawn with `seed`."""
    rng = np.random.default_rng(seed)
    test_ids: set[str] = set()
    for cat in sorted({c.category for c in clips}):
        ids = sorted(c.clip_id for c in clips if c.category == cat)
        n = max(1, int(round(holdout * len(ids))))
        test_ids.update(rng.choice(ids, size=n, replace=False).tolist())
    return [c for c in clips if c.clip_id not in test_ids], [c for c in clips if c.clip_id in test_ids]


def training_matrix(clips: list[Clip], stride: int = 1) -> np.ndarray:
    """(N, 63): every stride-th frame of each clip and its mirror image."""
    body = np.concatenate([c.body_pose[::stride] for c in clips])
    return np.concatenate([body, mirror(body)]).reshape(-1, 63)


# ------------------------------------------------------------------------------ mixture

def _component_log_prob(x: np.ndarray, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """(N, K) log N(x; mu_k, Sigma_k) (the products in float32, x: (N, D) float32 or float64)."""
    n, d = x.shape
    x32 = x.astype(np.float32, copy=False)
    out = np.empty((n, len(means)))
    for k in range(len(means)):
        chol = np.linalg.cholesky(covs[k])  # Sigma = U U^T: |U^-1 (x - mu)|^2 is the Mahalanobis term
        w = np.linalg.inv(chol).T
        z = x32 @ w.astype(np.float32) - (means[k] @ w).astype(np.float32)
        out[:, k] = -0.5 * np.einsum("nd,nd->n", z, z) - np.log(np.diag(chol)).sum() - 0.5 * d * np.log(2 * np.pi)
    return out


def mixture_log_likelihood(x: np.ndarray, weights: np.ndarray, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
    return logsumexp(_component_log_prob(x, means, covs) + np.log(weights), axis=1)


def fit_gmm(x: np.ndarray, k: int, reg: np.ndarray, iters: int = 300, seed: int = 0, tol: float = 1e-3):
    """EM for a full-covariance Gaussian mixture; x (N, D), reg (D,) added to every covariance
    diagonal (or (D, D) added to every covariance); k-means++ seeding and 10 Lloyd steps; stops when the mean log-likelihood per frame
    improves by < tol. -> weights (K,), means (K, D), covs (K, D, D) float64."""
    rng = np.random.default_rng(seed)
    n, d = x.shape
    reg_m = np.diag(reg) if np.ndim(reg) == 1 else np.asarray(reg)
    centre = x.mean(0)
    x32 = (x - centre).astype(np.float32)  # centred: the float32 products keep their precision
    xt32 = np.ascontiguousarray(x32.T)
    sq = np.einsum("nd,nd->n", x32, x32)
    first = int(rng.integers(n))
    idx = [first]
    d2 = np.maximum(sq - 2 * x32 @ x32[first] + sq[first], 0).astype(np.float64)
    for _ in range(1, k):  # k-means++ seeding
        idx.append(int(rng.choice(n, p=d2 / d2.sum())))
        d2 = np.minimum(d2, np.maximum(sq - 2 * x32 @ x32[idx[-1]] + sq[idx[-1]], 0))
    means = x32[idx].astype(np.float64)
    for _ in range(10):  # Lloyd steps: hard responsibilities for the first M-step
        lab = np.argmin(-2 * x32 @ means.T.astype(np.float32) + (means * means).sum(1).astype(np.float32), axis=1)
        means = np.array([x32[lab == j].mean(0) if np.any(lab == j) else means[j] for j in range(k)], dtype=np.float64)
    r = np.zeros((n, k), dtype=np.float32)
    r[np.arange(n), lab] = 1.0
    prev = -np.inf
    for _ in range(iters):
        nk = r.sum(0, dtype=np.float64) + 1e-9
        weights = nk / n
        means = (xt32 @ r).T.astype(np.float64) / nk[:, None]
        covs = np.empty((k, d, d))
        for j in range(k):
            second = ((xt32 * r[:, j]) @ x32).astype(np.float64) / nk[j]
            covs[j] = second - np.outer(means[j], means[j]) + reg_m
        log_r = _component_log_prob(x32, means, covs) + np.log(weights)
        ll = logsumexp(log_r, axis=1)
        r = np.exp(log_r - ll[:, None]).astype(np.float32)
        if ll.mean() - prev < tol:
            break
        prev = ll.mean()
    return weights, means + centre, covs


def fit_prior(x: np.ndarray, k: int, reg: float, unobserved_var: float, seed: int,
              weak_std: float = 0.06, weak_var: float = 0.01):
    """-> (weights, means, covs, unobserved (D,) mask, weak {joint: number of weak directions}).

    DOFs with a data std below 1e-3 rad are 'unobserved' (collars, toes): left out of EM, then given
    mean = data mean, variance unobserved_var and no correlations in every component. Within each
    other joint, directions (eigenvectors of the joint's 3x3 data covariance) with a std below
    weak_std are 'weakly observed': the CMU skeleton gives knees and elbows one degree of freedom
    and the hands hardly move, so their other directions barely vary in the data (0-3 deg) - a
    capture limitation, not anatomy. EM adds weak_var (unobserved_var where the std is below
    1e-3 rad) along those directions to every covariance instead of reg, so the prior does not lock
    them; every other direction gets reg."""
    std = x.std(0)
    unobserved = std < 1e-3
    obs = ~unobserved
    d = x.shape[1]
    R = np.eye(d) * reg
    weak = {}
    cov_all = np.cov(x.T)
    for j in range(d // 3):
        sl = slice(3 * j, 3 * j + 3)
        if unobserved[sl].any():
            continue
        lam, vec = np.linalg.eigh(cov_all[sl, sl])
        sd = np.sqrt(np.maximum(lam, 0.0))
        var = np.where(sd < 1e-3, unobserved_var, np.where(sd < weak_std, weak_var, reg))
        R[sl, sl] = (vec * var) @ vec.T
        if (sd < weak_std).any():
            weak[BODY[j]] = int((sd < weak_std).sum())
    w, mu_o, cov_o = fit_gmm(x[:, obs], k, R[np.ix_(obs, obs)], seed=seed)
    mu = np.tile(x.mean(0), (k, 1))
    mu[:, obs] = mu_o
    cov = np.zeros((k, d, d))
    cov[np.ix_(np.arange(k), obs, obs)] = cov_o
    cov[:, unobserved, unobserved] = unobserved_var
    return w, mu, cov, unobserved, weak


def prior_arrays(weights, means, covs) -> dict[str, np.ndarray]:
    """The npz fields streamcap.body.priors.load_pose_prior reads."""
    chol = np.linalg.cholesky(np.linalg.inv(covs))
    return dict(weights=weights.astype(np.float32), means=means.astype(np.float32),
                precisions_cholesky=chol.astype(np.float32),
                log_det_precision=(2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(1)).astype(np.float32))


def gmm_cost_np(x: np.ndarray, arrays: dict[str, np.ndarray]) -> np.ndarray:
    """streamcap.body.priors.gmm_cost in numpy (float64) for (N, 63) poses."""
    const = -np.log(arrays["weights"].astype(np.float64)) - 0.5 * arrays["log_det_precision"].astype(np.float64)
    best = np.full(len(x), np.inf)
    for k in range(len(const)):
        z = (x - arrays["means"][k].astype(np.float64)) @ arrays["precisions_cholesky"][k].astype(np.float64)
        best = np.minimum(best, 0.5 * (z * z).sum(1) + const[k])
    return best - const.min()


# ------------------------------------------------------------------------------ reports

def _pct(v: np.ndarray, q: float) -> float:
    return float(np.percentile(v, q)) if len(v) else float("nan")


def report_validation(clips: list[Clip]) -> str:
    from streamcap.body import load_model

    model = load_model("default")
    err: dict[str, list[np.ndarray]] = {b: [] for b in CHECK_BONES}
    for c in clips:
        if not len(c.body_pose):
            continue
        for b, e in validate_retarget(c.bvh, c.local, c.global_orient, c.body_pose, model).items():
            err[b].append(e)
    lines = ["| bone | median (deg) | 95th pct (deg) | max (deg) |", "|---|---|---|---|"]
    for b, es in err.items():
        e = np.concatenate(es)
        lines.append(f"| {b} | {_pct(e, 50):.2f} | {_pct(e, 95):.2f} | {e.max():.2f} |")
    return "\n".join(lines)


def report_index_check(clips: list[Clip], rows: list[dict[str, str]]) -> str:
    """Our BVH parser + FK against index.csv's independently computed per-clip metrics (knee
    flexion max, median pelvis height above the lowest point) on the clips without glitches."""
    by_id = {r["clip_id"]: r for r in rows}
    dk, dp = [], []
    for c in clips:
        r = by_id[c.clip_id]
        if r["pose_suspect_frame_ranges"]:
            continue
        _, pos, ends = bvh_forward_kinematics(c.bvh, bvh_local_rotations(c.bvh)[0])  # all frames
        bi = {n: i for i, n in enumerate(c.bvh.names)}
        knee = np.concatenate([_angles_deg(pos[:, bi[f"{s}Shin"]] - pos[:, bi[f"{s}Thigh"]],
                                           pos[:, bi[f"{s}Foot"]] - pos[:, bi[f"{s}Shin"]]) for s in "lr"])
        pts = np.concatenate([pos, np.stack(list(ends.values()), 1)], 1)
        height = pos[:, bi["hip"], 1] - pts[:, :, 1].min(1)
        dk.append(abs(knee.max() - float(r["knee_flexion_max_deg"])))
        dp.append(abs(np.median(height) - float(r["pelvis_above_lowest_median"])))
    return (f"index.csv cross-check ({len(dk)} clips): |knee flexion max - index| max {max(dk):.2f} deg, "
            f"|median pelvis height - index| max {max(dp):.2f} units")


def report_coverage(test: list[Clip], priors: dict[str, dict[str, np.ndarray]]) -> str:
    names = list(priors)
    lines = ["| category | held-out clips | frames | " + " | ".join(f"{n} median | {n} p95" for n in names) + " |",
             "|---|---|---|" + "---|---|" * len(names)]
    for cat in CATEGORIES:
        cs = [c for c in test if c.category == cat]
        if not cs:
            continue
        x = np.concatenate([c.body_pose for c in cs]).reshape(-1, 63)
        cells = []
        for n in names:
            cost = gmm_cost_np(x, priors[n])
            cells.append(f"{_pct(cost, 50):.1f} | {_pct(cost, 95):.1f}")
        lines.append(f"| {cat} | {', '.join(c.clip_id for c in cs)} | {len(x)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def joint_limit_stats(clips: list[Clip], limits: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
    """Per category, for the 21 body joints (21, 3): fraction of frames below / above `limits`, max
    excess (rad), 0.5th and 99.5th percentiles, over original + mirrored frames (the right side's
    limits mirror the left's, so mirrored frames put the right joints' data on the left joints)."""
    stats = {}
    for cat in CATEGORIES:
        cs = [c for c in clips if c.category == cat]
        if not cs:
            continue
        body = np.concatenate([c.body_pose for c in cs])
        x = np.concatenate([body, mirror(body)])  # (N, 21, 3)
        lim = limits[1:22]
        below, above = lim[None, ..., 0] - x, x - lim[None, ..., 1]
        stats[cat] = dict(frac_below=(below > 0).mean(0), frac_above=(above > 0).mean(0),
                          excess=np.maximum(below, above).max(0), p_lo=np.percentile(x, 0.5, axis=0),
                          p_hi=np.percentile(x, 99.5, axis=0), frames=len(x))
    return stats


# Components never widened from data: a hinge has no such motion, the frames beyond these limits are
# soft-tissue / marker noise (and these limits are what stops a fit bending a knee sideways).
NOT_WIDENED = {("left_knee", 1), ("left_knee", 2), ("left_elbow", 2)}


def balanced_percentiles(clips: list[Clip], q: tuple[float, ...] = (0.5, 99.5)) -> np.ndarray:
    """Percentiles (len(q), 21, 3) of the body pose over original + mirrored frames, every category
    weighted equally (a rare category such as kneel counts as much as walking; a single bad clip
    of one category cannot move them alone)."""
    xs, ws = [], []
    for cat in CATEGORIES:
        cs = [c for c in clips if c.category == cat]
        if cs:
            body = np.concatenate([c.body_pose for c in cs])
            xs.append(np.concatenate([body, mirror(body)]).reshape(-1, 63))
            ws.append(np.full(len(xs[-1]), 1.0 / len(xs[-1])))
    x, w = np.concatenate(xs), np.concatenate(ws)
    w /= w.sum()
    order = np.argsort(x, axis=0)
    cw = np.cumsum(w[order], axis=0)
    out = np.empty((len(q), 63))
    for i, p in enumerate(q):
        k = np.minimum((cw < p / 100.0).sum(0), len(x) - 1)
        out[i] = x[order[k, np.arange(63)], np.arange(63)]
    return out.reshape(len(q), 21, 3)


def suggest_limits(clips: list[Clip], limits: np.ndarray, slack: float = 0.1, step: float = 0.05) -> np.ndarray:
    """Widen (never narrow) the left/midline body-joint limits so that the category-balanced 0.5th
    .. 99.5th percentile of the clean clips (Clip.clean) lies at least `slack` rad inside; new bounds
    are rounded outwards to `step`; NOT_WIDENED components are kept. Right joints: the mirror image
    (as priors.py builds them). -> (55, 3, 2)."""
    lo, hi = balanced_percentiles([c for c in clips if c.clean])
    lo, hi = lo - slack, hi + slack
    new = np.array(limits, dtype=np.float64)
    for j, name in enumerate(BODY):
        if name.startswith("right_"):
            continue
        for a in range(3):
            if (name, a) in NOT_WIDENED:
                continue
            if lo[j, a] < new[j + 1, a, 0]:
                new[j + 1, a, 0] = np.floor(lo[j, a] / step - 1e-9) * step
            if hi[j, a] > new[j + 1, a, 1]:
                new[j + 1, a, 1] = np.ceil(hi[j, a] / step + 1e-9) * step
    for j, name in enumerate(BODY):
        if name.startswith("right_"):
            l = new[1 + BODY.index(MIRROR[name])]
            new[j + 1] = (l[0], -l[1, ::-1], -l[2, ::-1])
    return new


def report_joint_limits(clips: list[Clip], limits: np.ndarray, new: np.ndarray) -> str:
    """Components whose limits change: the clean-clip data that moves them, and per category (all
    clips) the fraction of frames outside the old and the new limits."""
    clean = joint_limit_stats([c for c in clips if c.clean], limits)
    lo, hi = balanced_percentiles([c for c in clips if c.clean])
    lines = ["| joint.axis | old (rad) | new (rad) | balanced p0.5..p99.5 | clean clips: category p0.5..p99.5 (rad) "
             "(% frames outside old) |", "|---|---|---|---|---|"]
    for j, name in enumerate(BODY):
        for a, ax in enumerate("xyz"):
            if name.startswith("right_") or np.array_equal(limits[j + 1, a], new[j + 1, a]):
                continue
            cells = [f"{cat} {s['p_lo'][j, a]:+.2f}..{s['p_hi'][j, a]:+.2f} "
                     f"({100 * (s['frac_below'][j, a] + s['frac_above'][j, a]):.1f} %)"
                     for cat, s in clean.items() if s["frac_below"][j, a] + s["frac_above"][j, a] >= 0.002]
            lines.append(f"| {name}.{ax} | {limits[j + 1, a, 0]:+.2f} .. {limits[j + 1, a, 1]:+.2f} | "
                         f"{new[j + 1, a, 0]:+.2f} .. {new[j + 1, a, 1]:+.2f} | {lo[j, a]:+.2f} .. {hi[j, a]:+.2f} | "
                         + "; ".join(cells) + " |")
    lines += ["", "| category | frames (x2 mirrored) | any body component outside old | outside new | outside new, excluding "
              "NOT_WIDENED |", "|---|---|---|---|---|"]
    keep = np.ones((21, 3), bool)
    for (n, a) in NOT_WIDENED:
        keep[BODY.index(n), a] = keep[BODY.index(MIRROR[n]), a] = False
    for cat in CATEGORIES:
        cs = [c for c in clips if c.category == cat]
        body = np.concatenate([c.body_pose for c in cs])
        x = np.concatenate([body, mirror(body)])
        out = []
        for lim, mask in ((limits, np.ones((21, 3), bool)), (new, np.ones((21, 3), bool)), (new, keep)):
            o = ((x < lim[None, 1:22, :, 0]) | (x > lim[None, 1:22, :, 1])) & mask
            out.append(f"{100 * o.any((1, 2)).mean():.1f} %")
        lines.append(f"| {cat} | {len(x)} | " + " | ".join(out) + " |")
    return "\n".join(lines)


def format_limits(new: np.ndarray) -> str:
    """The left/midline body-joint rows of `new` as priors.py's _LEFT_AND_MIDLINE_LIMITS entries."""
    rows = []
    for j, name in enumerate(BODY):
        if not name.startswith("right_"):
            rows.append(f'    "{name}": (' + ", ".join(f"({lo:.2f}, {hi:.2f})" for lo, hi in new[j + 1]) + "),")
    return "\n".join(rows)


# ------------------------------------------------------------------------------ main

def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=str(DATA), help="motion-prior folder (index.csv, bvh/)")
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--components", type=int, nargs="+", default=[8, 12, 16], help="candidate K")
    ap.add_argument("--holdout", type=float, default=0.2, help="fraction of each category's clips held out")
    ap.add_argument("--reg", type=float, default=5e-3, help="variance added to observed DOFs (rad^2)")
    ap.add_argument("--unobserved-var", type=float, default=0.04, help="variance of never-moved DOFs (rad^2)")
    ap.add_argument("--weak-std", type=float, default=0.06, help="joint directions with a smaller data std (rad) are weakly observed")
    ap.add_argument("--weak-var", type=float, default=5e-3, help="variance added along weakly observed directions (rad^2)")
    ap.add_argument("--stride", type=int, default=2, help="fit on every stride-th frame (24 fps clips)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--report", action="store_true", help="print validation, coverage and joint-limit tables")
    ap.add_argument("--baseline", help="an older pose_prior.npz to compare in the coverage table")
    args = ap.parse_args()

    t0 = time.perf_counter()
    rows = read_index(args.data)
    clips = load_clips(args.data)
    digest = hashlib.sha256()
    for r in rows:
        digest.update(r["sha256"].encode())
    n_frames = sum(len(c.body_pose) for c in clips)
    print(f"{len(clips)} clips, {n_frames} non-glitch frames ({time.perf_counter() - t0:.0f} s)")

    train, test = split_clips(clips, args.holdout, args.seed)
    x_train, x_test = training_matrix(train, args.stride), training_matrix(test)
    scores = {}
    fits = {}
    for k in args.components:
        w, mu, cov, _, _ = fit_prior(x_train, k, args.reg, args.unobserved_var, args.seed, args.weak_std, args.weak_var)
        scores[k] = float(mixture_log_likelihood(x_test, w, mu, cov).mean())
        fits[k] = (w, mu, cov)
        print(f"K={k}: held-out mean log-likelihood {scores[k]:.2f} ({time.perf_counter() - t0:.0f} s)")
    k_best = max(scores, key=scores.get)

    w, mu, cov, unobserved, weak = fit_prior(training_matrix(clips, args.stride), k_best, args.reg, args.unobserved_var,
                                             args.seed, args.weak_std, args.weak_var)
    arrays = prior_arrays(w, mu, cov)
    def dofs(mask):
        return [BODY[i // 3] + "." + "xyz"[i % 3] for i in np.flatnonzero(mask)]
    provenance = (
        f"GMM ({k_best} components, full covariance) over SMPL-X body_pose (63, axis-angle) from "
        f"{len(clips)} CMU Graphics Lab Motion Capture Database clips (motion-prior folder, index.csv; "
        f"sha256 of index.csv's concatenated sha256 fields {digest.hexdigest()}; subjects "
        f"{', '.join(sorted(EXCLUDED_SUBJECTS))} excluded), {n_frames} frames without index.csv's glitch frames and "
        f"implausible_frames; 1 in {args.stride} of them and its left/right mirror fitted. The data used in this project was obtained from "
        f"mocap.cs.cmu.edu. The database was created with funding from NSF EIA-0196217. K chosen by held-out "
        f"log-likelihood ({', '.join(f'K={k}: {s:.2f}' for k, s in scores.items())}); unobserved DOFs "
        f"(variance {args.unobserved_var}): {', '.join(dofs(unobserved))}; weakly observed directions (data std < "
        f"{args.weak_std} rad, regularisation {args.weak_var}): {', '.join(f'{j} {n}' for j, n in weak.items())}. Command: python tools/learn_pose_prior.py "
        f"--components {' '.join(map(str, args.components))} --holdout {args.holdout} --reg {args.reg} "
        f"--unobserved-var {args.unobserved_var} --weak-std {args.weak_std} --weak-var {args.weak_var} --stride {args.stride} --seed {args.seed}. Retargeting: see tools/learn_pose_prior.py."
    )
    np.savez_compressed(args.out, **arrays, provenance=np.array(provenance))
    print(f"K={k_best}: {2 * n_frames} frames -> {args.out} ({os.path.getsize(args.out) / 1e3:.0f} kB, "
          f"{time.perf_counter() - t0:.0f} s)")
    print("component weights:", np.round(w, 3))

    if args.report:
        from streamcap.body.priors import JOINT_LIMITS

        print("\n" + report_index_check(clips, rows))
        print("\nRetarget validation (default body model vs BVH FK, all clips, non-glitch frames):")
        print(report_validation(clips))
        priors = {}
        if args.baseline:
            with np.load(args.baseline) as f:
                priors["old"] = {k: f[k] for k in ("weights", "means", "precisions_cholesky", "log_det_precision")}
        priors[f"new (train split, K={k_best})"] = prior_arrays(*fits[k_best])
        print("\nCoverage: GMM cost of held-out clips (train split model; shipped model refitted on all clips):")
        print(report_coverage(test, priors))
        old = np.asarray(JOINT_LIMITS, dtype=np.float64)
        new = suggest_limits(clips, old)
        dropped = {c.clip_id: c.implausible for c in clips if c.implausible}
        print(f"\nImplausible frames dropped ({sum(dropped.values())}): {dropped}")
        print("\nJoint limits (suggest_limits: clean clips, category-balanced 0.5..99.5 percentile + 0.1 rad):")
        print(report_joint_limits(clips, old, new))
        print(format_limits(new))


if __name__ == "__main__":
    sys.exit(run_tool("tools/learn_pose_prior.py", main))
