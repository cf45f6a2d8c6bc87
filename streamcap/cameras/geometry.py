"""Two-view geometry between calibrated cameras: fundamental matrix, epipolar and ray distances.

All functions are pure, vectorised numpy and broadcast over leading dimensions, so association can
score every joint pair of every person pair of a view pair in one call. Pixels are the cameras'
raw (distorted) pixels unless a function says otherwise.
"""

from __future__ import annotations

import numpy as np

from streamcap.cameras.camera import Camera


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def fundamental_matrix(cam_a: Camera, cam_b: Camera) -> np.ndarray:
    """(3, 3) F with x_b^T F x_a = 0 for undistorted homogeneous pixels x_a of cam_a, x_b of cam_b."""
    R = cam_b.R @ cam_a.R.T
    t = cam_b.t - R @ cam_a.t
    E = _skew(t) @ R
    F = np.linalg.inv(cam_b.K).T @ E @ np.linalg.inv(cam_a.K)
    return F / np.linalg.norm(F)


def epipolar_distance_undistorted(F: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray) -> np.ndarray:
    """F (..., 3, 3), undistorted pixels uv_a (..., 2), uv_b (..., 2) -> (...) symmetric epipolar distance, px.

    The mean of the distance of uv_b to the epipolar line F x_a and of uv_a to the line F^T x_b.
    F's leading dims broadcast with the points' (e.g. F (pairs, 1, 1, 1, 3, 3) against
    uv (pairs, people_a, people_b, joints, 2) scores all view pairs in one call).
    """
    # every coefficient written out on its own (..., joints) array: numpy broadcasts those at full
    # speed, while a trailing axis of 3 makes its inner loops 3 long
    f = np.moveaxis(np.asarray(F, dtype=np.float64).reshape(np.shape(F)[:-2] + (9,)), -1, 0)
    ua, va = np.moveaxis(np.asarray(uv_a, dtype=np.float64), -1, 0)
    ub, vb = np.moveaxis(np.asarray(uv_b, dtype=np.float64), -1, 0)
    la0, la1, la2 = ua * f[0] + va * f[1] + f[2], ua * f[3] + va * f[4] + f[5], ua * f[6] + va * f[7] + f[8]  # in b: F x_a
    lb0, lb1 = ub * f[0] + vb * f[3] + f[6], ub * f[1] + vb * f[4] + f[7]  # in a: F^T x_b
    algebraic = ub * la0 + vb * la1 + la2
    return 0.5 * np.abs(algebraic) * (1.0 / np.sqrt(la0 * la0 + la1 * la1) + 1.0 / np.sqrt(lb0 * lb0 + lb1 * lb1))


def epipolar_distance(cam_a: Camera, uv_a: np.ndarray, cam_b: Camera, uv_b: np.ndarray) -> np.ndarray:
    """Distorted pixels uv_a (..., 2) in cam_a, uv_b (..., 2) in cam_b -> (...) symmetric epipolar distance, px.

    Undistorts first. For repeated calls on one view pair, undistort once and call
    epipolar_distance_undistorted(fundamental_matrix(cam_a, cam_b), ...) instead.
    """
    return epipolar_distance_undistorted(
        fundamental_matrix(cam_a, cam_b), cam_a.undistort_points(uv_a), cam_b.undistort_points(uv_b)
    )


def line_distance(o_a: np.ndarray, d_a: np.ndarray, o_b: np.ndarray, d_b: np.ndarray) -> np.ndarray:
    """Origins o (..., 3), unit directions d (..., 3) of two lines -> (...) closest distance between them.

    Precompute rays once per view (Rig.rays) and call this per view pair in hot loops.
    """
    # contiguous components, so the broadcasts over all pairs have long inner loops
    oax, oay, oaz = _components(o_a)
    obx, oby, obz = _components(o_b)
    ax, ay, az = _components(d_a)
    bx, by, bz = _components(d_b)
    wx, wy, wz = obx - oax, oby - oay, obz - oaz
    nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx  # d_a x d_b
    n_norm = np.sqrt(nx * nx + ny * ny + nz * nz)
    parallel = ~(n_norm > 1e-12)
    with np.errstate(divide="ignore", invalid="ignore"):
        dist = np.abs(wx * nx + wy * ny + wz * nz) / n_norm
    if parallel.any():  # rare: then the distance is |w x d_a|
        px, py, pz = wy * az - wz * ay, wz * ax - wx * az, wx * ay - wy * ax
        dist = np.where(parallel, np.sqrt(px * px + py * py + pz * pz), dist)
    return dist


def _components(v: np.ndarray) -> list[np.ndarray]:
    v = np.asarray(v, dtype=np.float64)
    return [np.ascontiguousarray(v[..., k]) for k in range(3)]


def ray_distance(cam_a: Camera, uv_a: np.ndarray, cam_b: Camera, uv_b: np.ndarray) -> np.ndarray:
    """Distorted pixels uv_a (..., 2), uv_b (..., 2) -> (...) metres between the back-projected lines."""
    o_a, d_a = cam_a.rays(uv_a)
    o_b, d_b = cam_b.rays(uv_b)
    return line_distance(o_a, d_a, o_b, d_b)
