"""The asyncio pipeline with stand-in stages: ordering, policies, timings, shutdown, failures."""

from __future__ import annotations

import asyncio
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import wait_until

from streamcap.engine.pipeline import Pipeline
from streamcap.engine.stages import TriangulatedPassThrough
from streamcap.results import FitStatus, SourceItem, now_ns
from streamcap.frames import MultiViewFrame


class ListSource:
    """Frames 0..n-1, optionally one every `interval_s` (a live camera rig)."""

    def __init__(self, n: int, interval_s: float = 0.0):
        self.n, self.interval_s = n, interval_s

    def __aiter__(self):
        return self._gen()

    async def _gen(self):
        for i in range(self.n):
            if self.interval_s:
                await asyncio.sleep(self.interval_s)
            yield SourceItem(MultiViewFrame(index=i, timestamp_ns=i * 33_000_000, views={"cam": []}), received_ns=now_ns())


class CountingTracker:
    """One confirmed person whose keypoints encode the frame index; records the thread it ran on."""

    def __init__(self, delay_s: float = 0.0):
        self.delay_s = delay_s
        self.seen: list[int] = []
        self.threads: set[int] = set()

    def step(self, frame):
        self.threads.add(threading.get_ident())
        if self.delay_s:
            time.sleep(self.delay_s)
        self.seen.append(frame.index)
        kp = np.zeros((135, 4))
        kp[:, 0] = frame.index
        kp[:, 3] = 1
        return [SimpleNamespace(track_id=7, status="confirmed", detections={"cam": 0}, keypoints3d=kp),
                SimpleNamespace(track_id=8, status="tentative", detections={}, keypoints3d=kp)]


class MemorySink:
    def __init__(self, fail_on_write: bool = False):
        self.results, self.stats_calls, self.closed = [], 0, False
        self.fail_on_write = fail_on_write

    def write(self, result):
        if self.fail_on_write:
            raise OSError("disk full")
        self.results.append(result)

    def write_stats(self, metrics, queues):
        self.stats_calls += 1

    def close(self):
        self.closed = True


def run(pipeline):
    return asyncio.run(pipeline.run())


def test_replay_processes_every_frame_in_order_with_timings():
    sink, tracker = MemorySink(), CountingTracker()
    m = run(Pipeline(ListSource(40), tracker, TriangulatedPassThrough(), [sink], policy="replay", queue_size=2, stats_every=10,
                     stats_interval_s=3600))
    assert [r.frame.index for r in sink.results] == list(range(40))
    assert [r.sequence for r in sink.results] == list(range(40))
    assert m.frames_in == m.frames_out == 40 and not m.dropped
    # only the confirmed track becomes a body, passed through as triangulated keypoints
    assert all([p.track_id for p in r.people] == [7] for r in sink.results)
    assert all(r.people[0].status is FitStatus.TRIANGULATED and r.people[0].keypoints3d[0, 0] == r.frame.index for r in sink.results)
    r = sink.results[-1]
    assert set(r.timing.stage_ms) == {"sync", "track", "fit", "publish"}
    assert set(r.timing.queue_depth) == {"track", "fit", "publish"}
    assert r.timing.end_to_end_ms > 0
    assert sink.closed and sink.stats_calls == 40 // 10 + 1  # every 10 frames + the final one
    assert len(tracker.threads) == 1  # the tracker's state is touched by one worker thread


def test_live_policy_drops_oldest_pending_and_counts_it():
    sink = MemorySink()
    tracker = CountingTracker(delay_s=0.02)  # 50 frames/s of work, 200 frames/s arriving
    m = run(Pipeline(ListSource(60, interval_s=0.005), tracker, TriangulatedPassThrough(), [sink], policy="live", queue_size=2))
    processed = [r.frame.index for r in sink.results]
    assert m.dropped["live_queue_full"] > 0
    assert m.frames_out + sum(m.dropped.values()) == m.frames_in == 60
    assert processed == sorted(processed) and processed[-1] == 59  # the newest frame is never the one dropped
    assert max(r.timing.queue_depth["track"] for r in sink.results) <= 2


def test_stop_request_finishes_inflight_frames_and_closes_sinks():
    sink = MemorySink()

    async def main():
        p = Pipeline(ListSource(10_000, interval_s=0.001), CountingTracker(), TriangulatedPassThrough(), [sink], policy="replay")
        task = asyncio.create_task(p.run())
        for _ in range(500):  # stop once frames flow (a fixed sleep races a slow start on a loaded machine)
            await asyncio.sleep(0.01)
            if p.metrics.frames_out:
                break
        p.request_stop()
        return await asyncio.wait_for(task, 5)

    m = asyncio.run(main())
    assert 0 < m.frames_out < 10_000 and m.frames_out == m.frames_in
    assert sink.closed


