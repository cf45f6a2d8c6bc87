"""People that exactly one camera sees: a 3D skeleton from one view, with the depth from geometry.

One view fixes each keypoint's ray, not its depth. The depth comes from what is known about the
scene and about people (docs/FITTING.md, "People seen by one view"):

- the floor: the world's floor is Z = 0 (docs/CONVENTIONS.md); an ankle stands `ankle_height_m`
  above it, so an ankle's ray meets the plane Z = ankle_height_m where the foot is;
- the body's size: an adult's trunk (neck to mid hip) is about `trunk_m` long; without a seen
  ankle it sets the distance at which the detected trunk has that length.

The body is placed on a vertical plane through that point, facing the camera (each keypoint where
its ray meets the plane): the person's own depth relief (about +-0.15 m) is unknown from one view.
With both cues, the two distances must agree within `max_cue_disagreement` (a partial false
detection, a child, a person far off the floor fail it).

Pure functions; the tracker (`Tracker` with `independent_frames`) decides which detections are
candidates (owned by nobody, not explained by a captured person's reprojection: `explained_by`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from streamcap.cameras.camera import Camera

# BODY_25
NECK, MID_HIP, R_HIP, L_HIP, R_ANKLE, L_ANKLE, R_SHOULDER, L_SHOULDER = 1, 8, 9, 12, 11, 14, 2, 5
# each BODY_25 keypoint's mirror (the subject's other side): a left/right-swapped detection of a
# captured person is explained by the person too
MIRROR = np.array([0, 1, 5, 6, 7, 2, 3, 4, 8, 12, 13, 14, 9, 10, 11, 16, 15, 18, 17, 22, 23, 24, 19, 20, 21])


@dataclass
class SingleViewConfig:
    """[tracking.single_view]: capture of people seen by one camera only (snapshot mode,
    engine.independent_frames; the tracked mode never starts a person from one view).

    enabled: capture them (status "single_view", keypoint evidence SINGLE_VIEW).
    min_joints: confident body joints (2D conf > the tracker's min_confidence) a detection needs.
    ankle_height_m: height of the ankle keypoint above the floor (Z = 0).
    trunk_m: neck to mid-hip length of an adult (the size cue when no ankle is seen).
    max_cue_disagreement: the floor's and the trunk's distances may differ by this fraction.
    explained_fraction: a detection whose confident joints lie, for this fraction of them, within
      explained_radius x its box diagonal of a captured person's projected joints (same joint or
      its mirror) belongs to that person (a split or swapped skeleton, a duplicate).
    min_hip_height_m, max_hip_height_m: the placed hip centre must be this high above the floor.
    max_distance_m: a placed person farther from its camera than this is not in the capture volume.
    confidence: a single-view keypoint's confidence is its detection's times this (its depth is a
      prior's: expect ~0.2 m of error, docs/FITTING.md).
    """

    enabled: bool = True
    min_joints: int = 8
    ankle_height_m: float = 0.10
    trunk_m: float = 0.53
    max_cue_disagreement: float = 0.3
    explained_fraction: float = 0.5
    explained_radius: float = 0.1
    min_hip_height_m: float = 0.2
    max_hip_height_m: float = 1.3
    max_distance_m: float = 15.0
    confidence: float = 0.3


def box_diagonal(keypoints: np.ndarray, confident: np.ndarray) -> float:
    """keypoints (J, >= 2) px, confident (J,) bool -> the diagonal of the confident keypoints' box (>= 1 px)."""
    if not confident.any():
        return 1.0
    span = np.ptp(keypoints[confident, :2], axis=0)
    return max(float(np.hypot(*span)), 1.0)


def explained_by(keypoints: np.ndarray, confident: np.ndarray, projected: np.ndarray, fraction: float, radius: float) -> bool:
    """keypoints (25, >= 2) px of a detection, confident (25,) bool, projected (P, 25, 2) px other
    people's joints in the same view (NaN missing) -> whether one of them explains the detection:
    at least `fraction` of its confident joints lie within radius x its box diagonal of that
    person's same joint or mirror joint."""
    n = int(confident.sum())
    if n == 0 or projected.shape[0] == 0:
        return False
    tol = radius * box_diagonal(keypoints, confident)
    uv = keypoints[confident, :2]
    for person in projected:
        same = np.linalg.norm(person[confident] - uv, axis=1)
        mirror = np.linalg.norm(person[MIRROR][confident] - uv, axis=1)
        close = (same < tol) | (mirror < tol)  # False for NaN
        if close.sum() >= fraction * n:
            return True
    return False


def lift_single_view(camera: Camera, keypoints: np.ndarray, min_confidence: float, config: SingleViewConfig
                     ) -> tuple[np.ndarray, str] | tuple[None, str]:
    """One view's detection -> its skeleton in the world, or None and why not.

    camera: the view's camera; keypoints (K, 3) px and confidence (K >= 25: BODY_25 first, any
    more keypoints are placed too); min_confidence: keypoints at or below it are not used.
    Returns ((K, 3) world points, NaN where not placed, and the cue used: "floor" or "trunk"), or
    (None, reason) when the detection has too few joints, no depth cue, cues that disagree, or
    lands outside the plausible volume (behind the camera, hips below min_hip_height_m or above
    max_hip_height_m, farther than max_distance_m).
    """
    c = config
    kp = np.asarray(keypoints, dtype=np.float64)
    ok = kp[:, 2] > min_confidence
    body = ok[:25]
    if int(body.sum()) < c.min_joints:
        return None, "too few joints"
    torso = (body[NECK] or (body[R_SHOULDER] and body[L_SHOULDER])) and (body[MID_HIP] or (body[R_HIP] and body[L_HIP]))
    if not torso:
        return None, "no torso"
    _, d = camera.rays(kp[:, :2])
    C = camera.center
    feet = [C + (c.ankle_height_m - C[2]) / d[a, 2] * d[a] for a in (R_ANKLE, L_ANKLE) if body[a] and d[a, 2] < -1e-6]
    if feet:
        ground = np.mean(feet, axis=0)
        h = ground[:2] - C[:2]
    else:
        h = np.mean(d[:25][body, :2], axis=0)  # towards the body
    if not np.linalg.norm(h) > 1e-9:
        return None, "no horizontal direction"
    h = h / np.linalg.norm(h)
    along = d[:, :2] @ h
    unit = d / np.where(along > 1e-6, along, np.nan)[:, None]  # each ray's point at horizontal distance 1 along h
    floor = float(np.dot(ground[:2] - C[:2], h)) if feet else None
    trunk = None
    neck = unit[NECK] if body[NECK] else 0.5 * (unit[R_SHOULDER] + unit[L_SHOULDER])
    hip = unit[MID_HIP] if body[MID_HIP] else 0.5 * (unit[R_HIP] + unit[L_HIP])
    span = float(np.linalg.norm(neck - hip))
    if np.isfinite(span) and span > 1e-9:
        trunk = c.trunk_m / span
    if floor is None and trunk is None:
        return None, "no depth cue"
    if floor is not None and trunk is not None and abs(floor - trunk) > c.max_cue_disagreement * floor:
        return None, "floor and body size disagree"
    distance = floor if floor is not None else trunk
    if not 0 < distance <= c.max_distance_m:
        return None, "outside the capture volume"
    points = C + distance * unit
    points[~ok] = np.nan
    hip_z = float(C[2] + distance * hip[2])
    if not c.min_hip_height_m <= hip_z <= c.max_hip_height_m:
        return None, "hips at an implausible height"
    return points, "floor" if floor is not None else "trunk"
