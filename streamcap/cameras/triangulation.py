"""Confidence-weighted multi-view DLT triangulation with per-view outlier rejection.

Vectorised over points: one batched SVD per pass, no Python loop over points or joints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from streamcap.cameras.camera import Rig


@dataclass(frozen=True, eq=False)
class Triangulation:
    """points (N, 3) m, NaN where missing; confidence (N,) mean inlier confidence, 0 where missing;
    inliers (V, N) bool views used; reprojection_px (N,) mean inlier reprojection error, NaN where missing."""

    points: np.ndarray
    confidence: np.ndarray
    inliers: np.ndarray
    reprojection_px: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        """(N,) bool: a point was triangulated."""
        return ~np.isnan(self.points[:, 0])


def triangulate_dlt(P: np.ndarray, uv: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """P (V, 3, 4), undistorted pixels uv (V, N, 2), weights (V, N) >= 0 -> (N, 3) world points.

    Each view contributes the two rows u P3 - P1, v P3 - P2, normalised to unit length (so
    pixel scale does not skew the fit) and then scaled by its weight; X solves the 3x3 normal
    equations of A [X; 1] = 0 (one batched solve, much faster than a batched SVD). Points with
    fewer than two weighted views are NaN.
    """
    P = np.asarray(P, dtype=np.float64)
    uv = np.asarray(uv, dtype=np.float64)
    w = np.where(np.isfinite(uv).all(-1), np.asarray(weights, dtype=np.float64), 0.0)
    uv = np.where(w[..., None] > 0, uv, 0.0)
    V, N = w.shape
    rows = uv[..., None] * P[:, None, 2, None, :] - P[:, None, :2, :]  # (V, N, 2, 4)
    scale = w[..., None] / np.sqrt(np.sum(rows * rows, axis=-1))
    rows = rows * scale[..., None]
    A = rows.transpose(1, 0, 2, 3).reshape(N, 2 * V, 4)
    M = np.matmul(A.transpose(0, 2, 1), A)  # (N, 4, 4)
    # solve the symmetric 3x3 system M[:3, :3] X = -M[:3, 3] by its adjugate: no per-point LAPACK calls
    c0, c1, c2 = M[:, :3, 0], M[:, :3, 1], M[:, :3, 2]
    adj = np.stack([np.cross(c1, c2), np.cross(c2, c0), np.cross(c0, c1)], axis=1)  # rows of adj(M3)
    det = np.sum(c0 * adj[:, 0], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        X = -np.matmul(adj, M[:, :3, 3:])[..., 0] / det[:, None]
    X[((w > 0).sum(0) < 2) | ~(np.abs(det) > 0)] = np.nan
    return X


def reprojection_error(rig: Rig, X: np.ndarray, keypoints2d: np.ndarray) -> np.ndarray:
    """World points X (N, 3), keypoints2d (V, N, 3) [x, y, conf] distorted px -> (V, N) px error.

    NaN where the point is missing, the view does not observe it (conf <= 0) or it lies behind the camera.
    """
    kp = np.asarray(keypoints2d, dtype=np.float64)
    uv = rig.project(np.asarray(X, dtype=np.float64))  # (V, N, 2)
    err = np.linalg.norm(uv - kp[..., :2], axis=-1)
    return np.where(kp[..., 2] > 0, err, np.nan)


def _pinhole_error(P: np.ndarray, X: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """P (V, 3, 4), X (M, 3), undistorted uv (V, M, 2) -> (V, M) px; inf behind a camera or for NaN X."""
    x = np.matmul(X, P[:, :, :3].transpose(0, 2, 1)) + P[:, None, :, 3]  # (V, M, 3)
    z = x[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        du = x[..., 0] / z - uv[..., 0]
        dv = x[..., 1] / z - uv[..., 1]
        e = np.sqrt(du * du + dv * dv)
    return np.where(z > 1e-9, e, np.inf)


def _view_to_drop(P, uv, conf, inliers, idx) -> np.ndarray:
    """(n,) for points idx: the inlier view whose removal leaves the smallest worst residual.

    Leave-one-out rather than "drop the worst residual": a gross outlier drags the joint fit
    towards itself, so the largest residual can sit on a good view. All V candidates of all n
    points are solved in one batched DLT.
    """
    V, n = inliers.shape[0], idx.size
    inl = inliers[:, idx]  # (V, n)
    keep = inl[None] & ~np.eye(V, dtype=bool)[:, :, None]  # (candidate, V, n)
    w = np.where(keep, conf[:, idx][None], 0.0).transpose(1, 0, 2).reshape(V, V * n)
    uv_c = np.broadcast_to(uv[:, None, idx], (V, V, n, 2)).reshape(V, V * n, 2)
    X = triangulate_dlt(P, uv_c, w)  # (V * n, 3), candidate-major
    e = _pinhole_error(P, X, uv_c).reshape(V, V, n).transpose(1, 0, 2)  # (candidate, V, n)
    e = np.where(keep, np.nan_to_num(e, nan=np.inf), -np.inf)
    score = np.where(inl, e.max(axis=1), np.inf)  # (candidate, n) worst remaining residual
    return np.argmin(score, axis=0)


def triangulate(
    rig: Rig,
    keypoints2d: np.ndarray,
    min_views: int = 2,
    outlier_px: float = 20.0,
    min_confidence: float = 0.0,
) -> Triangulation:
    """keypoints2d (V, N, 3) [x, y, conf] distorted px, one row per view of rig -> Triangulation.

    Observations with conf <= min_confidence are ignored; the rest are weighted by confidence.
    While a point's worst inlier view reprojects beyond outlier_px (measured in undistorted
    pixels, which differ from raw ones only by the local lens scale) and more than min_views
    inliers remain, one view is dropped (the one whose removal leaves the smallest worst
    residual) and the point re-triangulated. Points with fewer than min_views inliers are NaN
    with confidence 0. reprojection_px is measured in raw pixels.
    """
    if min_views < 2:
        raise ValueError(f"triangulate: min_views must be >= 2, got {min_views}")
    kp = np.asarray(keypoints2d, dtype=np.float64)
    if kp.ndim != 3 or kp.shape[0] != len(rig) or kp.shape[2] != 3:
        raise ValueError(f"triangulate: keypoints2d must be (V={len(rig)}, N, 3), got {kp.shape}")
    V, N, _ = kp.shape
    conf = np.nan_to_num(kp[..., 2], nan=0.0)
    inliers = (conf > min_confidence) & np.isfinite(kp[..., :2]).all(-1)
    uv = rig.undistort_points(kp[..., :2])
    P = rig.projection_matrices

    points = np.full((N, 3), np.nan)
    active = np.flatnonzero(inliers.sum(0) >= min_views)
    for _ in range(V - min_views + 1):
        if active.size == 0:
            break
        points[active] = triangulate_dlt(P, uv[:, active], np.where(inliers[:, active], conf[:, active], 0.0))
        e = np.where(inliers[:, active], _pinhole_error(P, points[active], uv[:, active]), -np.inf)
        drop = (e.max(axis=0) > outlier_px) & (inliers[:, active].sum(0) > min_views)
        if not drop.any():
            break
        active = active[drop]
        inliers[_view_to_drop(P, uv, conf, inliers, active), active] = False

    count = inliers.sum(0)
    ok = (count >= min_views) & np.isfinite(points).all(1)
    points[~ok] = np.nan
    inliers &= ok
    err = reprojection_error(rig, points, np.concatenate([kp[..., :2], inliers[..., None]], axis=-1))
    with np.errstate(invalid="ignore"):
        confidence = np.where(ok, (conf * inliers).sum(0) / np.maximum(count, 1), 0.0)
        reproj = np.where(inliers, np.nan_to_num(err, nan=np.inf), 0.0).sum(0) / np.maximum(count, 1)
    reproj = np.where(ok, reproj, np.nan)
    return Triangulation(points=points, confidence=confidence, inliers=inliers, reprojection_px=reproj)
