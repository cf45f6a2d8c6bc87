"""Confidence-weighted multi-view DLT triangulation with per-view outlier rejection.

Vectorised over points: every point's normal matrix comes from one small matrix product per view
and is solved in closed form; no Python loop over points or joints.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import NamedTuple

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


# unique entries (i <= j) of a symmetric 4x4 normal matrix, row-major: 00 01 02 03 11 12 13 22 23 33
_UPPER = np.triu_indices(4)


class _DltConstants(NamedTuple):
    """Per-view constants of _normal_terms: principal point centre (V, 2, 1), basis (V, 10, 5) and
    the squared-norm pieces n33 (V, 1, 1), n3k, nkk (V, 2, 1) of the centred rows."""

    centre: np.ndarray
    basis: np.ndarray
    n33: np.ndarray
    n3k: np.ndarray
    nkk: np.ndarray


def _dlt_constants(P: np.ndarray) -> _DltConstants:
    """P (V, 3, 4) -> _DltConstants, centring rows on c_k = P_k . P3 / |P3|^2 over the 3x3 part
    (the principal point when P = K [R | t]), so that r_k = (u_k - c_k) P3 - (P_k - c_k P3) exactly."""
    p3 = P[:, 2]  # (V, 4)
    centre = np.einsum("vki,vi->vk", P[:, :2, :3], p3[:, :3]) / np.einsum("vi,vi->v", p3[:, :3], p3[:, :3])[:, None]
    pk = P[:, :2] - centre[..., None] * p3[:, None]  # (V, 2, 4)
    i, j = _UPPER
    basis = np.stack([
        p3[:, i] * p3[:, j],
        p3[:, i] * pk[:, 0, j] + pk[:, 0, i] * p3[:, j],
        p3[:, i] * pk[:, 1, j] + pk[:, 1, i] * p3[:, j],
        pk[:, 0, i] * pk[:, 0, j],
        pk[:, 1, i] * pk[:, 1, j],
    ], axis=-1)  # (V, 10, 5)
    return _DltConstants(centre=centre[..., None], basis=basis, n33=np.sum(p3 * p3, axis=-1)[:, None, None],
                         n3k=np.sum(p3[:, None] * pk, axis=-1)[..., None], nkk=np.sum(pk * pk, axis=-1)[..., None])


# per rig (a frozen value, hashed by identity), so a tracker's per-frame calls do not recompute them
_RIG_CONSTANTS: weakref.WeakKeyDictionary[Rig, _DltConstants] = weakref.WeakKeyDictionary()


def _rig_dlt_constants(rig: Rig) -> _DltConstants:
    c = _RIG_CONSTANTS.get(rig)
    if c is None:
        c = _RIG_CONSTANTS[rig] = _dlt_constants(rig._stacked.P)
    return c


def _normal_terms(c: _DltConstants, uv: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """constants of P (V, 3, 4), undistorted uv (V, N, 2), weights (V, N) -> (V, 10, N) each view's share of A^T A.

    Each view contributes the two rows r_k = u_k P3 - P_k, normalised to unit length and scaled by
    its weight. Their outer products are expanded per view, s_k^2 (a_k^2 P3 P3^T - a_k (P3 P_k^T +
    P_k P3^T) + P_k P_k^T), so all points' normal matrices come from one small matrix product
    with per-view constants instead of materialising (N, 2V, 4) rows. Pixels are centred on the
    principal point (a_k = u_k - c_k) so the expansion does not cancel. Non-finite pixels and
    weights <= 0 contribute nothing.
    """
    finite = np.isfinite(uv).all(-1)
    w = np.where(finite & (weights > 0), weights, 0.0)
    a = np.where(finite[..., None], uv, 0.0).transpose(0, 2, 1) - c.centre  # (V, 2, N)
    s2 = w[:, None] ** 2 / (a * a * c.n33 - 2 * a * c.n3k + c.nkk)  # squared row scale
    s2a = s2 * a
    coef = np.concatenate([np.sum(s2a * a, axis=1, keepdims=True), -s2a, s2], axis=1)  # (V, 5, N)
    return np.matmul(c.basis, coef)


def _solve_normal(M: np.ndarray, enough: np.ndarray) -> np.ndarray:
    """M (10, ...) unique entries of A^T A, enough (...) bool -> (..., 3) X minimising |A [X; 1]|.

    Solves the 3x3 normal equations by the adjugate, written out (no per-point LAPACK calls);
    NaN where not enough views or the system is singular.
    """
    a, b, c, m0, d, e, m1, f, m2 = M[:9]
    adj00, adj01, adj02 = d * f - e * e, c * e - b * f, b * e - c * d
    adj11, adj12, adj22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * adj00 + b * adj01 + c * adj02
    singular = ~(np.abs(det) > 0)
    # where= rather than np.errstate: the context manager costs more than the solve at these sizes
    inv = np.divide(-1.0, det, out=np.zeros_like(det), where=~singular)
    X = np.stack([
        (adj00 * m0 + adj01 * m1 + adj02 * m2) * inv,
        (adj01 * m0 + adj11 * m1 + adj12 * m2) * inv,
        (adj02 * m0 + adj12 * m1 + adj22 * m2) * inv,
    ], axis=-1)
    X[~enough | singular] = np.nan
    return X


def triangulate_dlt(P: np.ndarray, uv: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """P (V, 3, 4), undistorted pixels uv (V, N, 2), weights (V, N) >= 0 -> (N, 3) world points.

    Each view contributes the two rows u P3 - P1, v P3 - P2, normalised to unit length (so
    pixel scale does not skew the fit) and then scaled by its weight; X minimises |A [X; 1]|
    through the 3x3 normal equations. Points with fewer than two weighted views are NaN.
    """
    P = np.asarray(P, dtype=np.float64)
    uv = np.asarray(uv, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    used = (w > 0) & np.isfinite(uv).all(-1)
    return _solve_normal(_normal_terms(_dlt_constants(P), uv, w).sum(0), used.sum(0) >= 2)


def reprojection_error(rig: Rig, X: np.ndarray, keypoints2d: np.ndarray) -> np.ndarray:
    """World points X (N, 3), keypoints2d (V, N, 3) [x, y, conf] distorted px -> (V, N) px error.

    NaN where the point is missing, the view does not observe it (conf <= 0) or it lies behind the camera.
    """
    kp = np.asarray(keypoints2d, dtype=np.float64)
    uv = rig.project(np.asarray(X, dtype=np.float64))  # (V, N, 2)
    err = np.linalg.norm(uv - kp[..., :2], axis=-1)
    return np.where(kp[..., 2] > 0, err, np.nan)


def _view_to_drop(
    P: np.ndarray, u: np.ndarray, v: np.ndarray, inliers: np.ndarray, loo: np.ndarray, enough: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per point the inlier view whose removal leaves the smallest worst residual -> (view (n,),
    the points re-solved without it (n, 3), their errors (V, n) px, -inf in views not used).

    undistorted u, v (V, n), inliers (V, n), loo (10, V, n) normal terms without each candidate view,
    enough (V, n) whether each candidate keeps two weighted views. Leave-one-out rather than
    "drop the worst residual": a gross outlier drags the joint fit towards itself, so the largest
    residual can sit on a good view. All V candidates of all n points are solved at once.
    """
    V, n = inliers.shape
    X = _solve_normal(loo, enough)  # (candidate, n, 3)
    keep = inliers[None] & ~np.eye(V, dtype=bool)[:, :, None]  # (candidate, V, n)
    # every candidate's points in every view in one product: columns candidate-major
    e = _projection_error(P, X.reshape(V * n, 3), np.tile(u, V), np.tile(v, V)).reshape(V, V, n).transpose(1, 0, 2)
    e = np.where(keep, np.where(np.isnan(e), np.inf, e), -np.inf)  # (candidate, V, n)
    score = np.where(inliers, e.max(axis=1), np.inf)  # (candidate, n) worst remaining residual
    view = np.argmin(score, axis=0)
    cols = np.arange(n)
    return view, X[view, cols], e[view, :, cols].T


