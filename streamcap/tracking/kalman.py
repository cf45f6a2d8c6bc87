"""Constant-velocity Kalman filters of a person: root (filterpy) and every joint (a compiled kernel over the joints).

State x = [position (3), velocity (3)]; process noise is white acceleration of standard
deviation `accel_std` (m/s^2); measurement noise `meas_std` (m) is divided by sqrt(confidence).
"""

from __future__ import annotations

from functools import lru_cache

import numba
import numpy as np
from filterpy.kalman import KalmanFilter


@lru_cache(maxsize=64)
def _cv_matrices(dt: float, accel_std: float) -> tuple[np.ndarray, np.ndarray]:
    """dt s -> (F (2, 2), Q (2, 2)) of one axis of a constant-velocity model with white acceleration."""
    F = np.array([[1.0, dt], [0.0, 1.0]])
    q = accel_std**2
    Q = q * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
    return F, Q


@lru_cache(maxsize=64)
def _cv_matrices_3d(dt: float, accel_std: float) -> tuple[np.ndarray, np.ndarray]:
    """(F (6, 6), Q (6, 6)) for state [p (3), v (3)]."""
    F1, Q1 = _cv_matrices(dt, accel_std)
    return np.kron(F1, np.eye(3)), np.kron(Q1, np.eye(3))


class RootFilter:
    """filterpy KalmanFilter (6 states [p, v], 3 measurements p) for a person's root position."""

    def __init__(self, position: np.ndarray, meas_std: float = 0.03, accel_std: float = 8.0, init_vel_std: float = 1.0):
        kf = KalmanFilter(dim_x=6, dim_z=3)
        kf.x = np.concatenate([np.asarray(position, dtype=np.float64), np.zeros(3)])[:, None]
        kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
        kf.P = np.diag([meas_std**2] * 3 + [init_vel_std**2] * 3)
        kf.R = np.eye(3) * meas_std**2
        kf.inv = _inverse_3x3  # filterpy's documented hook; np.linalg.inv's overhead was a third of update()
        self.kf = kf
        self.meas_std = meas_std
        self.accel_std = accel_std

    def predict(self, dt: float) -> None:
        self.kf.F, self.kf.Q = _cv_matrices_3d(dt, self.accel_std)
        self.kf.predict()

    def update(self, position: np.ndarray) -> None:
        self.kf.update(np.asarray(position, dtype=np.float64)[:, None])

    @property
    def position(self) -> np.ndarray:
        return self.kf.x[:3, 0].copy()

    @property
    def velocity(self) -> np.ndarray:
        return self.kf.x[3:, 0].copy()

    @property
    def covariance(self) -> np.ndarray:
        """(6, 6) state covariance."""
        return self.kf.P.copy()

    @property
    def position_std(self) -> float:
        """sqrt of the mean positional variance, m."""
        return float(np.sqrt(np.trace(self.kf.P[:3, :3]) / 3))


@numba.njit(cache=True, nogil=True)
def _inverse_3x3(S: np.ndarray) -> np.ndarray:
    """S (3, 3) -> (3, 3) inverse by the adjugate (the innovation covariance: symmetric positive definite)."""
    a, b, c = S[0, 0], S[0, 1], S[0, 2]
    d, e, f = S[1, 0], S[1, 1], S[1, 2]
    g, h, k = S[2, 0], S[2, 1], S[2, 2]
    out = np.empty((3, 3))
    out[0, 0], out[0, 1], out[0, 2] = e * k - f * h, c * h - b * k, b * f - c * e
    out[1, 0], out[1, 1], out[1, 2] = f * g - d * k, a * k - c * g, c * d - a * f
    out[2, 0], out[2, 1], out[2, 2] = d * h - e * g, b * g - a * h, a * e - b * d
    det = a * out[0, 0] + b * out[1, 0] + c * out[2, 0]
    for i in range(3):
        for j in range(3):
            out[i, j] /= det
    return out


