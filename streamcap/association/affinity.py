"""Affinity kernels between 2D detections and between detections and predicted 3D people.

Pure functions; one call scores every pair in a compiled (numba) loop, which at association sizes
(tens of detections) costs less than numpy's per-call overhead. Affinities lie in
[0, 1] (1 = certainly the same person); 0 also means "no evidence" (too few common joints), so a
matcher can gate on a positive value. Only the 25 BODY_25 joints are used to associate: hands and
face are small, noisy and would cost 5x more for no gain in identity.
"""

from __future__ import annotations

import numba
import numpy as np


ASSOCIATION_JOINTS = slice(0, 25)


def detection_scale(keypoints: np.ndarray, min_confidence: float) -> np.ndarray:
    """keypoints (D, J, 3) px -> (D,) person scale in px: diagonal of the confident keypoints' box (>= 1)."""
    kp = np.ascontiguousarray(keypoints, dtype=np.float64)
    out = np.empty(kp.shape[0])
    _detection_scales(kp, float(min_confidence), out)
    return out


@numba.njit(cache=True, nogil=True)
def _detection_scales(keypoints: np.ndarray, min_confidence: float, out: np.ndarray) -> None:
    """keypoints (D, J, 3) px -> out (D,) detection_scale."""
    for d in range(keypoints.shape[0]):
        out[d] = _box_diagonal(keypoints[d], keypoints.shape[1], min_confidence)


@numba.njit(cache=True, nogil=True, inline="always")
def _box_diagonal(keypoints: np.ndarray, num_joints: int, min_confidence: float) -> float:
    """keypoints (>= num_joints, 3) px -> diagonal of the box of the first num_joints keypoints with
    conf > min_confidence, at least 1 (1 when none is)."""
    x0 = y0 = np.inf
    x1 = y1 = -np.inf
    for j in range(num_joints):
        if keypoints[j, 2] > min_confidence:
            x0, x1 = min(x0, keypoints[j, 0]), max(x1, keypoints[j, 0])
            y0, y1 = min(y0, keypoints[j, 1]), max(y1, keypoints[j, 1])
    w, h = x1 - x0, y1 - y0
    diag = np.sqrt(w * w + h * h)  # NaN (inf - inf) where no keypoint is confident
    return max(diag if np.isfinite(diag) else 0.0, 1.0)


def ray_pair_affinity(
    origins: np.ndarray,
    directions: np.ndarray,
    confidence: np.ndarray,
    view: np.ndarray,
    max_distance: float,
    min_common_joints: int,
) -> np.ndarray:
    """Pairwise cross-view affinity of detections from back-projected keypoint rays.

    origins (D, J or 1, 3), directions (D, J, 3) world rays per detection joint; confidence (D, J), <= 0 missing;
    view (D,) int view index -> (D, D) symmetric affinity in [0, 1], 0 on the diagonal, for
    same-view pairs and pairs with fewer than min_common_joints joints seen by both. Per joint,
    1 - d / max_distance (clipped at 0) with d the closest distance in metres between the two
    rays ((near-)parallel rays carry no evidence); joints are averaged with weights sqrt(conf_a conf_b).
    """
    D = directions.shape[0]
    out = np.zeros((D, D))
    if D:
        _ray_pair_affinity(np.ascontiguousarray(origins, dtype=np.float64), np.ascontiguousarray(directions, dtype=np.float64),
                           np.ascontiguousarray(confidence, dtype=np.float64), np.ascontiguousarray(view, dtype=np.int64),
                           float(max_distance), int(min_common_joints), out)
    return out


