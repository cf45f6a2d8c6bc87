"""Calibration from people: body keypoints of a recorded session refine the extrinsics (and
optionally the focal lengths) by bundle adjustment, and their feet give the floor.

Per frame one person is used: the combination of one detection per view that the most views agree
on (triangulated inliers). The scale is never changed: after the adjustment the rig is brought
back onto the input's cameras by a similarity transform (the RMS spread of the camera centres
kept exactly; their position and heading fitted), since body keypoints carry no metric reference.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from streamcap.calibrate.kernels import block_sparsity, project, rotation_matrices, rotation_vectors, similarity
from streamcap.cameras.calibration import CalibrationError
from streamcap.cameras.camera import Camera, Rig
from streamcap.cameras.triangulation import triangulate
from streamcap.frames import MultiViewFrame

BODY = slice(0, 25)  # BODY_25 part of wholebody135
FEET = [19, 20, 21, 22, 23, 24]  # toes and heels (the ankles sit higher and move the plane fit)
HEAD = [0, 15, 16, 17, 18]
MAX_COMBINATIONS = 256
# the feet of the walk must spread this far (standard deviation, m) along both floor axes
MIN_FEET_SPREAD_M = 0.2
STANCE_FRACTION = 1 / 3
FOCAL_PRIOR_PCT = 10.0


@dataclass
class BodyObservations:
    """Triangulated body keypoints of confident frames and the 2D observations behind them.

    points (P, 3) world; frame (P,) frame index; keypoint (P,) index into BODY_25;
    obs_view, obs_point (O,) ints; obs_uv (O, 2) px; obs_weight (O,) detector confidence."""

    points: np.ndarray
    frame: np.ndarray
    keypoint: np.ndarray
    obs_view: np.ndarray
    obs_point: np.ndarray
    obs_uv: np.ndarray
    obs_weight: np.ndarray

    @property
    def frames_used(self) -> int:
        return len(np.unique(self.frame))


def _combinations(rig: Rig, frame: MultiViewFrame) -> tuple[list[str], list[tuple[int, ...]]]:
    names = [c for c in rig.names if frame.views.get(c)]
    counts = [len(frame.views[c]) for c in names]
    while np.prod(counts, dtype=float) > MAX_COMBINATIONS:  # keep the most confident people of the busiest view
        k = int(np.argmax(counts))
        counts[k] -= 1
    return names, list(itertools.product(*(range(n) for n in counts)))


def body_observations(rig: Rig, frames: Iterable[MultiViewFrame], min_confidence: float = 0.4, outlier_px: float = 25.0,
                      min_views: int = 3, max_frames: int = 400) -> BodyObservations:
    """One person per frame (the detections the most views agree on), triangulated: the keypoints seen
    in >= min_views views after outlier rejection, with their inlier observations."""
    frames = list(frames)
    if len(frames) > max_frames:
        frames = [frames[i] for i in np.linspace(0, len(frames) - 1, max_frames).round().astype(int)]
    V = len(rig)
    pts, fr, kps, ov, op, ouv, ow = [], [], [], [], [], [], []
    for frame in frames:
        names, combos = _combinations(rig, frame)
        if len(names) < min_views:
            continue
        by_conf = {c: sorted(frame.views[c], key=lambda d: -d.keypoints[BODY, 2].sum()) for c in names}
        kp = np.zeros((V, len(combos), 25, 3))
        for j, combo in enumerate(combos):
            for c, i in zip(names, combo):
                kp[rig.index(c), j] = by_conf[c][i].keypoints[BODY]
        kp[..., 2] = np.where(kp[..., 2] >= min_confidence, kp[..., 2], 0.0)
        tri = triangulate(rig, kp.reshape(V, -1, 3), outlier_px=outlier_px)
        inl = tri.inliers.reshape(V, len(combos), 25) & tri.valid.reshape(len(combos), 25)[None]
        best = int(np.argmax(inl.sum((0, 2))))
        keep = inl[:, best].sum(0) >= min_views
        for k in np.flatnonzero(keep):
            p = len(pts)
            pts.append(tri.points.reshape(len(combos), 25, 3)[best, k])
            fr.append(frame.index)
            kps.append(k)
            for v in np.flatnonzero(inl[:, best, k]):
                ov.append(v)
                op.append(p)
                ouv.append(kp[v, best, k, :2])
                ow.append(kp[v, best, k, 2])
    if not pts:
        raise CalibrationError(f"calibrate from people: no frame has a person whose keypoints >= {min_views} cameras agree on "
                               f"(confidence >= {min_confidence}, {outlier_px} px): is the calibration close, are the detections of this rig?")
    return BodyObservations(np.array(pts), np.array(fr), np.array(kps), np.array(ov), np.array(op), np.array(ouv), np.array(ow))


@dataclass
class Refinement:
    """rig (refined); before_px / after_px: median and RMS reprojection error (px) of the same
    observations with the input rig (points adjusted alone) and with the refined one; frames and
    observations used; focal: whether focal lengths were refined."""

    rig: Rig
    before_px: dict
    after_px: dict
    frames: int
    observations: int
    focal: bool


def _errors(r: np.ndarray) -> dict:
    e = np.linalg.norm(r, axis=1)
    return {"median": float(np.median(e)), "rms": float(np.sqrt(np.mean(e**2))), "p90": float(np.percentile(e, 90))}


def _adjust(rig: Rig, obs: BodyObservations, cameras_free: bool, focal: bool, f_scale: float, focal_prior_pct: float):
    V, P = len(rig), len(obs.points)
    cam0 = np.zeros((V, 7))
    for i, c in enumerate(rig):
        cam0[i, :3], cam0[i, 3:6], cam0[i, 6] = rotation_vectors(c.R), c.t, 1.0
    base = np.stack([np.concatenate([[c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2]], c.dist]) for c in rig])
    free = np.zeros(V * 7 + P * 3, dtype=bool)
    free[V * 7 :] = True
    if cameras_free:
        for i in range(1, V):  # camera 0 holds the gauge; the similarity below puts the rig back
            free[i * 7 : i * 7 + 6] = True
        if focal:
            free[6 : V * 7 : 7] = True
    x0 = np.concatenate([cam0.ravel(), obs.points.ravel()])
    w = np.sqrt(obs.obs_weight)[:, None]
    oc, op = obs.obs_view, obs.obs_point

    def residuals(x):
        cams = x[: V * 7].reshape(V, 7)
        X = x[V * 7 :].reshape(P, 3)
        Rc = rotation_matrices(cams[:, :3])
        Xc = np.einsum("mij,mj->mi", Rc[oc], X[op]) + cams[oc, 3:6]
        intr = base[oc].copy()
        intr[:, :2] *= cams[oc, 6:7]
        return (project(Xc, intr) - obs.obs_uv) * w

    M = len(oc)
    rows = np.stack([2 * np.arange(M), 2 * np.arange(M) + 1], axis=1)
    # the focal prior: one row per camera, (scale - 1) / prior, weighted as the camera's observations
    # together at the loss scale (sqrt(count) x f_scale px): body keypoints err alike over frames
    # (where each view puts a joint), so their count alone must not outweigh the prior
    prior_weight = f_scale * np.sqrt(np.bincount(oc, minlength=V))
    prior_rows = 2 * M + np.arange(V)[:, None]
    sparsity = block_sparsity(len(free), [(rows, oc[:, None] * 7 + np.arange(7)), (rows, V * 7 + op[:, None] * 3 + np.arange(3)),
                                          (prior_rows, np.arange(V)[:, None] * 7 + 6)], 2 * M + V)
    x_full = x0.copy()

    def fun(xf):
        x_full[free] = xf
        prior = prior_weight * (x_full[6 : V * 7 : 7] - 1.0) / (focal_prior_pct / 100)
        return np.concatenate([residuals(x_full).ravel(), prior])

    sol = least_squares(fun, x0[free], jac_sparsity=sparsity[:, free], loss="soft_l1", f_scale=f_scale, x_scale="jac",
                        method="trf", max_nfev=60, ftol=1e-8)
    x = x0.copy()
    x[free] = sol.x
    r = residuals(x) / w
    return x, r


def refine_from_people(rig: Rig, obs: BodyObservations, focal: bool = False, f_scale_px: float = 5.0,
                       focal_prior_pct: float = FOCAL_PRIOR_PCT) -> Refinement:
    """Bundle adjustment of camera poses (and focal lengths if asked) over the body keypoints;
    intrinsics otherwise and distortion stay. The result has the input's scale and frame (see module doc).

    focal_prior_pct: a Gaussian prior on each focal length around its start, of that standard
    deviation (%): it holds a focal length the session does not constrain (a person standing in
    one spot: focal length and distance trade off) and gives way where the views constrain it."""
    V = len(rig)
    if V < 2:
        raise CalibrationError(f"calibrate refine: the calibration has {V} camera(s); refinement needs at least 2")
    seen = np.bincount(obs.obs_view, minlength=V)
    unseen = [rig[i].name for i in range(V) if seen[i] < 20]
    if unseen:
        raise CalibrationError(f"calibrate refine: camera(s) {unseen} see too few triangulated keypoints "
                               f"({[int(seen[rig.index(n)]) for n in unseen]}, need 20): they cannot be refined from this session")
    _, before = _adjust(rig, obs, cameras_free=False, focal=False, f_scale=f_scale_px, focal_prior_pct=focal_prior_pct)
    x, after = _adjust(rig, obs, cameras_free=True, focal=focal, f_scale=f_scale_px, focal_prior_pct=focal_prior_pct)
    cams = x[: V * 7].reshape(V, 7)
    refined = []
    for i, c in enumerate(rig):
        K = c.K.copy()
        K[0, 0] *= cams[i, 6]
        K[1, 1] *= cams[i, 6]
        refined.append((K, rotation_matrices(cams[i, :3]), cams[i, 3:6]))
    new_centres = np.stack([-R.T @ t for _, R, t in refined])
    old_centres = np.stack([c.center for c in rig])
    _, Ra, _ = similarity(new_centres, old_centres)
    # the scale that keeps the centres' RMS spread exactly, then the best rotation and translation
    s = np.sqrt(((old_centres - old_centres.mean(0)) ** 2).sum() / ((new_centres - new_centres.mean(0)) ** 2).sum())
    ta = old_centres.mean(0) - s * Ra @ new_centres.mean(0)
    out = Rig(tuple(Camera(c.name, K, c.dist, R @ Ra.T, s * t - R @ Ra.T @ ta, c.size) for c, (K, R, t) in zip(rig, refined)))
    return Refinement(rig=out, before_px=_errors(before), after_px=_errors(after), frames=obs.frames_used,
                      observations=len(obs.obs_view), focal=focal)


def _stance_points(obs: BodyObservations, fraction: float = STANCE_FRACTION) -> np.ndarray:
    """Feet keypoints (toes, heels) among the slowest `fraction` of them (speed between the
    neighbouring frames where both are triangulated)."""
    where = {(int(f), int(k)): p for f, k, p in zip(obs.frame, obs.keypoint, obs.points) if k in FEET}
    speeds, points = [], []
    for (f, k), p in where.items():
        a, b = where.get((f - 1, k)), where.get((f + 1, k))
        if a is not None and b is not None:
            speeds.append(np.linalg.norm(b - a) / 2)
            points.append(p)
    if not points:
        return np.zeros((0, 3))
    speeds = np.array(speeds)
    return np.array(points)[speeds <= np.quantile(speeds, fraction)]


def floor_from_feet(rig: Rig, obs: BodyObservations, percentile: float = 20.0) -> tuple[Rig, dict]:
    """The rig in a world whose Z = 0 plane is the floor the feet walk on, Z up (towards the heads),
    origin under the feet's centroid, X along the input's X projected on the floor; no scale change.

    The plane is fitted to the feet keypoints (toes, heels) in stance (the slowest third:
    a foot on the floor stands still, a swinging or lifted one does not) and moved down to their
    `percentile`-th lowest height; the fit is trimmed (70 % closest to the plane, three times)."""
    feet = _stance_points(obs)
    heads = obs.points[np.isin(obs.keypoint, HEAD)]
    if len(feet) < 30 or len(heads) < 10:
        raise CalibrationError(f"calibrate floor: {len(feet)} triangulated feet in stance and {len(heads)} head keypoints; need 30 "
                               "and 10: record a short walk over the floor, seen by >= 3 cameras")
    centroid = feet.mean(0)
    _, sv, Vt = np.linalg.svd(feet - centroid)
    kept = feet
    for _ in range(3):  # trimmed refits: a lifted foot among the slow points tilts a plain fit
        h = np.abs((feet - centroid) @ Vt[2])
        kept = feet[h <= np.quantile(h, 0.7)]
        centroid = kept.mean(0)
        _, _, Vt = np.linalg.svd(kept - centroid)
    spread = sv / np.sqrt(len(feet))  # standard deviations along the principal axes, metres
    if spread[1] < MIN_FEET_SPREAD_M or spread[2] > 0.5 * spread[1]:
        raise CalibrationError(f"calibrate floor: the feet cover {2 * spread[0]:.2f} x {2 * spread[1]:.2f} m (2 standard deviations) "
                               f"and move {2 * spread[2]:.2f} m up and down: that does not fix a floor plane; "
                               f"walk a loop or a zigzag of a few metres (at least {2 * MIN_FEET_SPREAD_M:.1f} m across both ways)")
    n = Vt[2]
    if np.dot(heads.mean(0) - centroid, n) < 0:
        n = -n
    heights = (kept - centroid) @ n
    origin = centroid + np.percentile(heights, percentile) * n
    x = np.array([1.0, 0.0, 0.0]) - n[0] * n
    if np.linalg.norm(x) < 0.3:
        x = np.array([0.0, 1.0, 0.0]) - n[1] * n
    x /= np.linalg.norm(x)
    B = np.stack([x, np.cross(n, x), n])  # old -> new axes: X_new = B (X_old - origin)
    rig_out = Rig(tuple(Camera(c.name, c.K, c.dist, c.R @ B.T, c.t + c.R @ origin, c.size) for c in rig))
    tilt = float(np.degrees(np.arccos(np.clip(n[2], -1, 1))))
    return rig_out, {"feet_points": int(len(feet)), "tilt_deg": tilt, "origin_shift_m": float(np.linalg.norm(origin)),
                     "stance_spread_m": float(np.percentile(heights, 50) - np.percentile(heights, percentile))}
