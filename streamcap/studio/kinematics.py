"""Rotation and skeleton helpers for scripting SMPL-X poses (numpy, batched over frames).

Poses are written in an *anatomical* frame (x = subject's left, y = up, z = forward) and mapped
into whatever frame the loaded body model uses at rest (SMPL-X: the same; another model may differ),
so the scripts do not depend on the model's axis convention. Rest joint frames are identity in the
model frame (SMPL-X convention), so a local rotation is expressed in the model's rest axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from streamcap.body.skeleton import JOINT_NAMES, PARENTS

J = {n: i for i, n in enumerate(JOINT_NAMES)}
NUM_BODY_JOINTS = 22  # pelvis + the 21 joints of body_pose


def axis_angle_to_matrix(aa: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 3, 3) rotation matrices."""
    aa = np.asarray(aa, dtype=np.float64)
    return Rotation.from_rotvec(aa.reshape(-1, 3)).as_matrix().reshape(aa.shape[:-1] + (3, 3))


def matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) axis-angle (angle in [0, pi])."""
    R = np.asarray(R, dtype=np.float64)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def rotation_about(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """axis (..., 3) unit, angle (...) rad -> (..., 3, 3) rotation by `angle` about `axis`."""
    return axis_angle_to_matrix(np.asarray(axis) * np.asarray(angle)[..., None])


def slerp_matrices(R0: np.ndarray, R1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(..., 3, 3), (..., 3, 3), weights (...) in [0, 1] -> (..., 3, 3) R0 exp(w log(R0^T R1))."""
    rel = matrix_to_axis_angle(np.swapaxes(R0, -1, -2) @ R1)
    return R0 @ axis_angle_to_matrix(rel * np.asarray(w)[..., None])


def normalize(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3) unit vectors (zero vectors stay zero)."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 1e-12, n, 1.0)


@dataclass(frozen=True)
class RestSkeleton:
    """One person's rest joints (55, 3) in the model frame and the anatomical basis B (3, 3),
    whose columns are the model-frame directions of the subject's left, up and forward."""

    joints: np.ndarray
    basis: np.ndarray

    @staticmethod
    def from_joints(joints: np.ndarray) -> "RestSkeleton":
        """Infer the anatomical axes from rest joints (55, 3): up = pelvis->neck, left = right->left hip."""
        joints = np.asarray(joints, dtype=np.float64)
        up = normalize(joints[J["neck"]] - joints[J["pelvis"]])
        left = joints[J["left_hip"]] - joints[J["right_hip"]]
        left = normalize(left - up * (left @ up))
        forward = np.cross(left, up)
        return RestSkeleton(joints, np.stack([left, up, forward], axis=1))

    def direction(self, parent: str, child: str) -> np.ndarray:
        """(3,) unit rest direction from joint `parent` to joint `child` (model frame)."""
        return normalize(self.joints[J[child]] - self.joints[J[parent]])

    @property
    def floor_to_pelvis(self) -> float:
        """Rest height of the pelvis above the lower ankle along up (m); the foot sole is below."""
        up = self.basis[:, 1]
        ankles = self.joints[[J["left_ankle"], J["right_ankle"]]] @ up
        return float(self.joints[J["pelvis"]] @ up - ankles.min())

    def length(self, a: str, b: str) -> float:
        return float(np.linalg.norm(self.joints[J[a]] - self.joints[J[b]]))


def forward_kinematics(rest: RestSkeleton, global_rot: np.ndarray, transl: np.ndarray, local_rot: np.ndarray,
                       num_joints: int = NUM_BODY_JOINTS) -> tuple[np.ndarray, np.ndarray]:
    """SMPL-X FK of the first `num_joints` joints: global_rot (F, 3, 3) model->world, transl (F, 3),
    local_rot (F, 55, 3, 3) -> (world rotations (F, n, 3, 3), world positions (F, n, 3)).

    Matches the body model: the pelvis ends at rest_pelvis + transl, children follow rest offsets.
    """
    F = global_rot.shape[0]
    G = np.empty((F, num_joints, 3, 3))
    X = np.empty((F, num_joints, 3))
    G[:, 0] = global_rot
    X[:, 0] = rest.joints[0] + transl
    for j in range(1, num_joints):
        p = PARENTS[j]
        G[:, j] = G[:, p] @ local_rot[:, j]
        X[:, j] = X[:, p] + np.einsum("fij,j->fi", G[:, p], rest.joints[j] - rest.joints[p])
    return G, X