@numba.njit(cache=True, nogil=True)
def _ray_pair_affinity(origins, directions, confidence, view, max_distance, min_common_joints, out):
    """ray_pair_affinity into out (D, D) (zeros on entry). Ray distances in Plucker form: with moments
    m = o x d, |d_a . m_b + d_b . m_a| / |d_a x d_b|, and |d_a x d_b|^2 = 1 - (d_a . d_b)^2."""
    D, J = directions.shape[0], directions.shape[1]
    per_joint_origin = origins.shape[1] > 1
    moment = np.empty((D, J, 3))
    root_conf = np.zeros((D, J))  # sqrt(conf), 0 where missing
    for a in range(D):
        for j in range(J):
            if confidence[a, j] > 0:
                root_conf[a, j] = np.sqrt(confidence[a, j])
            o = j if per_joint_origin else 0
            ox, oy, oz = origins[a, o, 0], origins[a, o, 1], origins[a, o, 2]
            dx, dy, dz = directions[a, j, 0], directions[a, j, 1], directions[a, j, 2]
            moment[a, j, 0] = oy * dz - oz * dy
            moment[a, j, 1] = oz * dx - ox * dz
            moment[a, j, 2] = ox * dy - oy * dx
    for a in range(D):
        for b in range(a + 1, D):
            if view[a] == view[b]:
                continue
            common = 0
            weight_sum = 0.0
            total = 0.0
            for j in range(J):
                w = root_conf[a, j] * root_conf[b, j]
                if w == 0:
                    continue
                common += 1
                weight_sum += w
                cos = directions[a, j, 0] * directions[b, j, 0] + directions[a, j, 1] * directions[b, j, 1] + directions[a, j, 2] * directions[b, j, 2]
                sin = np.sqrt(max(1.0 - cos * cos, 0.0))
                if not sin > 1e-6:  # (near-)parallel or missing: no evidence
                    continue
                num = (directions[a, j, 0] * moment[b, j, 0] + directions[a, j, 1] * moment[b, j, 1] + directions[a, j, 2] * moment[b, j, 2]
                       + directions[b, j, 0] * moment[a, j, 0] + directions[b, j, 1] * moment[a, j, 1] + directions[b, j, 2] * moment[a, j, 2])
                dist = abs(num) / sin
                if dist < max_distance:  # False for NaN
                    total += w * (1.0 - dist / max_distance)
            if common >= min_common_joints and weight_sum > 0:
                out[a, b] = out[b, a] = total / weight_sum


def reprojection_affinity(
    projected: np.ndarray,
    predicted_valid: np.ndarray,
    keypoints: np.ndarray,
    scale: np.ndarray,
    max_normalized_error: float,
    min_common_joints: int,
) -> np.ndarray:
    """Affinity of predicted people to detections from reprojection distance.

    projected (T, D, J, 2) px: each predicted person's 3D joints projected into each detection's
    view; predicted_valid (T, D, J) bool; keypoints (D, J, 3); scale (D,) px person size -> (T, D) in
    [0, 1]: 1 - e / max_normalized_error clipped at 0, with e the confidence-weighted mean joint
    distance divided by the detection's scale; 0 where fewer than min_common_joints joints are in both.
    """
    T, D = projected.shape[0], keypoints.shape[0]
    out = np.zeros((T, D))
    if T and D:
        _reprojection_affinity(np.ascontiguousarray(projected, dtype=np.float64), np.ascontiguousarray(predicted_valid, dtype=np.bool_),
                               np.ascontiguousarray(keypoints, dtype=np.float64), np.ascontiguousarray(scale, dtype=np.float64),
                               float(max_normalized_error), int(min_common_joints), out)
    return out


@numba.njit(cache=True, nogil=True)
def _reprojection_affinity(projected, predicted_valid, keypoints, scale, max_normalized_error, min_common_joints, out):
    """reprojection_affinity into out (T, D)."""
    T, D, J = projected.shape[0], projected.shape[1], projected.shape[2]
    for t in range(T):
        for d in range(D):
            common = 0
            weight_sum = 0.0
            total = 0.0
            for j in range(J):
                w = keypoints[d, j, 2]
                if not (predicted_valid[t, d, j] and w > 0):
                    continue
                dx = projected[t, d, j, 0] - keypoints[d, j, 0]
                dy = projected[t, d, j, 1] - keypoints[d, j, 1]
                dist = np.sqrt(dx * dx + dy * dy)
                if np.isfinite(dist):
                    common += 1
                    weight_sum += w
                    total += w * dist
            if common >= min_common_joints:
                aff = min(max(1.0 - total / weight_sum / scale[d] / max_normalized_error, 0.0), 1.0)
                out[t, d] = aff if aff == aff else 0.0  # NaN (e.g. a zero scale) is no evidence


def combine_affinity(geometric: np.ndarray, appearance: np.ndarray | None, appearance_weight: float) -> np.ndarray:
    """Geometric (...) and optional appearance (...) affinities -> (...) combined; NaN appearance = absent.

    A pair keeps 0 when geometry rules it out (appearance cannot create geometric evidence); else the
    weighted mean of the two where appearance exists.
    """
    if appearance is None or appearance_weight <= 0:
        return geometric
    has = np.isfinite(appearance)
    mixed = (1.0 - appearance_weight) * geometric + appearance_weight * np.nan_to_num(appearance)
    return np.where((geometric > 0) & has, mixed, geometric)