def _coefficients(c: _DltConstants, u: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
    """constants, undistorted u, v (V, N) px (0 where unused), weights w (V, N) (0 where unused)
    -> (V, 5, N) per-view coefficients of the basis: each view's share of A^T A is basis[v] @ coef[v].

    The same expansion as _normal_terms, on contiguous per-coordinate rows (the (V, N, 2) layout
    makes every elementwise op strided, which costs more than the arithmetic at these sizes).
    """
    au = u - c.centre[:, 0]
    av = v - c.centre[:, 1]
    w2 = w * w
    s2u = w2 / (au * au * c.n33[:, 0] - 2 * au * c.n3k[:, 0] + c.nkk[:, 0])
    s2v = w2 / (av * av * c.n33[:, 0] - 2 * av * c.n3k[:, 1] + c.nkk[:, 1])
    coef = np.empty((u.shape[0], 5, u.shape[1]))
    su, sv = s2u * au, s2v * av
    coef[:, 0] = su * au + sv * av
    np.negative(su, out=coef[:, 1])
    np.negative(sv, out=coef[:, 2])
    coef[:, 3] = s2u
    coef[:, 4] = s2v
    return coef


def _projection_error(P: np.ndarray, X: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """P (V, 3, 4), X (N, 3), undistorted u, v (V, N) -> (V, N) px; inf behind a camera or for NaN X.

    One small product per view ((3, 3) @ (3, N)): a single (3V, 3) @ (3, N) GEMM is no faster and,
    past OpenBLAS's size threshold, wakes its worker threads, whose spinning then slows everything
    else on a 2-core machine.
    """
    x = np.matmul(P[:, :, :3], X.T) + P[:, :, 3:]  # (V, 3, N)
    z = x[:, 2]
    front = z > 1e-9  # False for NaN X
    inv_z = np.divide(1.0, z, out=np.zeros_like(z), where=front)
    du = x[:, 0] * inv_z - u
    dv = x[:, 1] * inv_z - v
    e = np.sqrt(du * du + dv * dv)
    e[~front] = np.inf
    return e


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
    u, v = kp[..., 0], kp[..., 1]
    inliers = (kp[..., 2] > min_confidence) & np.isfinite(u) & np.isfinite(v)  # False for NaN confidence
    conf = np.where(inliers, kp[..., 2], 0.0)
    if rig._stacked.distorted.any():
        # only observations in use are undistorted: placeholders (e.g. zeros for an unseen view, an
        # image corner) can keep Newton's method iterating to its limit for every point
        uv = rig.undistort_points(np.where(inliers[..., None], kp[..., :2], np.nan))
        u, v = uv[..., 0], uv[..., 1]
        weighted = inliers & (conf > 0) & np.isfinite(u) & np.isfinite(v)
    else:
        weighted = inliers & (conf > 0)
    u = np.where(weighted, u, 0.0)  # unused observations contribute nothing (weight 0) and stay finite
    v = np.where(weighted, v, 0.0)
    P = rig._stacked.P
    consts = _rig_dlt_constants(rig)
    coef = _coefficients(consts, u, v, np.where(weighted, conf, 0.0))  # (V, 5, N)
    count = inliers.sum(0)

    points = np.full((N, 3), np.nan)
    errors = np.full((V, N), -np.inf)  # undistorted px of each point's last solve, -inf in views not used
    active = np.flatnonzero(count >= min_views)
    if active.size:
        # per-view products summed (not one (10, 5V) @ (5V, N) GEMM: see _projection_error on threads)
        sub = active.size < N
        c_act = coef[:, :, active] if sub else coef
        X = _solve_normal(np.matmul(consts.basis, c_act).sum(0), weighted[:, active].sum(0) >= 2 if sub else weighted.sum(0) >= 2)
        uu, vv, inl = (u[:, active], v[:, active], inliers[:, active]) if sub else (u, v, inliers)
        e = np.where(inl, _projection_error(P, X, uu, vv), -np.inf)
        points[active] = X
        errors[:, active] = e
        # the outlier passes run only on the points whose worst view is off (most points are clean)
        drop = (e.max(axis=0) > outlier_px) & (count[active] > min_views)
        if drop.any():
            active = active[drop]
            uu, vv = u[:, active], v[:, active]
            terms = np.matmul(consts.basis, coef[:, :, active])  # (V, 10, n) per-view shares
            not_self = 1.0 - np.eye(V)
            for _ in range(V - min_views):
                w_act = weighted[:, active]
                loo = np.matmul(not_self, terms.transpose(1, 0, 2))  # (10, candidate, n): the other views' sum
                view, X, e = _view_to_drop(P, uu, vv, inliers[:, active], loo, w_act.sum(0) - w_act >= 2)
                inliers[view, active] = False
                weighted[view, active] = False
                cols = np.arange(active.size)
                terms[view, :, cols] = 0.0
                count[active] -= 1
                points[active] = X
                errors[:, active] = e
                drop = (e.max(axis=0) > outlier_px) & (count[active] > min_views)
                if not drop.any():
                    break
                active, uu, vv, terms = active[drop], uu[:, drop], vv[:, drop], terms[:, :, drop]

    ok = (count >= min_views) & np.isfinite(points).all(1)
    points[~ok] = np.nan
    inliers &= ok
    if rig._stacked.distorted.any():
        err = reprojection_error(rig, points, np.concatenate([kp[..., :2], inliers[..., None]], axis=-1))
    else:  # raw pixels are the undistorted ones: the last solve's errors are the reprojection errors
        err = errors
    with np.errstate(invalid="ignore"):
        confidence = np.where(ok, (conf * inliers).sum(0) / np.maximum(count, 1), 0.0)
        reproj = np.where(inliers, np.where(np.isnan(err), np.inf, err), 0.0).sum(0) / np.maximum(count, 1)
    reproj = np.where(ok, reproj, np.nan)
    return Triangulation(points=points, confidence=confidence, inliers=inliers, reprojection_px=reproj)