def two_bone_ik(root: np.ndarray, target: np.ndarray, pole: np.ndarray, l1: float, l2: float,
                max_reach: float = 0.98) -> tuple[np.ndarray, np.ndarray]:
    """Analytic two-bone IK: root (F, 3), target (F, 3), pole (F, 3) direction the middle joint bends
    toward -> (middle joint positions (F, 3), reachable end positions (F, 3)); targets beyond
    max_reach * (l1 + l2) are pulled in along the root->target line."""
    d = target - root
    dist = np.linalg.norm(d, axis=-1, keepdims=True)
    axis = d / np.maximum(dist, 1e-9)
    dist_c = np.clip(dist, abs(l1 - l2) + 1e-3, max_reach * (l1 + l2))
    end = root + axis * dist_c
    # distance along the axis to the middle joint's foot, and its offset from the axis
    a = (l1 * l1 - l2 * l2 + dist_c * dist_c) / (2 * dist_c)
    h = np.sqrt(np.maximum(l1 * l1 - a * a, 0.0))
    side = normalize(pole - axis * np.sum(pole * axis, axis=-1, keepdims=True))
    return root + axis * a + side * h, end


def arm_rotations(rest: RestSkeleton, side: str, G_collar: np.ndarray, shoulder: np.ndarray, elbow: np.ndarray,
                  wrist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations (F, 3, 3) of `side` shoulder and elbow that put the elbow and wrist at the given
    world positions (F, 3), bending the elbow as a hinge. G_collar (F, 3, 3): the collar's world rotation."""
    s, e, w = f"{side}_shoulder", f"{side}_elbow", f"{side}_wrist"
    d_upper = rest.direction(s, e)
    d_fore = rest.direction(e, w)
    # hinge axis: positive rotation about it flexes the elbow (forearm swings forward from a T-pose)
    hinge_anat = np.array([0.0, -1.0, 0.0]) if side == "left" else np.array([0.0, 1.0, 0.0])
    h = rest.basis @ hinge_anat
    h = normalize(h - d_upper * (h @ d_upper))
    u = normalize(elbow - shoulder)
    v = normalize(wrist - elbow)
    n = np.cross(u, v)
    straight = np.linalg.norm(n, axis=-1) < 1e-6
    # world hinge for a (nearly) straight arm: keep the collar's posed hinge, made perpendicular to u
    n_fallback = np.einsum("fij,j->fi", G_collar, h)
    n = np.where(straight[:, None], n_fallback, n)
    n = normalize(n - u * np.sum(n * u, axis=-1, keepdims=True))
    world_frame = np.stack([u, n, np.cross(u, n)], axis=-1)  # columns
    rest_frame = np.stack([d_upper, h, np.cross(d_upper, h)], axis=-1)
    R_world = world_frame @ rest_frame.T
    R_shoulder = np.swapaxes(G_collar, -1, -2) @ R_world
    # elbow: rotate the rest forearm direction about the hinge onto v (expressed in the upper arm's frame)
    v_local = np.einsum("fji,fj->fi", R_world, v)
    f_perp = normalize(d_fore - h * (d_fore @ h))
    v_perp = normalize(v_local - h * (v_local @ h)[:, None])
    angle = np.arctan2(np.cross(f_perp, v_perp) @ h, v_perp @ f_perp)
    R_elbow = rotation_about(np.broadcast_to(h, v.shape), angle)
    return R_shoulder, R_elbow