class JointFilter:
    """Independent constant-velocity filters for N joints (compiled kernels over the joints); the three
    axes of a joint share one 2x2 covariance [[p_pp, p_pv], [p_pv, p_vv]] (same noise model on every axis).

    position (N, 3), velocity (N, 3), p_pp / p_pv / p_vv (N,); valid (N,) False until first observed.
    The arrays are updated in place.
    """

    def __init__(self, num_joints: int, meas_std: float = 0.03, accel_std: float = 15.0, init_vel_std: float = 1.0):
        self.position = np.zeros((num_joints, 3))
        self.velocity = np.zeros((num_joints, 3))
        self.p_pp = np.full(num_joints, 1e6)
        self.p_pv = np.zeros(num_joints)
        self.p_vv = np.full(num_joints, init_vel_std**2)
        self.valid = np.zeros(num_joints, dtype=bool)
        self.meas_std = meas_std
        self.accel_std = accel_std
        self.init_vel_std = init_vel_std

    @property
    def cov(self) -> np.ndarray:
        """(N, 2, 2) per-joint [position, velocity] covariance of one axis."""
        return np.stack([np.stack([self.p_pp, self.p_pv], -1), np.stack([self.p_pv, self.p_vv], -1)], -2)

    def predict(self, dt: float) -> None:
        _, Q = _cv_matrices(dt, self.accel_std)
        _joint_predict(self.position, self.velocity, self.p_pp, self.p_pv, self.p_vv, float(dt), float(Q[0, 0]), float(Q[0, 1]), float(Q[1, 1]))

    def update(self, points: np.ndarray, confidence: np.ndarray) -> np.ndarray:
        """points (N, 3) m, NaN where unobserved; confidence (N,) in (0, 1], 0 where unobserved
        -> (N,) bool, the joints observed (and so updated)."""
        observed = np.empty(len(self.valid), dtype=bool)
        _joint_update(np.asarray(points, dtype=np.float64), np.asarray(confidence, dtype=np.float64), self.position,
                      self.velocity, self.p_pp, self.p_pv, self.p_vv, self.valid, float(self.meas_std**2), float(self.init_vel_std**2), observed)
        return observed

    def predicted(self, dt: float) -> np.ndarray:
        """(N, 3) positions dt seconds ahead without changing the state."""
        return self.position + self.velocity * dt


@numba.njit(cache=True, nogil=True)
def _joint_predict(position, velocity, p_pp, p_pv, p_vv, dt, q_pp, q_pv, q_vv):
    """In place: position, velocity (N, 3) m, m/s and covariance entries (N,) advanced by dt s
    (F P F^T + Q with F = [[1, dt], [0, 1]], written out per element)."""
    for j in range(position.shape[0]):
        for k in range(3):
            position[j, k] = position[j, k] + velocity[j, k] * dt
        p_pp[j] = p_pp[j] + 2 * dt * p_pv[j] + dt * dt * p_vv[j] + q_pp
        p_pv[j] = p_pv[j] + dt * p_vv[j] + q_pv
        p_vv[j] = p_vv[j] + q_vv


@numba.njit(cache=True, nogil=True)
def _joint_update(points, confidence, position, velocity, p_pp, p_pv, p_vv, valid, meas_var, init_vel_var, observed):
    """In place: the filters of points (N, 3) m (NaN unobserved), confidence (N,) (0 unobserved)
    -> observed (N,) bool. A valid joint gets the Kalman update with measurement variance
    meas_var / max(conf, 1e-3); a first observation sets the joint (velocity 0, variances
    meas_var and init_vel_var) and makes it valid."""
    for j in range(points.shape[0]):
        obs = np.isfinite(points[j, 0]) and confidence[j] > 0
        observed[j] = obs
        if not obs:
            continue
        if valid[j]:
            s = p_pp[j] + meas_var / max(confidence[j], 1e-3)
            k_p = p_pp[j] / s
            k_v = p_pv[j] / s
            for k in range(3):
                innov = points[j, k] - position[j, k]
                position[j, k] += k_p * innov
                velocity[j, k] += k_v * innov
            p_vv[j] -= k_v * p_pv[j]
            p_pv[j] *= 1 - k_p
            p_pp[j] *= 1 - k_p
        else:
            for k in range(3):
                position[j, k] = points[j, k]
                velocity[j, k] = 0.0
            p_pp[j] = meas_var
            p_pv[j] = 0.0
            p_vv[j] = init_vel_var
            valid[j] = True
