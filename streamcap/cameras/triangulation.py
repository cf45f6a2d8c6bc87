"""Confidence-weighted multi-view DLT triangulation with per-view outlier rejection.

One compiled kernel (numba) runs the whole robust triangulation of a batch of points: per point,
the normal equations of the weighted DLT rows, a closed-form 3x3 solve, reprojection errors and
the leave-one-out outlier passes. At tracking sizes (a few hundred points, 2-16 views) the numpy
version's cost was per-call overhead, not arithmetic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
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


# helpers are inlined into the kernel (numba IR inlining): no array views or calls per point and view
@numba.njit(cache=True, nogil=True, inline="always")
def _view_terms(P: np.ndarray, view: int, u: float, v: float, w: float, terms: np.ndarray) -> None:
    """P (V, 3, 4), undistorted pixel u, v, weight w -> terms[view] (10,) this view's share of A^T A,
    upper triangle row-major (00 01 02 03 11 12 13 22 23 33): its rows u P3 - P1, v P3 - P2, each
    normalised to unit length (so pixel scale does not skew the fit) and scaled by w."""
    for i in range(10):
        terms[view, i] = 0.0
    for k in range(2):
        a = u if k == 0 else v
        r0 = a * P[view, 2, 0] - P[view, k, 0]
        r1 = a * P[view, 2, 1] - P[view, k, 1]
        r2 = a * P[view, 2, 2] - P[view, k, 2]
        r3 = a * P[view, 2, 3] - P[view, k, 3]
        s = w * w / (r0 * r0 + r1 * r1 + r2 * r2 + r3 * r3)
        terms[view, 0] += s * r0 * r0
        terms[view, 1] += s * r0 * r1
        terms[view, 2] += s * r0 * r2
        terms[view, 3] += s * r0 * r3
        terms[view, 4] += s * r1 * r1
        terms[view, 5] += s * r1 * r2
        terms[view, 6] += s * r1 * r3
        terms[view, 7] += s * r2 * r2
        terms[view, 8] += s * r2 * r3
        terms[view, 9] += s * r3 * r3


@numba.njit(cache=True, nogil=True, inline="always")
def _solve_normal(M: np.ndarray, enough: bool, X: np.ndarray) -> None:
    """M (10,) unique entries of A^T A -> X (3,) minimising |A [X; 1]| (3x3 normal equations by the
    adjugate); NaN when not enough views or the system is singular."""
    a, b, c, m0, d, e, m1, f, m2 = M[0], M[1], M[2], M[3], M[4], M[5], M[6], M[7], M[8]
    adj00, adj01, adj02 = d * f - e * e, c * e - b * f, b * e - c * d
    adj11, adj12, adj22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * adj00 + b * adj01 + c * adj02
    if not enough or not abs(det) > 0:
        X[0] = X[1] = X[2] = np.nan
        return
    inv = -1.0 / det
    X[0] = (adj00 * m0 + adj01 * m1 + adj02 * m2) * inv
    X[1] = (adj01 * m0 + adj11 * m1 + adj12 * m2) * inv
    X[2] = (adj02 * m0 + adj12 * m1 + adj22 * m2) * inv


@numba.njit(cache=True, nogil=True, inline="always")
def _projection_error(P: np.ndarray, view: int, X: np.ndarray, u: float, v: float) -> float:
    """P (V, 3, 4), X (3,) m, undistorted u, v px -> px distance of X's projection in view; inf behind
    the camera or for non-finite X."""
    x = P[view, 0, 0] * X[0] + P[view, 0, 1] * X[1] + P[view, 0, 2] * X[2] + P[view, 0, 3]
    y = P[view, 1, 0] * X[0] + P[view, 1, 1] * X[1] + P[view, 1, 2] * X[2] + P[view, 1, 3]
    z = P[view, 2, 0] * X[0] + P[view, 2, 1] * X[1] + P[view, 2, 2] * X[2] + P[view, 2, 3]
    if not z > 1e-9:
        return np.inf
    inv_z = 1.0 / z
    du = x * inv_z - u
    dv = y * inv_z - v
    err = np.sqrt(du * du + dv * dv)
    return err if err == err else np.inf  # NaN only for an overflowed X


@numba.njit(cache=True, nogil=True, inline="always")
def _solve_and_score(P, terms, skip, weighted, inliers, n, u, v, M, X, e) -> float:
    """Solve point n from the views' terms (V, 10) leaving out view `skip` (-1: none), with M (10,)
    as scratch -> X (3,), e (V,) px errors in the inlier views used (-inf in the others); returns
    the worst of them."""
    V = terms.shape[0]
    for i in range(10):
        M[i] = 0.0
    used = 0
    for view in range(V):
        if view != skip and weighted[view]:
            used += 1
            for i in range(10):
                M[i] += terms[view, i]
    _solve_normal(M, used >= 2, X)
    worst = -np.inf
    for view in range(V):
        if view != skip and inliers[view, n]:
            e[view] = _projection_error(P, view, X, u[view, n], v[view, n])
            if e[view] > worst:
                worst = e[view]
        else:
            e[view] = -np.inf
    return worst


@numba.njit(cache=True, nogil=True)
def _triangulate_points(P, kp, uv, min_confidence, min_views, outlier_px, points, confidence, inliers, errors, count, reprojection):
    """P (V, 3, 4); kp (V, N, 3) [x, y, conf] raw px; uv (V, N, >= 2) the same pixels undistorted
    -> points (N, 3) m (NaN where unsolved), confidence (N,), inliers (V, N), errors (V, N)
    undistorted px of the last solve (-inf in views not used), count (N,) inlier views,
    reprojection (N,) mean inlier error in undistorted px (NaN where unsolved). See triangulate().

    While the worst inlier error exceeds outlier_px and more than min_views inliers remain, the
    inlier whose removal leaves the smallest worst residual is dropped (leave-one-out rather than
    "drop the worst residual": a gross outlier drags the joint fit towards itself, so the largest
    residual can sit on a good view); at most V - min_views passes.
    """
    V, N = kp.shape[0], kp.shape[1]
    u = np.zeros((V, N))  # undistorted px where weighted, else 0: unused observations stay finite
    v = np.zeros((V, N))
    terms = np.zeros((V, 10))
    weighted = np.zeros(V, dtype=np.bool_)
    M = np.empty(10)
    X = np.empty(3)
    e = np.empty(V)
    Xc = np.empty(3)
    ec = np.empty(V)
    for n in range(N):
        cnt = 0
        for view in range(V):
            c = kp[view, n, 2]
            inl = c > min_confidence and np.isfinite(kp[view, n, 0]) and np.isfinite(kp[view, n, 1])  # False for NaN conf
            inliers[view, n] = inl
            cnt += inl
            weighted[view] = inl and c > 0 and np.isfinite(uv[view, n, 0]) and np.isfinite(uv[view, n, 1])
            if weighted[view]:
                u[view, n] = uv[view, n, 0]
                v[view, n] = uv[view, n, 1]
                _view_terms(P, view, u[view, n], v[view, n], c, terms)
        if cnt < min_views:
            X[0] = X[1] = X[2] = np.nan
            for view in range(V):
                e[view] = -np.inf
        else:
            worst = _solve_and_score(P, terms, -1, weighted, inliers, n, u, v, M, X, e)
            for _ in range(V - min_views):
                if not (worst > outlier_px and cnt > min_views):
                    break
                # first strict minimum of the candidates' scores (non-inliers score inf), like argmin
                best, best_score = -1, np.inf
                for cand in range(V):
                    score = _solve_and_score(P, terms, cand, weighted, inliers, n, u, v, M, Xc, ec)
                    if not inliers[cand, n]:
                        score = np.inf
                    if best < 0 or score < best_score:
                        best, best_score = cand, score
                        for i in range(3):
                            X[i] = Xc[i]
                        for view in range(V):
                            e[view] = ec[view]
                inliers[best, n] = False
                weighted[best] = False
                cnt -= 1
                worst = -np.inf
                for view in range(V):
                    if e[view] > worst:
                        worst = e[view]
        count[n] = cnt
        ok = cnt >= min_views and np.isfinite(X[0]) and np.isfinite(X[1]) and np.isfinite(X[2])
        conf_sum, err_sum = 0.0, 0.0
        for view in range(V):
            errors[view, n] = e[view]
            if not ok:
                inliers[view, n] = False
            elif inliers[view, n]:
                conf_sum += kp[view, n, 2]
                err_sum += e[view]
        for i in range(3):
            points[n, i] = X[i] if ok else np.nan
        confidence[n] = conf_sum / max(cnt, 1) if ok else 0.0
        reprojection[n] = err_sum / max(cnt, 1) if ok else np.nan


def triangulate_dlt(P: np.ndarray, uv: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """P (V, 3, 4), undistorted pixels uv (V, N, 2), weights (V, N) >= 0 -> (N, 3) world points.

    Each view contributes the two rows u P3 - P1, v P3 - P2, normalised to unit length (so
    pixel scale does not skew the fit) and then scaled by its weight; X minimises |A [X; 1]|
    through the 3x3 normal equations. Points with fewer than two weighted views are NaN.
    """
    uv = np.asarray(uv, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    V, N = w.shape
    kp = np.empty((V, N, 3))
    kp[..., :2] = uv
    kp[..., 2] = np.where(np.isnan(w), 0.0, w)
    # min_confidence 0, min_views 2 and no outlier gate: one plain solve per point with its weighted views
    points = np.empty((N, 3))
    _triangulate_points(np.ascontiguousarray(P, dtype=np.float64), kp, kp, 0.0, 2, np.inf, points, np.empty(N),
                        np.empty((V, N), dtype=np.bool_), np.empty((V, N)), np.empty(N, dtype=np.int64), np.empty(N))
    return points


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
    kp = np.ascontiguousarray(keypoints2d, dtype=np.float64)
    if kp.ndim != 3 or kp.shape[0] != len(rig) or kp.shape[2] != 3:
        raise ValueError(f"triangulate: keypoints2d must be (V={len(rig)}, N, 3), got {kp.shape}")
    V, N, _ = kp.shape
    distorted = rig._stacked.distorted.any()
    uv = kp
    if distorted:
        # only observations in use are undistorted: placeholders (e.g. zeros for an unseen view, an
        # image corner) can keep Newton's method iterating to its limit for every point
        used = (kp[..., 2] > min_confidence) & np.isfinite(kp[..., :2]).all(-1)
        uv = np.ascontiguousarray(rig.undistort_points(np.where(used[..., None], kp[..., :2], np.nan)))
    points, confidence, reproj = np.empty((N, 3)), np.empty(N), np.empty(N)
    inliers, errors, count = np.empty((V, N), dtype=np.bool_), np.empty((V, N)), np.empty(N, dtype=np.int64)
    _triangulate_points(rig._stacked.P, kp, uv, float(min_confidence), int(min_views), float(outlier_px),
                        points, confidence, inliers, errors, count, reproj)
    if distorted:  # the kernel measured undistorted pixels; reprojection_px is in raw ones
        err = reprojection_error(rig, points, np.concatenate([kp[..., :2], inliers[..., None]], axis=-1))
        with np.errstate(invalid="ignore"):
            reproj = np.where(inliers, np.where(np.isnan(err), np.inf, err), 0.0).sum(0) / np.maximum(count, 1)
        reproj = np.where(np.isnan(points[:, 0]), np.nan, reproj)
    return Triangulation(points=points, confidence=confidence, inliers=inliers, reprojection_px=reproj)


def reprojection_error(rig: Rig, X: np.ndarray, keypoints2d: np.ndarray) -> np.ndarray:
    """World points X (N, 3), keypoints2d (V, N, 3) [x, y, conf] distorted px -> (V, N) px error.

    NaN where the point is missing, the view does not observe it (conf <= 0) or it lies behind the camera.
    """
    kp = np.asarray(keypoints2d, dtype=np.float64)
    uv = rig.project(np.asarray(X, dtype=np.float64))  # (V, N, 2)
    err = np.linalg.norm(uv - kp[..., :2], axis=-1)
    return np.where(kp[..., 2] > 0, err, np.nan)
