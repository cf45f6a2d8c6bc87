"""Camera undistortion/rays, two-view geometry and triangulation, checked against OpenCV and exact synthetic data."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from streamcap.cameras import Camera, Rig
from streamcap.cameras.geometry import (
    epipolar_distance,
    epipolar_distance_undistorted,
    fundamental_matrix,
    ray_distance,
)
from streamcap.cameras.triangulation import reprojection_error, triangulate, triangulate_dlt

TYPICAL_DIST = np.array([-0.28, 0.09, 0.0012, -0.0008, -0.012])


def look_at(center: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t of a camera at center looking at target, world z up."""
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ center


def make_rig(num_views: int = 5, dist: np.ndarray | None = None, seed: int = 3) -> Rig:
    rng = np.random.default_rng(seed)
    cams = []
    for i in range(num_views):
        a = 2 * np.pi * i / num_views + rng.uniform(-0.2, 0.2)
        center = np.array([4 * np.cos(a), 4 * np.sin(a), rng.uniform(1.5, 2.5)])
        R, t = look_at(center, np.array([0.0, 0.0, 1.0]))
        K = np.array([[rng.uniform(900, 1200), 0, 960 + rng.uniform(-20, 20)],
                      [0, rng.uniform(900, 1200), 540 + rng.uniform(-20, 20)], [0, 0, 1]])
        d = np.zeros(5) if dist is None else dist * rng.uniform(0.7, 1.3, 5)
        cams.append(Camera(f"cam{i}", K, d, R, t, (1920, 1080)))
    return Rig(tuple(cams))