def test_max_frames():
    sink = MemorySink()
    m = run(Pipeline(ListSource(100), CountingTracker(), TriangulatedPassThrough(), [sink], max_frames=12))
    assert m.frames_out == 12 and len(sink.results) == 12


def test_a_frame_that_breaks_the_tracker_is_counted_and_skipped_and_the_session_goes_on():
    class Broken(CountingTracker):
        def step(self, frame):
            if frame.index in (5, 9):
                raise RuntimeError("tracker exploded")
            return super().step(frame)

    sink = MemorySink()
    m = asyncio.run(asyncio.wait_for(Pipeline(ListSource(20), Broken(), TriangulatedPassThrough(), [sink]).run(), 10))
    assert m.rejected["stage_error:track"] == 2 and m.frames_out == 20
    assert [len(r.people) for r in sink.results if r.frame.index in (5, 9)] == [0, 0]
    assert all(len(r.people) == 1 for r in sink.results if r.frame.index not in (5, 9))
    assert sink.closed


def test_a_frame_that_breaks_the_fitter_goes_out_triangulated_and_is_counted():
    class BrokenFitter:
        def fit(self, people, frame, max_births=None):
            if frame.index == 3:
                raise FloatingPointError("solver diverged into an exception")
            return TriangulatedPassThrough().fit(people, frame)

    sink = MemorySink()
    m = asyncio.run(asyncio.wait_for(Pipeline(ListSource(8), CountingTracker(), BrokenFitter(), [sink]).run(), 10))
    assert m.rejected["stage_error:fit"] == 1 and m.frames_out == 8
    third = next(r for r in sink.results if r.frame.index == 3)
    assert [p.status for p in third.people] == [FitStatus.TRIANGULATED] and third.people[0].keypoints3d[0, 0] == 3


def test_a_failing_sink_raises_and_the_others_are_closed():
    bad, good = MemorySink(fail_on_write=True), MemorySink()
    with pytest.raises(OSError, match="disk full"):
        asyncio.run(asyncio.wait_for(Pipeline(ListSource(10), CountingTracker(), TriangulatedPassThrough(), [good, bad]).run(), 10))
    assert good.closed and bad.closed


def test_bad_policy_is_rejected():
    with pytest.raises(ValueError, match="policy"):
        Pipeline(ListSource(1), CountingTracker(), TriangulatedPassThrough(), [], policy="fast")


def test_live_policy_drops_in_front_of_a_slow_fit_stage():
    class SlowFit(TriangulatedPassThrough):
        def fit(self, people, frame, max_births=None):
            time.sleep(0.03)
            return super().fit(people, frame, max_births)

    sink = MemorySink()
    m = run(Pipeline(ListSource(80, interval_s=0.004), CountingTracker(), SlowFit(), [sink], policy="live", queue_size=4))
    assert m.dropped["live_queue_full:fit"] > 0  # the tracker keeps up; frames are dropped where the work piles up
    assert m.frames_out + sum(m.dropped.values()) == 80
    assert max(r.timing.queue_depth["fit"] for r in sink.results) <= 2  # live_stage_slots
    assert [r.frame.index for r in sink.results][-1] == 79


@pytest.mark.parametrize("slots", [1, 2])
def test_live_stage_slots_absorb_one_slow_frame(slots):
    """Frame 0's fit is slow (a birth): it holds until frames 1 and 2 have reached the fit stage's
    queue. With 2 slots both wait and nothing is lost; with 1 the newer frame replaces the older,
    counted. (Waits on the queue's state, not on the clock.)"""
    pipeline = None

    class FirstFitHolds(TriangulatedPassThrough):
        def fit(self, people, frame, max_births=None):
            if frame.index == 0:
                wait_until(lambda: pipeline.queue_depths()["fit"][0] == 2 if slots == 2 else
                           pipeline.metrics.dropped["live_queue_full:fit"] == 1, "frames 1 and 2 never reached the fit stage")
            return super().fit(people, frame, max_births)

    sink = MemorySink()
    pipeline = Pipeline(ListSource(3), CountingTracker(), FirstFitHolds(), [sink], policy="live", queue_size=4,
                        live_stage_slots=slots)
    m = run(pipeline)
    assert [r.frame.index for r in sink.results] == ([0, 1, 2] if slots == 2 else [0, 2])
    assert m.dropped["live_queue_full:fit"] == (0 if slots == 2 else 1)


def test_live_stage_slots_must_be_positive():
    with pytest.raises(ValueError, match="live_stage_slots"):
        Pipeline(ListSource(1), CountingTracker(), TriangulatedPassThrough(), [], policy="live", live_stage_slots=0)
