"""A calibrated camera and a rig of them, as immutable values.

Convention (OpenCV): x_cam = R @ X_world + t; pixel = K @ distort(x_cam / z); distortion
(k1, k2, p1, p2, k3); image size (width, height); metres.
"""

from __future__ import annotations

from dataclasses import dataclass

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
        object.__setattr__(self, "K", np.asarray(self.K, dtype=np.float64).reshape(3, 3))
        d = np.zeros(5)
        dist = np.asarray(self.dist, dtype=np.float64).ravel()
        d[: min(5, dist.size)] = dist[:5]
        object.__setattr__(self, "dist", d)
        object.__setattr__(self, "R", np.asarray(self.R, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "t", np.asarray(self.t, dtype=np.float64).reshape(3))
        object.__setattr__(self, "size", (int(self.size[0]), int(self.size[1])))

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


def distort_normalized(xn: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(..., 2) normalized image points -> distorted normalized points (OpenCV 5-term model)."""
    k1, k2, p1, p2, k3 = dist
    if not np.any(dist):
        return xn
    x, y = xn[..., 0], xn[..., 1]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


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
        return np.stack([c.project(X) for c in self.cameras])

    @property
    def projection_matrices(self) -> np.ndarray:
        """(V, 3, 4) K [R | t] per view (undistorted)."""
        return np.stack([c.P for c in self.cameras])