def random_points(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform([-1, -1, 0], [1, 1, 2], size=(n, 3))


def test_project_matches_cv2(rng):
    cam = make_rig(1, TYPICAL_DIST)[0]
    X = random_points(rng, 200)
    ref, _ = cv2.projectPoints(X, cv2.Rodrigues(cam.R)[0], cam.t, cam.K, cam.dist)
    np.testing.assert_allclose(cam.project(X), ref[:, 0], atol=1e-9)


def test_undistort_points_matches_cv2_and_inverts_projection(rng):
    cam = make_rig(1, TYPICAL_DIST)[0]
    X = random_points(rng, 500)
    uv = cam.project(X)
    undist = cam.undistort_points(uv)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    ref = cv2.undistortPointsIter(uv[:, None], cam.K, cam.dist, None, cam.K, criteria)[:, 0]
    np.testing.assert_allclose(undist, ref, atol=1e-6)
    # exact: undistorted pixels are the pinhole projection of the same points
    Xc = cam.to_camera(X)
    pinhole = (Xc[:, :2] / Xc[:, 2:]) @ cam.K[:2, :2].T + cam.K[:2, 2]
    np.testing.assert_allclose(undist, pinhole, atol=1e-8)
    assert np.abs(undist - uv).max() > 1.0  # the distortion is not negligible


def test_rays_pass_through_points(rng):
    cam = make_rig(1, TYPICAL_DIST)[0]
    X = random_points(rng, 100)
    o, d = cam.rays(cam.project(X))
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(o, np.broadcast_to(cam.center, o.shape))
    off = X - o
    np.testing.assert_allclose(np.linalg.norm(np.cross(off, d), axis=-1), 0.0, atol=1e-9)
    assert np.all(np.sum(off * d, axis=-1) > 0)  # in front of the camera


def test_epipolar_distance_zero_for_correspondences_positive_otherwise(rng):
    rig = make_rig(3, TYPICAL_DIST)
    X = random_points(rng, 300)
    a, b = rig[0], rig[2]
    uv_a, uv_b = a.project(X), b.project(X)
    np.testing.assert_allclose(epipolar_distance(a, uv_a, b, uv_b), 0.0, atol=1e-7)
    wrong = epipolar_distance(a, uv_a, b, uv_b[::-1])
    assert np.median(wrong) > 5.0
    F = fundamental_matrix(a, b)
    ua, ub = a.undistort_points(uv_a), b.undistort_points(uv_b)
    xa = np.c_[ua, np.ones(len(ua))]
    xb = np.c_[ub, np.ones(len(ub))]
    np.testing.assert_allclose(np.einsum("ni,ij,nj->n", xb, F, xa), 0.0, atol=1e-9)
    # broadcasting over a (people_a, 1, J) x (1, people_b, J) grid gives the same as pairwise calls
    grid = epipolar_distance_undistorted(F, ua.reshape(10, 1, 30, 2), ub.reshape(1, 10, 30, 2))
    assert grid.shape == (10, 10, 30)
    np.testing.assert_allclose(grid[3, 7], epipolar_distance_undistorted(F, ua[90:120], ub[210:240]))
    # symmetric: swapping the views gives the same distance
    np.testing.assert_allclose(epipolar_distance(b, uv_b[::-1], a, uv_a), wrong, rtol=1e-9)


def test_epipolar_distance_is_point_to_line_pixels():
    rig = make_rig(2)
    a, b = rig[0], rig[1]
    X = np.array([0.1, 0.2, 1.0])
    uv_a, uv_b = a.project(X), b.project(X)
    F = fundamental_matrix(a, b)
    line = F @ np.r_[uv_a, 1]
    normal = line[:2] / np.linalg.norm(line[:2])
    shifted = uv_b + 3.0 * normal  # 3 px off the epipolar line in b
    d = epipolar_distance(a, uv_a, b, shifted)
    d_in_b = 3.0
    d_in_a = abs(np.r_[shifted, 1] @ F @ np.r_[uv_a, 1]) / np.linalg.norm((F.T @ np.r_[shifted, 1])[:2])
    np.testing.assert_allclose(d, 0.5 * (d_in_b + d_in_a), rtol=1e-9)


def test_ray_distance(rng):
    rig = make_rig(2, TYPICAL_DIST)
    a, b = rig[0], rig[1]
    X = random_points(rng, 50)
    np.testing.assert_allclose(ray_distance(a, a.project(X), b, b.project(X)), 0.0, atol=1e-9)
    # displaced points: compare with the closest-approach distance solved by least squares
    Y = X + rng.normal(scale=0.1, size=X.shape)
    got = ray_distance(a, a.project(X), b, b.project(Y))
    o_a, d_a = a.rays(a.project(X))
    o_b, d_b = b.rays(b.project(Y))
    for i in range(len(X)):
        st, *_ = np.linalg.lstsq(np.stack([d_a[i], -d_b[i]], axis=1), o_b[i] - o_a[i], rcond=None)
        expected = np.linalg.norm(o_a[i] + st[0] * d_a[i] - o_b[i] - st[1] * d_b[i])
        np.testing.assert_allclose(got[i], expected, rtol=1e-7, atol=1e-12)
    assert np.median(got) > 0.01


@pytest.mark.parametrize("dist", [None, TYPICAL_DIST])
def test_triangulate_exact_projections(rng, dist):
    rig = make_rig(5, dist)
    X = random_points(rng, 400)
    uv = rig.project(X)
    kp = np.concatenate([uv, rng.uniform(0.3, 1.0, uv.shape[:2] + (1,))], axis=-1)
    tri = triangulate(rig, kp)
    np.testing.assert_allclose(tri.points, X, atol=1e-6)
    assert tri.inliers.all()
    assert np.nanmax(tri.reprojection_px) < 1e-6
    np.testing.assert_allclose(tri.confidence, kp[..., 2].mean(0))


def test_triangulate_dlt_weights_and_minimum():
    rig = make_rig(3)
    X = np.array([[0.2, -0.1, 1.2], [0.0, 0.3, 0.8]])
    uv = rig.project(X)
    w = np.ones((3, 2))
    w[1:, 1] = 0.0  # point 1 seen by one view only
    out = triangulate_dlt(rig.projection_matrices, uv, w)
    np.testing.assert_allclose(out[0], X[0], atol=1e-9)
    assert np.isnan(out[1]).all()


def test_triangulate_rejects_one_corrupted_view(rng):
    rig = make_rig(5, TYPICAL_DIST)
    X = random_points(rng, 60)
    uv = rig.project(X)
    kp = np.concatenate([uv, np.ones(uv.shape[:2] + (1,))], axis=-1)
    bad_view = rng.integers(0, 5, size=60)
    kp[bad_view, np.arange(60), :2] += rng.choice([-1, 1], size=(60, 2)) * rng.uniform(60, 200, (60, 2))
    naive = triangulate(rig, kp, outlier_px=np.inf)
    assert np.median(np.linalg.norm(naive.points - X, axis=1)) > 0.01
    tri = triangulate(rig, kp, outlier_px=10.0)
    np.testing.assert_allclose(tri.points, X, atol=1e-6)
    expected = np.ones((5, 60), bool)
    expected[bad_view, np.arange(60)] = False
    np.testing.assert_array_equal(tri.inliers, expected)


def test_triangulate_missing_views_give_nan(rng):
    rig = make_rig(4)
    X = random_points(rng, 6)
    uv = rig.project(X)
    kp = np.concatenate([uv, np.ones(uv.shape[:2] + (1,))], axis=-1)
    kp[1:, 0, 2] = 0.0  # point 0: one view
    kp[:, 1, 2] = 0.0  # point 1: no views
    kp[2:, 2, 2] = 0.2  # point 2: two confident views at min_confidence=0.5
    kp[0, 3, :2] = np.nan  # point 3: NaN pixel in view 0 is ignored
    tri = triangulate(rig, kp, min_views=2, min_confidence=0.5)
    assert np.isnan(tri.points[[0, 1]]).all() and np.isnan(tri.reprojection_px[[0, 1]]).all()
    np.testing.assert_array_equal(tri.confidence[[0, 1]], 0.0)
    assert not tri.inliers[:, [0, 1]].any()
    np.testing.assert_allclose(tri.points[2:], X[2:], atol=1e-6)
    np.testing.assert_array_equal(tri.inliers[:, 2], [True, True, False, False])
    assert not tri.inliers[0, 3]
    tri3 = triangulate(rig, kp, min_views=3, min_confidence=0.5)
    assert np.isnan(tri3.points[2]).all() and np.isfinite(tri3.points[3]).all()


def test_reprojection_error(rng):
    rig = make_rig(3, TYPICAL_DIST)
    X = random_points(rng, 10)
    uv = rig.project(X)
    kp = np.concatenate([uv, np.ones(uv.shape[:2] + (1,))], axis=-1)
    kp[1, :, 0] += 4.0
    kp[2, :, 1] -= 3.0
    kp[0, 5, 2] = 0.0
    err = reprojection_error(rig, X, kp)
    assert err.shape == (3, 10)
    np.testing.assert_allclose(err[1], 4.0, atol=1e-9)
    np.testing.assert_allclose(err[2], 3.0, atol=1e-9)
    assert np.isnan(err[0, 5]) and np.nanmax(err[0]) < 1e-9


def test_rig_batched_methods_equal_per_camera(rng):
    rig = make_rig(4, TYPICAL_DIST)
    skewed = rig[1]
    K = skewed.K.copy()
    K[0, 1] = 2.5
    rig = Rig((rig[0], Camera("skewed", K, skewed.dist, skewed.R, skewed.t, skewed.size), rig[2], rig[3]))
    X = random_points(rng, 60).reshape(3, 20, 3)
    X[0, 0] = rig[2].center - 0.5 * rig[2].R[2]  # behind camera 2
    uv = rig.project(X)
    assert uv.shape == (4, 3, 20, 2)
    for v, cam in enumerate(rig):
        np.testing.assert_allclose(uv[v], cam.project(X), atol=1e-9, equal_nan=True)
        if cam.K[0, 1] == 0:  # cv2.projectPoints ignores skew
            ref, _ = cv2.projectPoints(X[1], cv2.Rodrigues(cam.R)[0], cam.t, cam.K, cam.dist)
            np.testing.assert_allclose(uv[v, 1], ref[:, 0], atol=1e-8)
    assert np.isnan(uv[2, 0, 0]).all() and np.isfinite(uv[[0, 1, 3], 0, 0]).all()
    uv = uv[:, 1:]
    und = rig.undistort_points(uv)
    o, d = rig.rays(uv)
    for v, cam in enumerate(rig):
        np.testing.assert_allclose(und[v], cam.undistort_points(uv[v]), atol=1e-9)
        o_v, d_v = cam.rays(uv[v])
        np.testing.assert_allclose(o[v], o_v, atol=1e-12)
        np.testing.assert_allclose(d[v], d_v, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(np.cross(X[None, 1:] - o, d), axis=-1), 0.0, atol=1e-9)
