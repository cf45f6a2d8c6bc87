"""Affinity kernels between 2D detections and between detections and predicted 3D people.

Pure, vectorised numpy: one call scores every pair, no Python loop over joints. Affinities lie in
[0, 1] (1 = certainly the same person); 0 also means "no evidence" (too few common joints), so a
matcher can gate on a positive value. Only the 25 BODY_25 joints are used to associate: hands and
face are small, noisy and would cost 5x more for no gain in identity.
"""

from __future__ import annotations

import numpy as np


ASSOCIATION_JOINTS = slice(0, 25)


def detection_scale(keypoints: np.ndarray, min_confidence: float) -> np.ndarray:
    """keypoints (D, J, 3) px -> (D,) person scale in px: diagonal of the confident keypoints' box (>= 1)."""
    ok = keypoints[..., 2] > min_confidence
    # per coordinate over the last axis: reducing (D, J, 2) over its middle axis is 3x slower
    x, y = keypoints[..., 0], keypoints[..., 1]
    w = np.where(ok, x, -np.inf).max(-1) - np.where(ok, x, np.inf).min(-1)
    h = np.where(ok, y, -np.inf).max(-1) - np.where(ok, y, np.inf).min(-1)
    diag = np.sqrt(w * w + h * h)  # NaN (inf - inf) where no keypoint is confident
    return np.maximum(np.where(np.isfinite(diag), diag, 0.0), 1.0)


def ray_pair_distance(origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """origins (D, J or 1, 3), unit directions (D, J, 3) of rays -> (D, D, J) closest distance between rays
    (m) of the same joint of every detection pair; inf for (near-)parallel rays, which carry no evidence.

    Plucker form: with moments m = o x d, |d_i . m_j + d_j . m_i| / |d_i x d_j|, and
    |d_i x d_j|^2 = 1 - (d_i . d_j)^2; two batched matmuls, no cross product per pair.
    """
    return _ray_pair_distance_jdd(origins, directions).transpose(1, 2, 0)


def _ray_pair_distance_jdd(origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """ray_pair_distance laid out (J, D, D), the order the matmuls produce (no transposed copy)."""
    d = np.ascontiguousarray(directions.transpose(1, 0, 2))  # (J, D, 3)
    o = np.broadcast_to(origins.transpose(1, 0, 2), d.shape)
    # o x d written out: np.cross costs more in argument handling than in arithmetic at these sizes
    m = np.empty_like(d)
    m[..., 0] = o[..., 1] * d[..., 2] - o[..., 2] * d[..., 1]
    m[..., 1] = o[..., 2] * d[..., 0] - o[..., 0] * d[..., 2]
    m[..., 2] = o[..., 0] * d[..., 1] - o[..., 1] * d[..., 0]
    # the (J, D, D) arrays dominate for many detections: computed in place, few temporaries
    dt = d.transpose(0, 2, 1)
    sin = d @ dt  # cos, then sin
    np.multiply(sin, sin, out=sin)
    np.subtract(1.0, sin, out=sin)
    np.maximum(sin, 0.0, out=sin)
    np.sqrt(sin, out=sin)
    dist = d @ m.transpose(0, 2, 1)  # d_i . m_j
    dist += m @ dt  # + d_j . m_i (the transpose, as a second matmul rather than a strided add)
    np.abs(dist, out=dist)
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(dist, sin, out=dist)
    np.copyto(dist, np.inf, where=~(sin > 1e-6))
    return dist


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
    rays; joints are averaged with weights sqrt(conf_a conf_b).
    """
    D = origins.shape[0]
    if D == 0:
        return np.zeros((0, 0))
    joint_aff = _ray_pair_distance_jdd(origins, directions)  # (J, D, D) distances, turned into affinities in place
    # NaN (missing joint) and inf (parallel) compare False: no evidence
    none = ~(joint_aff < max_distance)
    np.divide(joint_aff, max_distance, out=joint_aff)
    np.subtract(1.0, joint_aff, out=joint_aff)
    np.copyto(joint_aff, 0.0, where=none)
    c = np.sqrt(np.maximum(confidence, 0.0))  # (D, J)
    seen = (c > 0).astype(np.float64)
    common = seen @ seen.T  # joints seen by both, as matmuls rather than (D, D, J) reductions
    wsum = c @ c.T
    ct = c.T
    aff = np.einsum("jd,je,jde->de", ct, ct, joint_aff) / np.where(wsum > 0, wsum, 1.0)
    return np.where((common >= min_common_joints) & (view[:, None] != view[None, :]), aff, 0.0)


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
    if T == 0 or D == 0:
        return np.zeros((T, D))
    delta = projected - keypoints[None, :, :, :2]
    dist = np.sqrt(np.einsum("...k,...k->...", delta, delta))  # (T, D, J)
    finite = np.isfinite(dist)
    w = np.where(predicted_valid & finite, np.maximum(keypoints[None, :, :, 2], 0.0), 0.0)
    common = (w > 0).sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        err = (w * np.where(finite, dist, 0.0)).sum(-1) / w.sum(-1) / scale[None, :]
    aff = np.minimum(np.maximum(1.0 - err / max_normalized_error, 0.0), 1.0)
    # aff is NaN where no joint is common
    return np.where((common >= min_common_joints) & ~np.isnan(aff), aff, 0.0)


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
