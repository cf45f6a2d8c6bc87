"""A calibrated camera and a rig of them, as immutable values.

Convention (OpenCV): x_cam = R @ X_world + t; pixel = K @ distort(x_cam / z); distortion
(k1, k2, p1, p2, k3); image size (width, height); metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np


@dataclass(frozen=True, eq=False)
class Camera:
    """name, K (3, 3), dist (5,) = (k1, k2, p1, p2, k3), R (3, 3), t (3,), size (width, height)."""

    name: str
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    size: tuple[int, int]

    def __post_init__(self) -> None:
        # own copies, read-only below, so that values cached from them cannot go stale
        object.__setattr__(self, "K", np.array(self.K, dtype=np.float64).reshape(3, 3))
        d = np.zeros(5)
        dist = np.asarray(self.dist, dtype=np.float64).ravel()
        d[: min(5, dist.size)] = dist[:5]
        object.__setattr__(self, "dist", d)
        object.__setattr__(self, "R", np.array(self.R, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "t", np.array(self.t, dtype=np.float64).reshape(3))
        object.__setattr__(self, "size", (int(self.size[0]), int(self.size[1])))
        for name in ("K", "dist", "R", "t"):
            getattr(self, name).flags.writeable = False

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        return -self.R.T @ self.t

    @property
    def P(self) -> np.ndarray:
        """(3, 4) projection matrix K [R | t] (ignores distortion)."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    def to_camera(self, X: np.ndarray) -> np.ndarray:
        """(..., 3) world points -> (..., 3) camera-frame points."""
        return np.asarray(X, dtype=np.float64) @ self.R.T + self.t

    def project(self, X: np.ndarray) -> np.ndarray:
        """(..., 3) world points -> (..., 2) distorted pixels. Points behind the camera give NaN."""
        Xc = self.to_camera(X)
        z = Xc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = Xc[..., :2] / z[..., None]
        xn = np.where((z > 1e-9)[..., None], xn, np.nan)
        xd = distort_normalized(xn, self.dist)
        return xd @ self.K[:2, :2].T + self.K[:2, 2]

    def pixels_to_normalized(self, uv: np.ndarray) -> np.ndarray:
        """(..., 2) distorted pixels -> (..., 2) undistorted normalized coordinates (x/z, y/z)."""
        uv = np.asarray(uv, dtype=np.float64)
        xd = (uv - self.K[:2, 2]) @ self._K2_inv_T
        return undistort_normalized(xd, self.dist)

    @cached_property
    def _K2_inv_T(self) -> np.ndarray:
        # cached_property writes the instance __dict__ directly, so it works on this frozen dataclass
        return np.linalg.inv(self.K[:2, :2]).T

    def undistort_points(self, uv: np.ndarray) -> np.ndarray:
        """(..., 2) distorted pixels -> (..., 2) undistorted pixels (same K; cv2.undistortPoints with P=K)."""
        if not self.has_distortion:
            return np.array(uv, dtype=np.float64)
        xn = self.pixels_to_normalized(uv)
        return xn @ self.K[:2, :2].T + self.K[:2, 2]

    def rays(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(..., 2) distorted pixels -> world (origins (..., 3), unit directions (..., 3))."""
        xn = self.pixels_to_normalized(uv)
        d = np.concatenate([xn, np.ones_like(xn[..., :1])], axis=-1) @ self.R  # R.T @ d, row-wise
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return np.broadcast_to(self.center, d.shape).copy(), d


def distort_normalized(xn: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(..., 2) normalized image points -> distorted normalized points (OpenCV 5-term model).

    dist (..., 5) broadcasts against xn[..., 0] (one row per view for a whole rig).
    """
    dist = np.asarray(dist, dtype=np.float64)
    if not np.any(dist):
        return xn
    k1, k2, p1, p2, k3 = np.moveaxis(dist, -1, 0)
    x, y = xn[..., 0], xn[..., 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def undistort_normalized(xd: np.ndarray, dist: np.ndarray, iterations: int = 20, tol: float = 1e-13) -> np.ndarray:
    """(..., 2) distorted normalized points -> (..., 2) undistorted ones, inverting distort_normalized.

    dist (..., 5) broadcasts against xd[..., 0] (one row per view for a whole rig). Newton's method
    from xn = xd: a few steps reach 1e-13 (~1e-10 px) on real lenses, where OpenCV's default
    5-step fixed-point iteration can stay ~1e-3 px off. NaN inputs stay NaN.
    """
    xd = np.asarray(xd, dtype=np.float64)
    dist = np.asarray(dist, dtype=np.float64)
    if not np.any(dist):
        return xd
    k1, k2, p1, p2, k3 = np.moveaxis(dist, -1, 0)
    p1x2, p2x2, p1x6, p2x6, k2x2, k3x3 = 2 * p1, 2 * p2, 6 * p1, 6 * p2, 2 * k2, 3 * k3  # small: per view
    x0, y0 = xd[..., 0], xd[..., 1]
    x, y = x0.copy(), y0.copy()
    for _ in range(iterations):
        xx, yy, xy = x * x, y * y, x * y
        r2 = xx + yy
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        ex = x * radial + p1x2 * xy + p2 * (r2 + 2 * xx) - x0
        ey = y * radial + p1 * (r2 + 2 * yy) + p2x2 * xy - y0
        if not ((np.abs(ex) > tol).any() or (np.abs(ey) > tol).any()):  # NaN never counts as unconverged
            break
        dradial2 = 2 * (k1 + r2 * (k2x2 + k3x3 * r2))  # 2 d radial / d r2
        j00 = radial + xx * dradial2 + p1x2 * y + p2x6 * x
        j01 = xy * dradial2 + p1x2 * x + p2x2 * y  # the Jacobian is symmetric
        j11 = radial + yy * dradial2 + p1x6 * y + p2x2 * x
        det = j00 * j11 - j01 * j01
        x, y = x - (j11 * ex - j01 * ey) / det, y - (j00 * ey - j01 * ex) / det
    return np.stack([x, y], axis=-1)


class _RigArrays(NamedTuple):
    """Per-view constants of a rig stacked once (read-only): K, R (V, 3, 3), t, centers (V, 3), P (V, 3, 4),
    dist (V, 5), fx, fy, skew, cx, cy (V,), distorted (V,) bool."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    centers: np.ndarray
    P: np.ndarray
    dist: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    skew: np.ndarray
    cx: np.ndarray
    cy: np.ndarray
    distorted: np.ndarray


@dataclass(frozen=True, eq=False)
class Rig:
    """An ordered set of cameras with unique names; the rig is a value, not a global."""

    cameras: tuple[Camera, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "cameras", tuple(self.cameras))
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"Rig: camera names must be unique, got {names}")

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def __len__(self) -> int:
        return len(self.cameras)

    def __iter__(self):
        return iter(self.cameras)

    def __getitem__(self, key: int | str) -> Camera:
        if isinstance(key, str):
            for c in self.cameras:
                if c.name == key:
                    return c
            raise KeyError(f"Rig: unknown camera {key!r}; cameras are {self.names}")
        return self.cameras[key]

    def index(self, name: str) -> int:
        return self.names.index(name)

    def project(self, X: np.ndarray) -> np.ndarray:
        """(..., 3) world points -> (V, ..., 2) pixels in every view."""
        X = np.asarray(X, dtype=np.float64)
        a = self._stacked
        flat = X.reshape(-1, 3)
        Xc = np.matmul(flat, a.R.transpose(0, 2, 1)) + a.t[:, None]  # (V, M, 3)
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

    @cached_property
    def _stacked(self) -> _RigArrays:
        # cached_property writes the instance __dict__ directly, so it works on this frozen dataclass
        K = np.stack([c.K for c in self.cameras])
        R = np.stack([c.R for c in self.cameras])
        t = np.stack([c.t for c in self.cameras])
        arrays = _RigArrays(
            K=K, R=R, t=t, centers=np.stack([c.center for c in self.cameras]), P=np.stack([c.P for c in self.cameras]),
            dist=np.stack([c.dist for c in self.cameras]), fx=K[:, 0, 0], fy=K[:, 1, 1], skew=K[:, 0, 1],
            cx=K[:, 0, 2], cy=K[:, 1, 2], distorted=np.array([c.has_distortion for c in self.cameras], dtype=bool),
        )
        for a in arrays:
            a.flags.writeable = False
        return arrays

    def _intrinsics(self, ndim: int) -> tuple[np.ndarray, ...]:
        """fx, fy, skew, cx, cy (V, 1, ...) and dist (V, 1, ..., 5), shaped to broadcast over (V, ...) points."""
        shape = (len(self),) + (1,) * (ndim - 1)
        a = self._stacked
        parts = (a.fx, a.fy, a.skew, a.cx, a.cy)
        return tuple(p.reshape(shape) for p in parts) + (a.dist.reshape(shape + (5,)),)

    def pixels_to_normalized(self, uv: np.ndarray) -> np.ndarray:
        """(V, ..., 2) distorted pixels, row v in camera v -> (V, ..., 2) undistorted normalized coordinates."""
        uv = np.asarray(uv, dtype=np.float64)
        fx, fy, s, cx, cy, dist = self._intrinsics(uv.ndim - 1)
        y = (uv[..., 1] - cy) / fy
        x = (uv[..., 0] - cx - s * y) / fx
        return undistort_normalized(np.stack([x, y], axis=-1), dist)

    def undistort_points(self, uv: np.ndarray) -> np.ndarray:
        """(V, ..., 2) distorted pixels, row v in camera v -> (V, ..., 2) undistorted pixels."""
        if not self._stacked.distorted.any():
            return np.array(uv, dtype=np.float64)
        xn = self.pixels_to_normalized(uv)
        fx, fy, s, cx, cy, _ = self._intrinsics(xn.ndim - 1)
        return np.stack([fx * xn[..., 0] + s * xn[..., 1] + cx, fy * xn[..., 1] + cy], axis=-1)

    def rays(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(V, ..., 2) distorted pixels -> world (origins (V, ..., 3), unit directions (V, ..., 3))."""
        xn = self.pixels_to_normalized(uv)
        a = self._stacked
        shape = (len(self),) + (1,) * (xn.ndim - 2)
        x, y = xn[..., 0], xn[..., 1]
        # R^T [x, y, 1] one component at a time: long inner loops instead of a trailing axis of 3
        d = [x * a.R[:, 0, i].reshape(shape) + y * a.R[:, 1, i].reshape(shape) + a.R[:, 2, i].reshape(shape) for i in range(3)]
        inv_norm = 1.0 / np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        d = np.stack([c * inv_norm for c in d], axis=-1)
        return np.broadcast_to(a.centers.reshape(shape + (3,)), d.shape).copy(), d

    @property
    def projection_matrices(self) -> np.ndarray:
        """(V, 3, 4) K [R | t] per view (undistorted)."""
        return self._stacked.P.copy()
