"""Which keypoints each camera can see: capsule body proxies, image-space depth tests (numpy).

Every person is a set of capsules around the bones (radius in metres). A keypoint is hidden in a
view when a capsule of another person (inter-person) or of its own body (self) covers its pixel and
lies in front of it; capsules that contain the keypoint itself (its own limb) are ignored. Points on
the head (nose, eyes, ears, face) are instead hidden when they face away from the camera.
"""

from __future__ import annotations

import numpy as np

from streamcap.cameras.camera import Camera
from streamcap.keypoints import wholebody135 as wb
from streamcap.studio.kinematics import J

# (joint a, joint b, radius m); "head_centre" = mid-ears, a sphere
CAPSULES: tuple[tuple[str, str, float], ...] = (
    ("pelvis", "spine3", 0.11), ("left_hip", "left_collar", 0.08), ("right_hip", "right_collar", 0.08),
    ("neck", "head", 0.055), ("head_centre", "head_centre", 0.1),
    ("left_shoulder", "left_elbow", 0.05), ("left_elbow", "left_wrist", 0.04), ("left_wrist", "left_middle1", 0.035),
    ("right_shoulder", "right_elbow", 0.05), ("right_elbow", "right_wrist", 0.04),
    ("right_wrist", "right_middle1", 0.035),
    ("left_hip", "left_knee", 0.075), ("left_knee", "left_ankle", 0.055), ("left_ankle", "left_foot", 0.045),
    ("right_hip", "right_knee", 0.075), ("right_knee", "right_ankle", 0.055), ("right_ankle", "right_foot", 0.045),
)
CAPSULE_RADII = np.array([c[2] for c in CAPSULES])
HEAD_KEYPOINTS = np.array([wb.index(n) for n in ("nose", "right_eye", "left_eye", "right_ear", "left_ear")]
                          + list(range(wb.FACE.start, wb.FACE.stop)))
_HEAD_MASK = np.zeros(wb.NUM_KEYPOINTS, bool)
_HEAD_MASK[HEAD_KEYPOINTS] = True
CONTAIN_MARGIN = 0.02  # a keypoint this close to a capsule's surface belongs to that capsule (m)
DEPTH_MARGIN = 0.04  # an occluder's axis must be this much nearer than the keypoint (m)
FACING_COS = -0.15  # head points whose outward normal faces away more than this are hidden


def capsule_endpoints(joints: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """joints (..., 55, 3), keypoints (..., 135, 3) -> (..., K, 2, 3) capsule axis endpoints."""
    head_centre = 0.5 * (keypoints[..., wb.index("left_ear"), :] + keypoints[..., wb.index("right_ear"), :])

    def pt(name):
        return head_centre if name == "head_centre" else joints[..., J[name], :]

    return np.stack([np.stack([pt(a), pt(b)], axis=-2) for a, b, _ in CAPSULES], axis=-3)


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """p (..., D), segment a, b (..., D) -> (distance (...), parameter s in [0, 1] of the closest point)."""
    ab = b - a
    denom = np.sum(ab * ab, axis=-1)
    s = np.clip(np.sum((p - a) * ab, axis=-1) / np.where(denom > 1e-18, denom, 1.0), 0.0, 1.0)
    closest = a + s[..., None] * ab
    return np.linalg.norm(p - closest, axis=-1), s


def containing_capsules(keypoints: np.ndarray, capsules: np.ndarray) -> np.ndarray:
    """keypoints (..., N, 3), the same person's capsules (..., K, 2, 3) -> (..., N, K) bool: the
    keypoint lies inside (or on) the capsule, so the capsule cannot hide it."""
    d, _ = point_segment_distance(keypoints[..., :, None, :], capsules[..., None, :, 0, :], capsules[..., None, :, 1, :])
    return d < CAPSULE_RADII + CONTAIN_MARGIN


def covered(kp_uv: np.ndarray, kp_depth: np.ndarray, cap_uv: np.ndarray, cap_depth: np.ndarray,
            focal_px: float, ignore: np.ndarray | None = None) -> np.ndarray:
    """Image-space occlusion test. kp_uv (..., N, 2) px, kp_depth (..., N) m, capsules projected
    cap_uv (..., K, 2, 2), cap_depth (..., K, 2), ignore (..., N, K) bool -> (..., N) bool: some
    capsule's disc covers the pixel and its axis is nearer than the keypoint by DEPTH_MARGIN."""
    f32 = np.float32  # a pixel-level test: single precision halves the memory traffic
    px, py = kp_uv[..., :, None, 0].astype(f32), kp_uv[..., :, None, 1].astype(f32)
    ax, ay = cap_uv[..., None, :, 0, 0].astype(f32), cap_uv[..., None, :, 0, 1].astype(f32)
    bx, by = cap_uv[..., None, :, 1, 0].astype(f32), cap_uv[..., None, :, 1, 1].astype(f32)
    za, zb = cap_depth[..., None, :, 0].astype(f32), cap_depth[..., None, :, 1].astype(f32)
    dx, dy = bx - ax, by - ay
    denom = dx * dx + dy * dy
    s = np.clip(((px - ax) * dx + (py - ay) * dy) / np.maximum(denom, f32(1e-9)), 0, 1)
    ex, ey = px - ax - s * dx, py - ay - s * dy
    z = za + s * (zb - za)
    radius_px = CAPSULE_RADII.astype(f32) * f32(focal_px) / np.maximum(z, f32(1e-3))
    hit = (ex * ex + ey * ey < radius_px * radius_px) & (z > 0.05)
    hit &= z < kp_depth[..., :, None].astype(f32) - f32(DEPTH_MARGIN)
    if ignore is not None:
        hit &= ~ignore
    return hit.any(axis=-1)


def head_facing_away(camera: Camera, keypoints: np.ndarray) -> np.ndarray:
    """keypoints (..., 135, 3) -> (..., 135) bool: head points whose outward direction from the head
    centre points away from the camera (hidden by the head itself). Other points: False."""
    centre = 0.5 * (keypoints[..., wb.index("left_ear"), :] + keypoints[..., wb.index("right_ear"), :])
    outward = keypoints - centre[..., None, :]
    to_cam = camera.center - keypoints
    cos = np.sum(outward * to_cam, axis=-1) / (np.linalg.norm(outward, axis=-1) * np.linalg.norm(to_cam, axis=-1) + 1e-12)
    return _HEAD_MASK & (cos < FACING_COS)
