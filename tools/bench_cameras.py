#!/usr/bin/env python
"""Benchmark the camera kernels at association/tracking sizes against their previous versions; table + JSON.

    python tools/bench_cameras.py [--views 5] [--people 4] [--repeats 20] [--rounds 7] [--out bench_cameras.json]

One "frame" = the kernel calls association + tracking make per frame: undistortion and rays once
per view, epipolar and ray distances for all joints of all person pairs of all view pairs, and
triangulation of all people's joints (with a few gross outliers to exercise the rejection loop).
Each kernel is timed on a distorted rig and on a pinhole one (Shelf has no distortion), next to the
previous implementation (kept here, as `Baseline*`, only as the reference): both run in the same
process, alternating round by round, so load from other processes hits both alike; "max |diff|" is
the largest difference between their outputs. BLAS/OpenMP threads default to 1 (reported).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import sys
import itertools  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from streamcap.cameras import Camera, Rig  # noqa: E402
from streamcap.cameras.camera import distort_normalized  # noqa: E402
from streamcap.cameras.geometry import epipolar_distance_undistorted, fundamental_matrix, line_distance  # noqa: E402
from streamcap.cameras.triangulation import triangulate  # noqa: E402
from streamcap.console import run_tool  # noqa: E402

JOINTS = 135
ALTERNATIVES = {"triangulate (same, 30% of views unseen = zeros)"}  # rows not counted in the per-frame total


def make_rig(views: int, distorted: bool = True) -> Rig:
    dist = [-0.2, 0.05, 1e-3, -1e-3, 0.0] if distorted else [0.0] * 5
    cams = []
    for i in range(views):
        a = 2 * np.pi * i / views
        c = np.array([4 * np.cos(a), 4 * np.sin(a), 2.0])
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        cams.append(Camera(f"c{i}", [[1000, 0, 960], [0, 1000, 540], [0, 0, 1]], dist, R, -R @ c, (1920, 1080)))
    return Rig(tuple(cams))


# ---- the previous implementations (the kernels as first written), the baseline for the speed-ups ----

def baseline_undistort_normalized(xd, dist, iterations=20, tol=1e-13):
    xd = np.asarray(xd, dtype=np.float64)
    dist = np.asarray(dist, dtype=np.float64)
    if not np.any(dist):
        return xd
    k1, k2, p1, p2, k3 = np.moveaxis(dist, -1, 0)
    x0, y0 = xd[..., 0], xd[..., 1]
    x, y = x0.copy(), y0.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xy = x * y
        ex = x * radial + 2 * p1 * xy + p2 * (r2 + 2 * x * x) - x0
        ey = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * xy - y0
        if not ((np.abs(ex) > tol).any() or (np.abs(ey) > tol).any()):
            break
        dradial = k1 + r2 * (2 * k2 + 3 * k3 * r2)
        j00 = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
        j01 = 2 * xy * dradial + 2 * p1 * x + 2 * p2 * y
        j11 = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
        det = j00 * j11 - j01 * j01
        x, y = x - (j11 * ex - j01 * ey) / det, y - (j00 * ey - j01 * ex) / det
    return np.stack([x, y], axis=-1)


class BaselineRig:
    """The previous Rig methods: per-view constants re-stacked on every call, no pinhole shortcut."""

    def __init__(self, rig: Rig):
        self.cameras = rig.cameras

    def __len__(self) -> int:
        return len(self.cameras)

    def _intrinsics(self, ndim):
        shape = (len(self),) + (1,) * (ndim - 1)
        K = np.stack([c.K for c in self.cameras])
        parts = (K[:, 0, 0], K[:, 1, 1], K[:, 0, 1], K[:, 0, 2], K[:, 1, 2])
        dist = np.stack([c.dist for c in self.cameras]).reshape(shape + (5,))
        return tuple(p.reshape(shape) for p in parts) + (dist,)

    def project(self, X):
        X = np.asarray(X, dtype=np.float64)
        R = np.stack([c.R for c in self.cameras])
        t = np.stack([c.t for c in self.cameras])
        Xc = np.matmul(X.reshape(-1, 3), R.transpose(0, 2, 1)) + t[:, None]
        z = Xc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = Xc[..., 0] / z, Xc[..., 1] / z
        behind = z <= 1e-9
        x[behind] = np.nan
        y[behind] = np.nan
        fx, fy, s, cx, cy, dist = self._intrinsics(2)
        xd = distort_normalized(np.stack([x, y], axis=-1), dist)
        uv = np.stack([fx * xd[..., 0] + s * xd[..., 1] + cx, fy * xd[..., 1] + cy], axis=-1)
        return uv.reshape((len(self),) + X.shape[:-1] + (2,))

    def pixels_to_normalized(self, uv):
        uv = np.asarray(uv, dtype=np.float64)
        fx, fy, s, cx, cy, dist = self._intrinsics(uv.ndim - 1)
        y = (uv[..., 1] - cy) / fy
        x = (uv[..., 0] - cx - s * y) / fx
        return baseline_undistort_normalized(np.stack([x, y], axis=-1), dist)

    def undistort_points(self, uv):
        xn = self.pixels_to_normalized(uv)
        fx, fy, s, cx, cy, _ = self._intrinsics(xn.ndim - 1)
        return np.stack([fx * xn[..., 0] + s * xn[..., 1] + cx, fy * xn[..., 1] + cy], axis=-1)

    def rays(self, uv):
        xn = self.pixels_to_normalized(uv)
        Rt = np.stack([c.R for c in self.cameras]).reshape((len(self),) + (1,) * (xn.ndim - 2) + (3, 3))
        d = xn[..., 0, None] * Rt[..., 0, :] + xn[..., 1, None] * Rt[..., 1, :] + Rt[..., 2, :]
        d /= np.sqrt(np.sum(d * d, axis=-1, keepdims=True))
        centers = np.stack([c.center for c in self.cameras]).reshape(Rt.shape[:-2] + (3,))
        return np.broadcast_to(centers, d.shape).copy(), d

    @property
    def projection_matrices(self):
        return np.stack([c.P for c in self.cameras])


def baseline_epipolar_distance_undistorted(F, uv_a, uv_b):
    F = np.asarray(F, dtype=np.float64)
    la = uv_a[..., 0, None] * F[..., :, 0] + uv_a[..., 1, None] * F[..., :, 1] + F[..., :, 2]
    lb = uv_b[..., 0, None] * F[..., 0, :] + uv_b[..., 1, None] * F[..., 1, :] + F[..., 2, :]
    algebraic = uv_b[..., 0] * la[..., 0] + uv_b[..., 1] * la[..., 1] + la[..., 2]
    return 0.5 * np.abs(algebraic) * (1.0 / np.hypot(la[..., 0], la[..., 1]) + 1.0 / np.hypot(lb[..., 0], lb[..., 1]))


def baseline_line_distance(o_a, d_a, o_b, d_b):
    wx, wy, wz = np.moveaxis(np.asarray(o_b, dtype=np.float64) - o_a, -1, 0)
    ax, ay, az = np.moveaxis(d_a, -1, 0)
    bx, by, bz = np.moveaxis(d_b, -1, 0)
    nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    n_norm = np.sqrt(nx * nx + ny * ny + nz * nz)
    with np.errstate(divide="ignore", invalid="ignore"):
        skew_lines = np.abs(wx * nx + wy * ny + wz * nz) / n_norm
    px, py, pz = wy * az - wz * ay, wz * ax - wx * az, wx * ay - wy * ax
    return np.where(n_norm > 1e-12, skew_lines, np.sqrt(px * px + py * py + pz * pz))


def baseline_triangulate_dlt(P, uv, weights):
    """Rows (N, 2V, 4) materialised, A^T A by batched matmul, 3x3 adjugate solve via np.cross."""
    w = np.where(np.isfinite(uv).all(-1), np.asarray(weights, dtype=np.float64), 0.0)
    uv = np.where(w[..., None] > 0, uv, 0.0)
    V, N = w.shape
    rows = uv[..., None] * P[:, None, 2, None, :] - P[:, None, :2, :]
    rows = rows * (w[..., None] / np.sqrt(np.sum(rows * rows, axis=-1)))[..., None]
    A = rows.transpose(1, 0, 2, 3).reshape(N, 2 * V, 4)
    M = np.matmul(A.transpose(0, 2, 1), A)
    c0, c1, c2 = M[:, :3, 0], M[:, :3, 1], M[:, :3, 2]
    adj = np.stack([np.cross(c1, c2), np.cross(c2, c0), np.cross(c0, c1)], axis=1)
    det = np.sum(c0 * adj[:, 0], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        X = -np.matmul(adj, M[:, :3, 3:])[..., 0] / det[:, None]
    X[((w > 0).sum(0) < 2) | ~(np.abs(det) > 0)] = np.nan
    return X


def _baseline_pinhole_error(P, X, uv):
    x = np.matmul(X, P[:, :, :3].transpose(0, 2, 1)) + P[:, None, :, 3]
    z = x[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.sqrt((x[..., 0] / z - uv[..., 0]) ** 2 + (x[..., 1] / z - uv[..., 1]) ** 2)
    return np.where(z > 1e-9, e, np.inf)


def _baseline_view_to_drop(P, uv, conf, inliers, idx):
    V, n = inliers.shape[0], idx.size
    inl = inliers[:, idx]
    keep = inl[None] & ~np.eye(V, dtype=bool)[:, :, None]
    w = np.where(keep, conf[:, idx][None], 0.0).transpose(1, 0, 2).reshape(V, V * n)
    uv_c = np.broadcast_to(uv[:, None, idx], (V, V, n, 2)).reshape(V, V * n, 2)
    X = baseline_triangulate_dlt(P, uv_c, w)
    e = _baseline_pinhole_error(P, X, uv_c).reshape(V, V, n).transpose(1, 0, 2)
    e = np.where(keep, np.nan_to_num(e, nan=np.inf), -np.inf)
    return np.argmin(np.where(inl, e.max(axis=1), np.inf), axis=0)


def baseline_triangulate(rig: BaselineRig, kp, min_views=2, outlier_px=20.0, min_confidence=0.0):
    """-> (points, confidence, inliers, reprojection_px) as triangulate() computed them before."""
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
        points[active] = baseline_triangulate_dlt(P, uv[:, active], np.where(inliers[:, active], conf[:, active], 0.0))
        e = np.where(inliers[:, active], _baseline_pinhole_error(P, points[active], uv[:, active]), -np.inf)
        drop = (e.max(axis=0) > outlier_px) & (inliers[:, active].sum(0) > min_views)
        if not drop.any():
            break
        active = active[drop]
        inliers[_baseline_view_to_drop(P, uv, conf, inliers, active), active] = False
    count = inliers.sum(0)
    ok = (count >= min_views) & np.isfinite(points).all(1)
    points[~ok] = np.nan
    inliers &= ok
    err = np.where(inliers, np.linalg.norm(rig.project(points) - kp[..., :2], axis=-1), np.nan)
    with np.errstate(invalid="ignore"):
        confidence = np.where(ok, (conf * inliers).sum(0) / np.maximum(count, 1), 0.0)
        reproj = np.where(inliers, np.nan_to_num(err, nan=np.inf), 0.0).sum(0) / np.maximum(count, 1)
    return points, confidence, inliers, np.where(ok, reproj, np.nan)


# ---- timing ----

def time_pair(old, new, repeats: int, rounds: int) -> tuple[float, float]:
    """ms per call of old and new: the best of `rounds` means over `repeats` calls, the two alternating."""
    old(), new()
    best = [np.inf, np.inf]
    for _ in range(rounds):
        for k, fn in enumerate((old, new)):
            t0 = time.perf_counter()
            for _ in range(repeats):
                fn()
            best[k] = min(best[k], (time.perf_counter() - t0) / repeats * 1e3)
    return best[0], best[1]


def max_diff(a, b) -> float:
    a = [np.asarray(x, dtype=np.float64) for x in (a if isinstance(a, tuple) else (a,))]
    b = [np.asarray(x, dtype=np.float64) for x in (b if isinstance(b, tuple) else (b,))]
    for x, y in zip(a, b):
        if not np.array_equal(np.isnan(x), np.isnan(y)):
            return np.inf
    return max(float(np.nanmax(np.abs(x - y), initial=0.0)) for x, y in zip(a, b))


def bench_rig(rig: Rig, rng: np.random.Generator, people: int, repeats: int, rounds: int) -> dict[str, dict[str, float]]:
    views = len(rig)
    base = BaselineRig(rig)
    X = rng.uniform([-1, -1, 0], [1, 1, 2], size=(people * JOINTS, 3))
    uv = rig.project(X)
    kp = np.concatenate([uv + rng.normal(scale=2.0, size=uv.shape), rng.uniform(0.2, 1, uv.shape[:2] + (1,))], axis=-1)
    kp[0, ::7, :2] += 150.0  # some gross outliers for the rejection loop
    kp[1, ::11, :2] -= 90.0
    pairs = list(itertools.combinations(range(views), 2))
    pts = uv.reshape(views, people, JOINTS, 2)
    ia, ib = np.array(pairs).T
    F_all = np.stack([fundamental_matrix(rig[a], rig[b]) for a, b in pairs])[:, None, None, None]  # (pairs, 1, 1, 1, 3, 3)
    undist = rig.undistort_points(pts)
    origins, dirs = rig.rays(pts)
    epi = (F_all, undist[ia][:, :, None], undist[ib][:, None])
    lines = (origins[ia][:, :, None], dirs[ia][:, :, None], origins[ib][:, None], dirs[ib][:, None])

    tracker_kp = kp.copy()  # as the tracker passes them: views where a person is unseen are zeros
    tracker_kp[rng.random(kp.shape[:2]) < 0.3] = 0.0

    def tri_new(k):
        t = triangulate(rig, k)
        return t.points, t.confidence, t.inliers, t.reprojection_px

    kernels = {
        "Rig.undistort_points (all views, people x joints)": (lambda: base.undistort_points(pts), lambda: rig.undistort_points(pts)),
        "Rig.rays (all views, people x joints)": (lambda: base.rays(pts), lambda: rig.rays(pts)),
        "epipolar_distance_undistorted (all pairs, one call)": (lambda: baseline_epipolar_distance_undistorted(*epi), lambda: epipolar_distance_undistorted(*epi)),
        "line_distance (all pairs, one call)": (lambda: baseline_line_distance(*lines), lambda: line_distance(*lines)),
        "triangulate (people x joints, outlier rejection)": (lambda: baseline_triangulate(base, kp), lambda: tri_new(kp)),
        "triangulate (same, 30% of views unseen = zeros)": (lambda: baseline_triangulate(base, tracker_kp), lambda: tri_new(tracker_kp)),
    }
    out = {}
    for name, (old, new) in kernels.items():
        old_ms, new_ms = time_pair(old, new, repeats, rounds)
        out[name] = {"baseline_ms": old_ms, "ms": new_ms, "speedup": old_ms / new_ms, "max_abs_diff": max_diff(old(), new())}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--people", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--out", default="bench_cameras.json")
    args = ap.parse_args()
    threads = {v: os.environ[v] for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    result = {"views": args.views, "people": args.people, "joints": JOINTS, "threads": threads,
              "cpu_count": os.cpu_count(), "load_average": os.getloadavg(), "rigs": {}}
    print(f"views={args.views} people={args.people} joints={JOINTS} threads={threads} load={os.getloadavg()[0]:.1f}")
    print(f"{'kernel':52s} {'rig':9s} {'before ms':>10s} {'after ms':>9s} {'speedup':>8s} {'max |diff|':>11s}")
    for rig_name, distorted in (("distorted", True), ("pinhole", False)):
        rows = bench_rig(make_rig(args.views, distorted), np.random.default_rng(1),
                         args.people, args.repeats, args.rounds)
        for name, r in rows.items():
            print(f"{name:52s} {rig_name:9s} {r['baseline_ms']:10.3f} {r['ms']:9.3f} {r['speedup']:7.1f}x {r['max_abs_diff']:11.1e}")
        frame = [r for name, r in rows.items() if name not in ALTERNATIVES]  # a frame triangulates once
        before = sum(r["baseline_ms"] for r in frame)
        after = sum(r["ms"] for r in frame)
        print(f"{'total per frame':52s} {rig_name:9s} {before:10.3f} {after:9.3f} {before / after:7.1f}x   ({1e3 / after:.0f} frames/s)")
        result["rigs"][rig_name] = {"ms_per_frame": rows, "total_baseline_ms": before, "total_ms": after, "frames_per_s": 1e3 / after}
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)


if __name__ == "__main__":
    sys.exit(run_tool("tools/bench_cameras.py", main))
