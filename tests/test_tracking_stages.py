"""Tracker in two stages (associate, update) and the batched filters behind its per-frame update.

The root filter (filterpy) is checked to learn a constant velocity, the batched joint filters
against one filter per person, and the engine's stage timing with the real tracker.
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from streamcap.engine.metrics import now_ns
from streamcap.engine.pipeline import Pipeline, SourceItem
from streamcap.engine.stages import TriangulatedPassThrough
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


def test_batched_joint_filters_equal_one_filter_per_person(rng):
    N, B = 12, 3
    single = [JointFilter(N) for _ in range(B)]
    batched = [JointFilter(N) for _ in range(B)]
    for step in range(20):
        dt = float(rng.uniform(0.02, 0.05))
        for f in single:
            f.predict(dt)
        pos, valid = JointFilter.predict_many(batched, dt)
        np.testing.assert_allclose(pos, np.stack([f.position for f in single]), rtol=1e-12, atol=1e-15)
        np.testing.assert_array_equal(valid, np.stack([f.valid for f in single]))
        points = rng.normal(0, 1, (B, N, 3))
        conf = rng.uniform(0.1, 1.0, (B, N))
        points[rng.random((B, N)) < 0.3] = np.nan  # joints appear late and drop out
        conf[np.isnan(points[..., 0])] = 0.0
        obs_single = np.stack([f.update(p, c) for f, p, c in zip(single, points, conf)])
        obs_batched = JointFilter.update_many(batched, points, conf)
        np.testing.assert_array_equal(obs_batched, obs_single)
        for a, b in zip(single, batched):
            for name in ("position", "velocity", "p_pp", "p_pv", "p_vv", "valid"):
                np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=1e-12, atol=1e-15, err_msg=name)


def test_joint_filters_with_different_noise_are_not_batched():
    with pytest.raises(ValueError, match="meas_std"):
        JointFilter.update_many([JointFilter(3), JointFilter(3, meas_std=0.1)], np.zeros((2, 3, 3)), np.ones((2, 3)))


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
