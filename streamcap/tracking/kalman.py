"""Constant-velocity Kalman filters of a person: root (filterpy) and every joint (batched numpy).

State x = [position (3), velocity (3)]; process noise is white acceleration of standard
deviation `accel_std` (m/s^2); measurement noise `meas_std` (m) is divided by sqrt(confidence).
"""

from __future__ import annotations

from functools import lru_cache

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


class JointFilter:
    """Independent constant-velocity filters for N joints, vectorised; the three axes of a joint share
    one 2x2 covariance [[p_pp, p_pv], [p_pv, p_vv]] (same noise model on every axis).

    position (N, 3), velocity (N, 3), p_pp / p_pv / p_vv (N,); valid (N,) False until first observed.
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
        self.position = self.position + self.velocity * dt
        # F P F^T with F = [[1, dt], [0, 1]], written out per element
        self.p_pp = self.p_pp + 2 * dt * self.p_pv + dt * dt * self.p_vv + Q[0, 0]
        self.p_pv = self.p_pv + dt * self.p_vv + Q[0, 1]
        self.p_vv = self.p_vv + Q[1, 1]

    def update(self, points: np.ndarray, confidence: np.ndarray) -> np.ndarray:
        """points (N, 3) m, NaN where unobserved; confidence (N,) in (0, 1], 0 where unobserved
        -> (N,) bool, the joints observed (and so updated)."""
        obs = np.isfinite(points[:, 0]) & (confidence > 0)
        upd = obs & self.valid
        # masked rather than gathered: a gain of exactly 0 leaves the other rows bit-for-bit unchanged,
        # and whole-array ops beat index gathers/scatters at these sizes
        s = self.p_pp + self.meas_std**2 / np.maximum(confidence, 1e-3)
        k_p = np.where(upd, self.p_pp / s, 0.0)
        k_v = np.where(upd, self.p_pv / s, 0.0)
        innov = np.where(upd[:, None], points - self.position, 0.0)
        self.position += k_p[:, None] * innov
        self.velocity += k_v[:, None] * innov
        self.p_vv -= k_v * self.p_pv
        self.p_pv *= 1 - k_p
        self.p_pp *= 1 - k_p
        new = np.flatnonzero(obs & ~self.valid)
        if new.size:
            self.position[new] = points[new]
            self.velocity[new] = 0.0
            self.p_pp[new] = self.meas_std**2
            self.p_pv[new] = 0.0
            self.p_vv[new] = self.init_vel_std**2
        self.valid |= obs
        return obs

    @staticmethod
    def _stacked(filters: list[JointFilter]) -> JointFilter:
        """The filters' states as one filter of B * N joints (copies; `_unstack` hands rows back)."""
        first = filters[0]
        if any((f.meas_std, f.accel_std, f.init_vel_std) != (first.meas_std, first.accel_std, first.init_vel_std) for f in filters):
            raise ValueError("JointFilter: filters updated together must share meas_std, accel_std and init_vel_std")
        bank = JointFilter(0, first.meas_std, first.accel_std, first.init_vel_std)
        for name in ("position", "velocity", "p_pp", "p_pv", "p_vv", "valid"):
            setattr(bank, name, np.concatenate([getattr(f, name) for f in filters]))
        return bank

    def _unstack(self, filters: list[JointFilter]) -> None:
        """Give each filter its rows of this bank back (views of the bank's arrays, disjoint per filter)."""
        B = len(filters)
        for name in ("position", "velocity", "p_pp", "p_pv", "p_vv", "valid"):
            rows = getattr(self, name).reshape((B, -1) + getattr(self, name).shape[1:])
            for f, r in zip(filters, rows):
                setattr(f, name, r)

    @staticmethod
    def predict_many(filters: list[JointFilter], dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Predict B filters of N joints each at once (the same numbers as each one's predict)
        -> (position (B, N, 3), valid (B, N)) after the prediction."""
        if len(filters) == 1:  # nothing to batch: skip the copies
            filters[0].predict(dt)
            return filters[0].position[None], filters[0].valid[None]
        bank = JointFilter._stacked(filters)
        bank.predict(dt)
        bank._unstack(filters)
        B = len(filters)
        return bank.position.reshape(B, -1, 3), bank.valid.reshape(B, -1)

    @staticmethod
    def update_many(filters: list[JointFilter], points: np.ndarray, confidence: np.ndarray) -> np.ndarray:
        """Update B filters of N joints each at once: points (B, N, 3), confidence (B, N) ->
        (B, N) observed, the same numbers as each filter's update (one pass instead of B, whose
        per-call numpy overhead dominated with several people)."""
        if len(filters) == 1:  # nothing to batch: skip the copies
            return filters[0].update(points[0], confidence[0])[None]
        bank = JointFilter._stacked(filters)
        obs = bank.update(points.reshape(-1, 3), confidence.reshape(-1))
        bank._unstack(filters)
        return obs.reshape(len(filters), -1)

    def predicted(self, dt: float) -> np.ndarray:
        """(N, 3) positions dt seconds ahead without changing the state."""
        return self.position + self.velocity * dt
