"""Tracker in two stages (associate, update), its compiled kernels and the filters behind its per-frame update.

The root filter (filterpy) is checked to learn a constant velocity, the joint filter's kernels
against its equations in numpy, and the engine's stage timing with the real tracker.
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from streamcap.engine.pipeline import Pipeline
from streamcap.engine.stages import TriangulatedPassThrough
from streamcap.results import SourceItem, now_ns
from streamcap.tracking import JointFilter, RootFilter, Tracker
from tests.engine_scene import capture
from tests.test_tracking import person, render, ring_rig


def test_root_filter_learns_constant_velocity_and_grows_uncertain_when_unobserved():
    start, velocity, dt = np.array([0.5, -1.0, 0.9]), np.array([1.2, 0.3, 0.0]), 1 / 30
    root = RootFilter(start)
    for step in range(1, 61):
        root.predict(dt)
        root.update(start + velocity * step * dt)
    np.testing.assert_allclose(root.velocity, velocity, atol=1e-2)
    np.testing.assert_allclose(root.position, start + velocity * 60 * dt, atol=1e-3)
    stds = []
    for _ in range(5):  # prediction only: the position keeps moving and its uncertainty grows
        root.predict(dt)
        stds.append(root.position_std)
    assert np.all(np.diff(stds) > 0)
    np.testing.assert_allclose(root.position, start + velocity * 65 * dt, atol=1e-3)
    assert root.covariance.shape == (6, 6) and np.allclose(root.covariance, root.covariance.T)


class ReferenceJointFilter:
    """The joint filter's equations in plain numpy, one array op per equation (JointFilter's kernels must match)."""

    def __init__(self, n: int, meas_std: float = 0.03, accel_std: float = 15.0, init_vel_std: float = 1.0):
        self.position, self.velocity = np.zeros((n, 3)), np.zeros((n, 3))
        self.p_pp, self.p_pv, self.p_vv = np.full(n, 1e6), np.zeros(n), np.full(n, init_vel_std**2)
        self.valid = np.zeros(n, dtype=bool)
        self.meas_std, self.accel_std, self.init_vel_std = meas_std, accel_std, init_vel_std

    def predict(self, dt: float) -> None:
        q = self.accel_std**2
        self.position = self.position + self.velocity * dt
        self.p_pp = self.p_pp + 2 * dt * self.p_pv + dt * dt * self.p_vv + q * dt**4 / 4
        self.p_pv = self.p_pv + dt * self.p_vv + q * dt**3 / 2
        self.p_vv = self.p_vv + q * dt**2

    def update(self, points: np.ndarray, conf: np.ndarray) -> np.ndarray:
        obs = np.isfinite(points[:, 0]) & (conf > 0)
        upd = obs & self.valid
        s = self.p_pp + self.meas_std**2 / np.maximum(conf, 1e-3)
        k_p, k_v = np.where(upd, self.p_pp / s, 0.0), np.where(upd, self.p_pv / s, 0.0)
        innov = np.where(upd[:, None], points - self.position, 0.0)
        self.position = self.position + k_p[:, None] * innov
        self.velocity = self.velocity + k_v[:, None] * innov
        self.p_vv = self.p_vv - k_v * self.p_pv
        self.p_pv, self.p_pp = self.p_pv * (1 - k_p), self.p_pp * (1 - k_p)
        new = obs & ~self.valid
        self.position[new], self.velocity[new] = points[new], 0.0
        self.p_pp[new], self.p_pv[new], self.p_vv[new] = self.meas_std**2, 0.0, self.init_vel_std**2
        self.valid = self.valid | obs
        return obs


def test_joint_filter_kernels_equal_the_numpy_equations(rng):
    N = 40
    kernel, reference = JointFilter(N, meas_std=0.05), ReferenceJointFilter(N, meas_std=0.05)
    for step in range(30):
        dt = float(rng.uniform(0.02, 0.05))
        kernel.predict(dt)
        reference.predict(dt)
        points = rng.normal(0, 1, (N, 3))
        conf = rng.uniform(0.0005, 1.0, N)  # some below the 1e-3 floor of the measurement weight
        points[rng.random(N) < 0.3] = np.nan  # joints appear late and drop out
        conf[rng.random(N) < 0.1] = 0.0
        np.testing.assert_array_equal(kernel.update(points, conf), reference.update(points, conf))
        for name in ("position", "velocity", "p_pp", "p_pv", "p_vv", "valid"):
            np.testing.assert_allclose(getattr(kernel, name), getattr(reference, name), rtol=1e-12, atol=1e-15, err_msg=name)
    assert kernel.valid.sum() > N // 2 and np.abs(kernel.velocity).max() > 0  # joints were tracked, not only born


def test_associate_then_update_is_step(rng):
    rig = ring_rig(4)
    frames = []
    for f in range(25):
        a, b = person((-0.6 + 0.04 * f, 0.0)), person((0.6 - 0.04 * f, 0.3), scale=0.9)
        frames.append(render(rig, f, [a, b], rng))
    one, two = Tracker(rig), Tracker(rig)
    for frame in frames:
        assoc = two.associate(frame)
        r1, r2 = one.step(frame), two.update(frame, assoc)
        assert [(p.track_id, p.status, p.detections) for p in r1] == [(p.track_id, p.status, p.detections) for p in r2]
        for p, q in zip(r1, r2):
            np.testing.assert_array_equal(p.keypoints3d, q.keypoints3d)
        assert r1.unassigned == r2.unassigned
    assert len(r2.confirmed) == 2


def _kernel_signatures() -> dict[str, int]:
    """Compiled signatures of every numba kernel behind a tracker step (helpers inlined into kernels have none)."""
    from numba.core.registry import CPUDispatcher

    from streamcap.association import affinity, associator, matching
    from streamcap.cameras import triangulation
    from streamcap.tracking import kalman, tracker

    return {f"{m.__name__}.{name}": len(obj.signatures) for m in (affinity, associator, matching, triangulation, kalman, tracker)
            for name, obj in vars(m).items() if isinstance(obj, CPUDispatcher) and obj.targetoptions.get("inline") != "always"}


def test_tracker_construction_compiles_every_kernel_its_steps_use(rng):
    from streamcap.studio import render_scene

    capture = render_scene("crossing", num_people=2, num_views=4, num_frames=40, seed=2)
    tracker = Tracker(capture.rig)
    before = _kernel_signatures()
    assert all(before.values()) and len(before) >= 10, before  # all compiled (or loaded from the cache) already
    results = [tracker.step(f) for f in capture.frames]
    assert len(results[-1].confirmed) == 2  # births, updates, predictions and validation all ran
    assert _kernel_signatures() == before  # no compilation (seconds) while stepping


def test_update_needs_the_association_of_the_same_frame(rng):
    rig = ring_rig(3)
    f0, f1 = (render(rig, i, [person((0.0, 0.0))], rng) for i in range(2))
    tracker = Tracker(rig)
    with pytest.raises(RuntimeError, match="frame 0"):
        tracker.update(f0, tracker.associator.associate(f0, []))
    assoc = tracker.associate(f0)
    with pytest.raises(RuntimeError, match="never passed to update"):
        tracker.associate(f1)
    with pytest.raises(RuntimeError, match="frame 1"):
        tracker.update(f1, assoc)
    tracker.update(f0, assoc)
    tracker.step(f1)


class _Frames:
    def __init__(self, frames):
        self.frames = frames

    def __aiter__(self):
        return self._gen()

    async def _gen(self):
        for f in self.frames:
            yield SourceItem(frame=f, received_ns=now_ns())


class _Sink:
    def __init__(self):
        self.results = []

    def write(self, result):
        self.results.append(result)

    def write_stats(self, metrics, queues):
        pass

    def close(self):
        pass


def test_engine_reports_associate_and_track_stages_with_the_real_tracker():
    rig, frames = capture(num_frames=12, num_views=4)
    sink = _Sink()
    asyncio.run(Pipeline(_Frames(frames), Tracker(rig), TriangulatedPassThrough(), [sink], policy="replay").run())
    assert len(sink.results) == 12
    for r in sink.results:
        assert list(r.timing.stage_ms)[:3] == ["sync", "associate", "track"]  # pipeline order
        assert r.timing.stage_ms["associate"] > 0 and r.timing.stage_ms["track"] > 0
    assert any(r.people for r in sink.results)  # the two halves together still track people
