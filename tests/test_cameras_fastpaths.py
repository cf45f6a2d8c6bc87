"""The vectorised camera kernels against straightforward per-point / per-element references written here."""

from __future__ import annotations

import numpy as np
import pytest

from streamcap.cameras import Camera, Rig
from streamcap.cameras.geometry import epipolar_distance_undistorted, fundamental_matrix, line_distance
from streamcap.cameras.triangulation import triangulate, triangulate_dlt
from test_cameras_geometry import TYPICAL_DIST, make_rig, random_points


def with_skew(rig: Rig, view: int, skew: float) -> Rig:
    cams = list(rig)
    c = cams[view]
    K = c.K.copy()
    K[0, 1] = skew
    cams[view] = Camera(c.name, K, c.dist, c.R, c.t, c.size)
    return Rig(tuple(cams))


def dlt_rows(P: np.ndarray, uv: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(2 * used views, 4) rows u P3 - P1, v P3 - P2 of one point, unit length, times the view's weight."""
    rows = []
    for v in range(P.shape[0]):
        if w[v] > 0 and np.isfinite(uv[v]).all():
            for k in range(2):
                r = uv[v, k] * P[v, 2] - P[v, k]
                rows.append(w[v] * r / np.linalg.norm(r))
    return np.array(rows).reshape(-1, 4)


def reference_dlt(P: np.ndarray, uv: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Per point: least squares of A [X; 1] = 0 by np.linalg.lstsq; NaN with < 2 weighted views."""
    out = np.full((uv.shape[1], 3), np.nan)
    for n in range(uv.shape[1]):
        A = dlt_rows(P, uv[:, n], w[:, n])
        if len(A) >= 4:
            out[n] = np.linalg.lstsq(A[:, :3], -A[:, 3], rcond=None)[0]
    return out


def svd_dlt(P: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Per point: the classic homogeneous DLT, the last right singular vector of the unweighted rows."""
    out = []
    for n in range(uv.shape[1]):
        A = dlt_rows(P, uv[:, n], np.ones(P.shape[0]))
        X = np.linalg.svd(A)[2][-1]
        out.append(X[:3] / X[3])
    return np.array(out)


def pinhole_errors(P: np.ndarray, X: np.ndarray, uv: np.ndarray) -> np.ndarray:
    x = P[:, :, :3] @ X + P[:, :, 3]
    return np.linalg.norm(x[:, :2] / x[:, 2:] - uv, axis=-1) if np.all(x[:, 2] > 1e-9) else np.full(len(P), np.inf)


def reference_triangulate(rig: Rig, kp: np.ndarray, min_views: int, outlier_px: float, min_confidence: float):
    """triangulate() as its docstring states it, one point at a time."""
    V, N, _ = kp.shape
    P = rig.projection_matrices
    uv = rig.undistort_points(kp[..., :2])
    points, conf_out, inl_out, reproj = np.full((N, 3), np.nan), np.zeros(N), np.zeros((V, N), bool), np.full(N, np.nan)
    for n in range(N):
        conf = np.nan_to_num(kp[:, n, 2])
        inl = (conf > min_confidence) & np.isfinite(kp[:, n, :2]).all(-1)
        if inl.sum() < min_views:
            continue
        X = reference_dlt(P, uv[:, n:n + 1], np.where(inl, conf, 0.0)[:, None])[0]
        while np.max(np.where(inl, pinhole_errors(P, X, uv[:, n]), -np.inf)) > outlier_px and inl.sum() > min_views:
            best, best_score, best_X = None, np.inf, None
            for c in np.flatnonzero(inl):
                keep = inl.copy()
                keep[c] = False
                Xc = reference_dlt(P, uv[:, n:n + 1], np.where(keep, conf, 0.0)[:, None])[0]
                score = np.max(np.where(keep, np.nan_to_num(pinhole_errors(P, Xc, uv[:, n]), nan=np.inf), -np.inf))
                if score < best_score:
                    best, best_score, best_X = c, score, Xc
            if best is None:
                break
            inl[best] = False
            X = best_X
        if not np.isfinite(X).all():
            continue
        points[n], inl_out[:, n] = X, inl
        conf_out[n] = conf[inl].mean()
        reproj[n] = np.mean([np.linalg.norm(rig[v].project(X) - kp[v, n, :2]) for v in np.flatnonzero(inl)])
    return points, conf_out, inl_out, reproj


@pytest.mark.parametrize("dist", [None, TYPICAL_DIST])
def test_triangulate_dlt_matches_per_point_least_squares(rng, dist):
    rig = with_skew(make_rig(5, dist), 2, 3.0)
    X = random_points(rng, 80)
    uv = rig.project(X) + rng.normal(scale=3.0, size=(5, 80, 2))
    w = rng.uniform(0.1, 1.0, (5, 80))
    w[rng.random((5, 80)) < 0.3] = 0.0  # unobserved views
    w[:4, 0] = 0.0  # one view only: NaN
    uv[1, 5] = np.nan  # NaN pixel, ignored whatever its weight
    P = rig.projection_matrices
    got = triangulate_dlt(P, uv, w)
    expected = reference_dlt(P, uv, w)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(expected))
    assert np.isnan(got[0]).all() and np.isfinite(got[5]).all()
    np.testing.assert_allclose(got, expected, atol=1e-9)
    assert np.nanmedian(np.linalg.norm(got - X, axis=1)) > 1e-4  # the noise moved the points: not a trivial match


def test_triangulate_dlt_equals_svd_dlt_without_noise(rng):
    rig = make_rig(4)
    X = random_points(rng, 50)
    uv = rig.project(X)
    P = rig.projection_matrices
    got = triangulate_dlt(P, uv, np.ones((4, 50)))
    np.testing.assert_allclose(got, svd_dlt(P, uv), atol=1e-8)
    np.testing.assert_allclose(got, X, atol=1e-8)


@pytest.mark.parametrize("dist", [None, TYPICAL_DIST])
def test_triangulate_matches_per_point_reference_with_outliers(rng, dist):
    rig = make_rig(5, dist)
    N = 120
    X = random_points(rng, N)
    uv = rig.project(X)
    kp = np.concatenate([uv + rng.normal(scale=1.5, size=uv.shape), rng.uniform(0.2, 1.0, (5, N, 1))], axis=-1)
    for k in range(2):  # up to two gross outliers per point, so rejection takes several passes
        bad = rng.integers(0, 5, size=N)
        hit = rng.random(N) < 0.5
        kp[bad[hit], np.flatnonzero(hit), :2] += rng.choice([-1, 1], size=(hit.sum(), 2)) * rng.uniform(40, 200, (hit.sum(), 2))
    kp[rng.random((5, N)) < 0.15, 2] = 0.1  # below min_confidence
    for min_views in (2, 3):
        got = triangulate(rig, kp, min_views=min_views, outlier_px=8.0, min_confidence=0.15)
        points, conf, inliers, reproj = reference_triangulate(rig, kp, min_views, 8.0, 0.15)
        np.testing.assert_array_equal(got.inliers, inliers)
        np.testing.assert_allclose(got.points, points, atol=1e-9)
        np.testing.assert_allclose(got.confidence, conf, atol=1e-12)
        np.testing.assert_allclose(got.reprojection_px, reproj, atol=1e-7)
        assert (inliers.sum(0) < (kp[..., 2] > 0.15).sum(0)).sum() > 20  # many points did drop views


def _tracker_triangulation_inputs(monkeypatch, rig, frames) -> list[tuple]:
    """The (keypoints2d, min_views, outlier_px, min_confidence) of every triangulate() call a Tracker makes on frames."""
    import streamcap.tracking.tracker as tracker_module
    from streamcap.tracking import Tracker

    calls = []

    def recording(rig_, kp, *args):
        calls.append((kp.copy(),) + args)
        return triangulate(rig_, kp, *args)

    monkeypatch.setattr(tracker_module, "triangulate", recording)
    tracker = Tracker(rig)
    calls.clear()  # the construction's warm-up call
    for frame in frames:
        tracker.step(frame)
    return calls


@pytest.mark.parametrize("dataset", ["shelf", "pose2sim"])
def test_triangulate_matches_per_point_reference_on_real_detections(monkeypatch, request, dataset):
    """Real OpenPose detections as the tracker groups them (Shelf: pinhole, bottom-up, 4 people; Pose2Sim: distorted lenses)."""
    if dataset == "shelf":
        from streamcap.io.fourdassoc import load_fourdassoc_dataset

        rig, seq = load_fourdassoc_dataset(request.getfixturevalue("shelf_dir"))
    else:
        from streamcap.cameras.calibration import load_calibration
        from streamcap.io.openpose import read_openpose_folder

        root = request.getfixturevalue("pose2sim_dir")
        rig = load_calibration(root / "calibration" / "Calib_qualisys.toml")
        seq = read_openpose_folder(root / "single_person_balancing" / "pose", rig, layout="body25b")
    frames = [f for _, f in zip(range(12), seq)]
    calls = _tracker_triangulation_inputs(monkeypatch, rig, frames)[-3:]
    assert calls and all(kp.shape[1] > 20 for kp, *_ in calls)
    dropped = 0
    for kp, min_views, outlier_px, min_confidence in calls:
        got = triangulate(rig, kp, min_views, outlier_px, min_confidence)
        points, conf, inliers, reproj = reference_triangulate(rig, kp, min_views, outlier_px, min_confidence)
        np.testing.assert_array_equal(got.inliers, inliers)
        np.testing.assert_allclose(got.points, points, atol=1e-9)
        np.testing.assert_allclose(got.confidence, conf, atol=1e-12)
        np.testing.assert_allclose(got.reprojection_px, reproj, atol=1e-7)
        dropped += int((inliers.sum(0) < (kp[..., 2] > min_confidence).sum(0)).sum())
    assert dropped > 0  # the detections have outlier views to reject: the leave-one-out passes ran


def test_line_and_epipolar_distances_broadcast_like_per_element(rng):
    o_a, o_b = rng.normal(size=(3, 1, 4, 3)), rng.normal(size=(1, 5, 4, 3))
    d_a = rng.normal(size=(3, 1, 4, 3))
    d_b = rng.normal(size=(1, 5, 4, 3))
    d_b[0, 2, 1] = d_a[1, 0, 1] * -2.0  # parallel pair
    d_a /= np.linalg.norm(d_a, axis=-1, keepdims=True)
    d_b /= np.linalg.norm(d_b, axis=-1, keepdims=True)
    got = line_distance(o_a, d_a, o_b, d_b)
    assert got.shape == (3, 5, 4)
    for i, j, k in np.ndindex(got.shape):
        w, n = o_b[0, j, k] - o_a[i, 0, k], np.cross(d_a[i, 0, k], d_b[0, j, k])
        expected = abs(w @ n) / np.linalg.norm(n) if np.linalg.norm(n) > 1e-12 else np.linalg.norm(np.cross(w, d_a[i, 0, k]))
        np.testing.assert_allclose(got[i, j, k], expected, rtol=1e-9, atol=1e-12)
    rig = make_rig(3)
    F = np.stack([fundamental_matrix(rig[0], rig[1]), fundamental_matrix(rig[0], rig[2])])[:, None, None]  # (2, 1, 1, 3, 3)
    uv_a, uv_b = rng.uniform(0, 1000, (2, 3, 1, 2)), rng.uniform(0, 1000, (2, 1, 4, 2))
    got = epipolar_distance_undistorted(F, uv_a, uv_b)
    assert got.shape == (2, 3, 4)
    for p, i, j in np.ndindex(got.shape):
        xa, xb, Fp = np.r_[uv_a[p, i, 0], 1], np.r_[uv_b[p, 0, j], 1], F[p, 0, 0]
        la, lb = Fp @ xa, Fp.T @ xb
        np.testing.assert_allclose(got[p, i, j], 0.5 * abs(xb @ la) * (1 / np.hypot(*la[:2]) + 1 / np.hypot(*lb[:2])), rtol=1e-9)


def test_camera_arrays_are_read_only_and_rig_caches_follow_the_cameras():
    K = np.array([[1000.0, 0, 960], [0, 1000, 540], [0, 0, 1]])
    cam = Camera("a", K, np.zeros(5), np.eye(3), [0.0, 0, 3], (1920, 1080))
    with pytest.raises(ValueError):
        cam.K[0, 0] = 1.0  # a frozen value: cached per-rig constants cannot go stale
    K[0, 0] = 500.0  # the caller's array stays its own and writable
    assert cam.K[0, 0] == 1000.0
    rig = make_rig(3, TYPICAL_DIST)
    P = rig.projection_matrices
    np.testing.assert_array_equal(P, np.stack([c.P for c in rig]))
    P[0] = 0.0  # a copy: the rig's cache is untouched
    np.testing.assert_array_equal(rig.projection_matrices, np.stack([c.P for c in rig]))
    pinhole = make_rig(3)
    uv = np.random.default_rng(0).uniform(0, 1000, (3, 7, 2))
    und = pinhole.undistort_points(uv)
    np.testing.assert_array_equal(und, uv)
    und[0] = 0.0  # a fresh array, not the input
    assert uv[0, 0, 0] != 0.0
