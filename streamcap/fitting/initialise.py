"""A body pose from a triangulated skeleton, in closed form: the start point of a new track's fit.

`pose_from_skeleton(rest_joints, keypoints3d)` poses the 55-joint SMPL-X tree so that its bones
point where the triangulated BODY_25 skeleton's bones point: the pelvis from the hip line and the
trunk direction, the spine's twist from the shoulder line, each limb by its two-bone plane (the
upper bone's rotation puts the hinge axis of the elbow or knee normal to the limb's plane, so the
hinge bends in its anatomical direction), hands and feet from their keypoints when measured, the
head from the nose and ears. Only directions are used: bone lengths (the shape) are left to the
solver. A fit that starts here is within the robust data terms' reach for any pose the skeleton
shows (sitting, kneeling, lying, arms overhead); one that starts at the rest pose is not (its
Geman-McClure terms are saturated for a limb half a metre away).

Frames: rest joints are in the model frame (y up, +z front, +x the subject's left), keypoints in
the world; a joint's world rotation G_j maps rest directions to world directions, its local
rotation is G_parent^T G_j (axis-angle, as `FitParams.pose`).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from streamcap.body.skeleton import NUM_JOINTS, PARENTS

# BODY_25 keypoints
NOSE, NECK, R_SHOULDER, R_ELBOW, R_WRIST, L_SHOULDER, L_ELBOW, L_WRIST, MID_HIP = 0, 1, 2, 3, 4, 5, 6, 7, 8
R_HIP, R_KNEE, R_ANKLE, L_HIP, L_KNEE, L_ANKLE, R_EAR, L_EAR = 9, 10, 11, 12, 13, 14, 17, 18
L_BIG_TOE, L_SMALL_TOE, R_BIG_TOE, R_SMALL_TOE = 19, 20, 22, 23
# wholebody135 hand keypoints (hand21 order: 5 index MCP, 9 middle MCP, 17 pinky MCP)
L_HAND, R_HAND = 25, 46
# SMPL-X joints
PELVIS, SPINE = 0, (3, 6, 9)
NECK_J, HEAD_J = 12, 15
# (upper joint, lower joint, end joint, keypoints upper / lower / end, hinge axis of the lower joint
# in the rest frame: the axis about which a positive rotation flexes it, see JOINT_LIMITS' signs)
LIMBS = (
    (16, 18, 20, L_SHOULDER, L_ELBOW, L_WRIST, (0.0, -1.0, 0.0)),  # left elbow flexes about -y
    (17, 19, 21, R_SHOULDER, R_ELBOW, R_WRIST, (0.0, 1.0, 0.0)),
    (1, 4, 7, L_HIP, L_KNEE, L_ANKLE, (1.0, 0.0, 0.0)),  # knees flex about +x
    (2, 5, 8, R_HIP, R_KNEE, R_ANKLE, (1.0, 0.0, 0.0)),
)
# (joint, keypoint at the joint, keypoints whose mean its bone points to)
ENDS = (
    (20, L_WRIST, (L_HAND + 9,)), (21, R_WRIST, (R_HAND + 9,)),  # wrist -> middle finger MCP
    (7, L_ANKLE, (L_BIG_TOE, L_SMALL_TOE)), (8, R_ANKLE, (R_BIG_TOE, R_SMALL_TOE)),  # ankle -> toes
)
_STRAIGHT = 0.25  # sin of the limb angle under which its plane is too ill-defined to set the twist


def pose_from_skeleton(rest_joints: np.ndarray, rest_keypoints: np.ndarray, keypoints3d: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray] | None:
    """rest_joints (55, 3) and rest_keypoints (135, 3) of the model at zero pose (model frame),
    keypoints3d (135, 4) triangulated world points (conf 0 / NaN missing) -> (pose (55, 3)
    axis-angle, pelvis world position (3,)), or None without both hips, or a hip and the shoulders.
    Joints whose bones are not measured keep the rest pose relative to their parent."""
    ok = np.isfinite(keypoints3d[:, :3]).all(1) & (keypoints3d[:, 3] > 0)
    P = np.where(ok[:, None], keypoints3d[:, :3], np.nan)
    have = lambda *ks: all(ok[k] for k in ks)  # noqa: E731
    rest_dir = lambda a, b: _unit(rest_keypoints[b] - rest_keypoints[a])  # noqa: E731

    # pelvis: hip line (subject's left = model +x) and trunk direction (model +y)
    if have(L_HIP, R_HIP):
        across_t, across_r = P[L_HIP] - P[R_HIP], rest_dir(R_HIP, L_HIP)
        hip_centre = 0.5 * (P[L_HIP] + P[R_HIP])
        hip_centre_r = 0.5 * (rest_keypoints[L_HIP] + rest_keypoints[R_HIP])
    elif have(L_SHOULDER, R_SHOULDER) and (ok[L_HIP] or ok[R_HIP]):
        across_t, across_r = P[L_SHOULDER] - P[R_SHOULDER], rest_dir(R_SHOULDER, L_SHOULDER)
        h = L_HIP if ok[L_HIP] else R_HIP
        hip_centre, hip_centre_r = P[h], rest_keypoints[h]
    else:
        return None
    shoulders = have(L_SHOULDER, R_SHOULDER)
    neck_t = 0.5 * (P[L_SHOULDER] + P[R_SHOULDER]) if shoulders else P[NECK]
    neck_r = 0.5 * (rest_keypoints[L_SHOULDER] + rest_keypoints[R_SHOULDER])
    up_r = _unit(neck_r - hip_centre_r)
    if np.isfinite(neck_t).all():
        G0 = _frame_rotation(across_r, up_r, across_t, neck_t - hip_centre)
    else:  # no trunk: the hip line and the world's vertical guess
        G0 = _frame_rotation(across_r, up_r, across_t, np.array([0.0, 0.0, 1.0]))
    G = np.zeros((NUM_JOINTS, 3, 3))
    local = np.tile(np.eye(3), (NUM_JOINTS, 1, 1))
    local[PELVIS] = G0

    # spine: the shoulders' twist about the trunk, a third per spine joint
    if shoulders:
        up_w = G0 @ up_r
        a = _flat(G0 @ rest_dir(R_SHOULDER, L_SHOULDER), up_w)
        b = _flat(P[L_SHOULDER] - P[R_SHOULDER], up_w)
        if a is not None and b is not None:
            angle = np.arctan2(np.dot(np.cross(a, b), up_w), np.dot(a, b))
            twist = Rotation.from_rotvec(up_r * angle / 3).as_matrix()  # about the trunk, in the pelvis' rest frame
            for j in SPINE:
                local[j] = twist

    _compose(local, G, upto=14)
    # head: nose direction and ear line, half to the neck, half to the head
    if ok[NOSE] and shoulders:
        target = G[9].T @ (P[NOSE] - neck_t)
        nose_r = _unit(rest_keypoints[NOSE] - neck_r)
        R = min_rotation(nose_r, target)
        if have(L_EAR, R_EAR):
            R = _frame_rotation(nose_r, rest_dir(R_EAR, L_EAR), target, G[9].T @ (P[L_EAR] - P[R_EAR]))
        half = Rotation.from_matrix(R).as_rotvec() / 2
        local[NECK_J] = local[HEAD_J] = Rotation.from_rotvec(half).as_matrix()

    # limbs: the upper bone along its target, twisted so the hinge axis is normal to the limb plane
    for upper, lower, end, ku, kl, ke, hinge in LIMBS:
        if not have(ku, kl):
            continue
        parent = PARENTS[upper]
        _compose(local, G, upto=parent)
        a_r = rest_dir(ku, kl)
        a_t = _unit(P[kl] - P[ku])
        h_r = np.asarray(hinge)
        world = None
        if ok[ke]:
            f_t = _unit(P[ke] - P[kl])
            n = np.cross(a_t, f_t)
            if np.linalg.norm(n) > _STRAIGHT:
                world = _frame_rotation(a_r, h_r, a_t, n)
        if world is None:  # straight or unmeasured: the smallest rotation, keeping the parent's twist
            world = min_rotation(G[parent] @ a_r, a_t) @ G[parent]
        local[upper] = G[parent].T @ world
        if ok[ke]:
            G_upper = world
            local[lower] = min_rotation(rest_dir(kl, ke), G_upper.T @ (P[ke] - P[kl]))

    # hands and feet from their own keypoints
    _compose(local, G, upto=NUM_JOINTS - 1)
    for joint, k0, ks in ENDS:
        if ok[k0] and all(ok[k] for k in ks):
            target = np.mean([P[k] for k in ks], axis=0) - P[k0]
            rest = np.mean([rest_keypoints[k] for k in ks], axis=0) - rest_keypoints[k0]
            local[joint] = min_rotation(rest, G[PARENTS[joint]].T @ target)
    pose = Rotation.from_matrix(local).as_rotvec()
    # the pelvis joint sits above the hips' centre: place it so that the hips' centre lands on target
    pelvis = hip_centre - G0 @ (hip_centre_r - rest_joints[PELVIS])
    return pose, pelvis


def _compose(local: np.ndarray, G: np.ndarray, upto: int) -> None:
    """World rotations G[j] = G[parent] local[j] for joints 0..upto (parents precede children)."""
    for j in range(upto + 1):
        G[j] = local[j] if PARENTS[j] < 0 else G[PARENTS[j]] @ local[j]


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 1e-12 else v


def _flat(v: np.ndarray, axis: np.ndarray) -> np.ndarray | None:
    """v projected onto the plane normal to the unit axis, unit; None when v is along the axis."""
    p = v - np.dot(v, axis) * axis
    n = np.linalg.norm(p)
    return p / n if n > 1e-6 else None


def min_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3,), (3,) -> (3, 3) the smallest rotation taking direction a onto direction b (a half turn
    about a perpendicular axis when they are opposite)."""
    a, b = _unit(a), _unit(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        perp = _flat(np.array([1.0, 0.0, 0.0]), a)
        perp = perp if perp is not None else _flat(np.array([0.0, 1.0, 0.0]), a)
        return Rotation.from_rotvec(np.pi * perp).as_matrix()
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c)).as_matrix()


def _frame_rotation(a_r: np.ndarray, b_r: np.ndarray, a_t: np.ndarray, b_t: np.ndarray) -> np.ndarray:
    """The rotation taking direction a_r exactly to a_t and b_r as close as possible to b_t (b
    orthogonalised against a on both sides) -> (3, 3)."""
    def frame(a, b):
        x = _unit(a)
        y = _flat(b, x)
        if y is None:
            return None
        return np.stack([x, y, np.cross(x, y)], axis=1)

    Fr, Ft = frame(a_r, b_r), frame(a_t, b_t)
    if Fr is None or Ft is None:
        return min_rotation(a_r, a_t)
    return Ft @ Fr.T
