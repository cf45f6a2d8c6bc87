"""The live policy's birth budget: a person new to the fitter is fitted only in a frame the fit
stage has slack for (it was idle when the frame reached it, no newer frame waits); otherwise the
person goes out triangulated and is fitted in a later frame. Replay fits every birth at once."""

from __future__ import annotations

import asyncio
import json
import threading
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import load_tool, shared_path, wait_until

from streamcap.engine.config import FitConfig
from streamcap.engine.pipeline import LIVE_BIRTH_MAX_WAIT_FRAMES, Pipeline
from streamcap.engine.stages import TriangulatedPassThrough, create_fitter, create_tracker
from streamcap.frames import MultiViewFrame
from streamcap.io.convert import frame_from_proto, rig_from_proto
from streamcap.io.recording import TOPIC_INPUT_FRAMES, RecordingReader
from streamcap.results import FitStatus, SourceItem, is_published, now_ns

DEMO = Path(__file__).resolve().parents[1] / "recordings" / "demo.mcap"
DEADLINE_S = 120.0


class CollectingSink:
    def __init__(self):
        self.results = []
        self.published = {}  # frame index -> threading.Event, set once the frame went out

    def write(self, result):
        self.results.append(result)
        self.published.setdefault(result.frame.index, threading.Event()).set()

    def write_stats(self, metrics, queues):
        pass

    def close(self):
        pass

    def wait_published(self, index: int) -> bool:
        return self.published.setdefault(index, threading.Event()).wait(DEADLINE_S)


class GatedSource:
    """The frames in order, stamped at their take's rate, frame i handed over once gates[i]()
    (a blocking wait, run off the event loop) returns True."""

    def __init__(self, frames, gates):
        self.frames, self.gates = frames, gates

    def __aiter__(self):
        return self._gen()

    async def _gen(self):
        for i, frame in enumerate(self.frames):
            if i in self.gates:
                assert await asyncio.to_thread(self.gates[i]), f"frame {i}: the pipeline never got where the test waits"
            yield SourceItem(frame, received_ns=now_ns())


class BudgetRecorder:
    """A fitter (the real one, or the pass-through) and what the pipeline allowed it per frame;
    `hold(i)` keeps frame i's fit from starting until the returned wait is over."""

    def __init__(self, inner):
        self.inner = inner
        self.allowed: dict[int, int | None] = {}
        self.started: dict[int, threading.Event] = {}
        self.holds: dict[int, object] = {}

    def started_event(self, index: int) -> threading.Event:
        return self.started.setdefault(index, threading.Event())

    def fit(self, people, frame, max_births=None):
        self.allowed[frame.index] = max_births
        self.started_event(frame.index).set()
        if frame.index in self.holds:
            self.holds[frame.index]()
        return self.inner.fit(people, frame, max_births)


def test_a_newborn_waits_while_the_fit_stage_has_a_backlog_and_is_fitted_when_it_has_slack():
    """The demo take (2 people x 8 views) through the real tracker and fitter, live policy, one
    birth per frame. Frame 0 (stage idle): one of the two new people is fitted, the other goes out
    triangulated (the count). Frame 1 reaches the fit stage while frame 0's birth is still being
    fitted (a backlog): no birth, the waiting person stays triangulated. Frame 2 arrives after
    frame 1 went out (slack): it is born. Nothing is dropped."""
    with RecordingReader(DEMO) as reader:
        rig = rig_from_proto(reader.session_info().rig)
        frames = [frame_from_proto(m.message) for m in reader.messages(TOPIC_INPUT_FRAMES)][:6]
    fitter, _ = create_fitter(FitConfig(), rig=rig)
    fit = BudgetRecorder(fitter)
    sink = CollectingSink()
    pipeline = None
    # frame 0's fit starts only once frame 1 waits in the fit stage's queue: frame 1 meets a busy stage
    fit.holds[0] = lambda: wait_until(lambda: pipeline.queue_depths()["fit"][0] == 1, "frame 1 never reached the fit queue")
    gates = {1: lambda: fit.started_event(0).wait(DEADLINE_S)}
    gates.update({i: (lambda i=i: sink.wait_published(i - 1)) for i in range(2, len(frames))})
    pipeline = Pipeline(GatedSource(frames, gates), create_tracker(rig), fit, [sink], policy="live",
                        live_births_per_frame=1)
    m = asyncio.run(asyncio.wait_for(pipeline.run(), DEADLINE_S))

    assert not m.dropped and [r.frame.index for r in sink.results] == list(range(len(frames)))
    assert fit.allowed == {0: 1, 1: 0, **{i: 1 for i in range(2, len(frames))}}
    for r in sink.results:  # fitted or passed through, the people go out in the tracker's order
        assert [p.track_id for p in r.people] == [t.track_id for t in r.tracked if is_published(t)]
    status = [{p.track_id: p.status for p in r.people} for r in sink.results]
    assert len(status[0]) == 2 and sorted(status[0].values()) == sorted([FitStatus.FITTED, FitStatus.TRIANGULATED])
    waiting = next(t for t, s in status[0].items() if s is FitStatus.TRIANGULATED)
    assert status[1][waiting] is FitStatus.TRIANGULATED and set(status[1].values()) == {FitStatus.FITTED, FitStatus.TRIANGULATED}
    assert all(set(s.values()) == {FitStatus.FITTED} and set(s) == set(status[0]) for s in status[2:])
    born = next(p for p in sink.results[2].people if p.track_id == waiting)
    assert born.params and born.joints3d is not None
    # while it waited it went out as its triangulation: the tracker's keypoints, no body-model parameters
    passed = next(p for p in sink.results[1].people if p.track_id == waiting)
    tracked = next(p for p in sink.results[1].tracked if p.track_id == waiting)
    assert not passed.params and np.array_equal(passed.keypoints3d, np.asarray(tracked.keypoints3d, dtype=np.float64))


class OnePersonTracker:
    """One confirmed person per frame (the fit budget, not the tracking, is under test)."""

    def step(self, frame):
        kp = np.zeros((135, 4))
        kp[:, 3] = 1
        return [SimpleNamespace(track_id=1, status="confirmed", detections={"cam": 0}, keypoints3d=kp)]


class ListSource:
    def __init__(self, n, gate=None):
        self.n, self.gate = n, gate

    def __aiter__(self):
        return self._gen()

    async def _gen(self):
        for i in range(self.n):
            if self.gate is not None and i:
                assert await asyncio.to_thread(self.gate, i), f"frame {i}: the fit of frame {i - 1} never started"
            yield SourceItem(MultiViewFrame(index=i, timestamp_ns=i * 33_333_333, views={"cam": []}), received_ns=now_ns())


def test_a_fit_stage_never_idle_still_allows_a_birth_after_the_wait_bound():
    """Every frame reaches the fit stage while the previous one is being fitted: births are held
    back, but not for longer than LIVE_BIRTH_MAX_WAIT_FRAMES frames in a row."""
    n = 2 * LIVE_BIRTH_MAX_WAIT_FRAMES + 4
    fit = BudgetRecorder(TriangulatedPassThrough())
    pipeline = None
    for i in range(n - 1):  # frame i's fit waits until frame i + 1 is in the queue: the stage is never idle
        fit.holds[i] = lambda i=i: wait_until(lambda: pipeline.queue_depths()["fit"][0] == 1,
                                               f"frame {i + 1} never reached the fit queue")
    # slots for every frame: on a busy machine the publish thread can fall behind these instant fits
    # (the fit queue still never holds more than the one frame handed over once the fit before started)
    pipeline = Pipeline(ListSource(n, gate=lambda i: fit.started_event(i - 1).wait(DEADLINE_S)), OnePersonTracker(), fit,
                        [CollectingSink()], policy="live", live_births_per_frame=2, live_stage_slots=n)
    m = asyncio.run(asyncio.wait_for(pipeline.run(), DEADLINE_S))
    assert m.frames_out == n and not m.dropped
    allowed = [fit.allowed[i] for i in range(n)]
    k = LIVE_BIRTH_MAX_WAIT_FRAMES
    assert allowed == [2] + ([0] * k + [2]) * 2 + [0] * (n - 2 * k - 3)


@pytest.mark.parametrize("policy, per_frame, expected", [("replay", 1, None), ("live", 0, None), ("live", 3, 3)])
def test_the_budget_is_the_live_policys_only(policy, per_frame, expected):
    """Replay (and live with live_births_per_frame = 0) fits every birth in its first frame; live
    with slack allows live_births_per_frame."""
    fit = BudgetRecorder(TriangulatedPassThrough())
    sink = CollectingSink()
    gate = (lambda i: sink.wait_published(i - 1))  # every frame after the previous went out: slack
    m = asyncio.run(asyncio.wait_for(Pipeline(ListSource(5, gate=gate), OnePersonTracker(), fit, [sink], policy=policy,
                                              live_births_per_frame=per_frame).run(), DEADLINE_S))
    assert m.frames_out == 5 and fit.allowed == dict.fromkeys(range(5), expected)


def test_a_negative_birth_budget_is_rejected():
    with pytest.raises(ValueError, match="live_births_per_frame"):
        Pipeline(ListSource(1), OnePersonTracker(), TriangulatedPassThrough(), [], policy="live", live_births_per_frame=-1)


def _live_take(stages_per_frame: int, n: int = 10):
    """The demo take's first n frames through the real tracker and fitter, live policy, one birth
    per frame, each frame handed over once the previous one went out (the fit stage has slack
    every frame) -> the published people per frame, {track id: PersonFit}."""
    with RecordingReader(DEMO) as reader:
        rig = rig_from_proto(reader.session_info().rig)
        frames = [frame_from_proto(m.message) for m in reader.messages(TOPIC_INPUT_FRAMES)][:n]
    fitter, _ = create_fitter(FitConfig(), rig=rig, birth_stages_per_frame=stages_per_frame)
    sink = CollectingSink()
    gates = {i: (lambda i=i: sink.wait_published(i - 1)) for i in range(1, n)}
    m = asyncio.run(asyncio.wait_for(Pipeline(GatedSource(frames, gates), create_tracker(rig), fitter, [sink],
                                              policy="live", live_births_per_frame=1).run(), DEADLINE_S))
    assert not m.dropped and [r.frame.index for r in sink.results] == list(range(n))
    return [{p.track_id: p for p in r.people} for r in sink.results]


def _first_fitted(take, track_id: int) -> int:
    return next(i for i, people in enumerate(take) if people[track_id].params)


def test_a_live_birth_split_over_frames_publishes_the_person_every_frame():
    """live_birth_stages_per_frame = 1: a birth runs its 3D alignment, then one annealing stage
    per frame, then its joint solve with the others (five frames), the person going out
    triangulated until the joint solve and fitted from then on; the second new person starts
    once the first is born (one birth at a time). Both are published in every frame, and the
    split birth ends within a few mm of the one-frame birth."""
    split, whole = _live_take(1, n=14), _live_take(0, n=14)
    ids = set(split[0])
    assert len(ids) == 2 and all(set(people) == ids for people in split)
    first, second = sorted(ids, key=lambda t: _first_fitted(split, t))
    assert (_first_fitted(split, first), _first_fitted(split, second)) == (4, 9)
    for t, born in ((first, 4), (second, 9)):
        for i, people in enumerate(split):
            p = people[t]
            if i < born:  # being born: its triangulation, no body-model parameters
                assert p.status is FitStatus.TRIANGULATED and not p.params
            else:
                assert p.status in (FitStatus.FITTED, FitStatus.INCONSISTENT) and p.params and p.joints3d is not None
    # one-frame births: frame 0 and frame 1; from frame 9 on both takes fit both people
    assert [_first_fitted(whole, t) for t in (first, second)] == [0, 1]
    for i in range(10, len(split)):
        for t in ids:
            a, b = split[i][t].keypoints3d[:25, :3], whole[i][t].keypoints3d[:25, :3]
            ok = np.isfinite(a).all(1) & np.isfinite(b).all(1)
            assert np.median(np.linalg.norm(a[ok] - b[ok], axis=1)) < 0.01, f"frame {i}, track {t}"


def test_live_birth_stages_per_frame_at_all_is_the_one_frame_birth():
    """0 and the stage count (3) both run a birth's stages in its first frame: the same output."""
    all_stages, zero = _live_take(3, n=4), _live_take(0, n=4)
    for a, b in zip(all_stages, zero):
        assert set(a) == set(b)
        for t in a:
            assert a[t].status is b[t].status
            np.testing.assert_array_equal(a[t].keypoints3d, b[t].keypoints3d)


def test_a_split_birth_waits_in_a_frame_without_budget():
    """The real tracker and fitter on the demo take, one stage per frame, the budget the live
    pipeline would give: 1, then 0 (no slack) in frame 1, then 1. The first person's birth runs
    its alignment in frame 0, waits in frame 1 (triangulated, nothing run), runs stages 1-3 in
    frames 2-4 and its joint solve in frame 5: fitted from frame 5."""
    with RecordingReader(DEMO) as reader:
        rig = rig_from_proto(reader.session_info().rig)
        frames = [frame_from_proto(m.message) for m in reader.messages(TOPIC_INPUT_FRAMES)][:7]
    fitter, _ = create_fitter(FitConfig(), rig=rig, birth_stages_per_frame=1)
    tracker = create_tracker(rig)
    statuses, progress = [], []
    for frame, budget in zip(frames, [1, 0, 1, 1, 1, 1, 1]):
        people = [p for p in tracker.step(frame) if is_published(p)]  # what the pipeline fits
        fits = fitter.fit(people, frame, budget)
        statuses.append({f.track_id: f.status for f in fits})
        progress.append({t: b.stages_done for t, b in fitter._fitter.births.items()})
    first = next(iter(progress[0]))
    assert [s[first] for s in statuses] == [FitStatus.TRIANGULATED] * 5 + [FitStatus.FITTED] * 2
    assert [p.get(first) for p in progress] == [0, 0, 1, 2, 3, None, None]
    assert all(len(s) == 2 for s in statuses)


def test_a_birth_over_the_budget_costs_no_skeleton_pose():
    """The real tracker and fitter on the demo take, one stage per frame, a budget of one birth:
    while the first person is born and in the frames without budget (0) the second waits, and its
    skeleton pose (the birth's start, a few ms) is computed only in the frame its birth starts."""
    with RecordingReader(DEMO) as reader:
        rig = rig_from_proto(reader.session_info().rig)
        frames = [frame_from_proto(m.message) for m in reader.messages(TOPIC_INPUT_FRAMES)][:9]
    fitter, _ = create_fitter(FitConfig(), rig=rig, birth_stages_per_frame=1)
    tracker = create_tracker(rig)
    inner = fitter._get()
    poses = []  # per frame, how many skeleton poses the fitter computed
    skeleton_pose = inner._init_from_3d

    def counted(kp3d):
        poses[-1] += 1
        return skeleton_pose(kp3d)

    inner._init_from_3d = counted
    statuses = []
    for frame, budget in zip(frames, [1, 1, 1, 1, 1, 0, 0, 1, 1]):
        people = [p for p in tracker.step(frame) if is_published(p)]
        poses.append(0)
        statuses.append([f.status for f in sorted(fitter.fit(people, frame, budget), key=lambda f: f.track_id)])
    assert all(len(s) == 2 for s in statuses)
    # frame 0: the first birth starts; frames 1-6: nothing starts (its stages and joint solve, then no budget);
    # frame 7: the second birth starts
    assert poses == [1, 0, 0, 0, 0, 0, 0, 1, 0]
    assert sorted(statuses[5], key=str) == sorted([FitStatus.FITTED, FitStatus.TRIANGULATED], key=str)


def test_live_births_on_shelf_score_as_births_in_one_frame(tmp_path):
    # real people: the first 60 frames of Shelf through the tracker and fitter in frame order, births
    # split over five frames one at a time (the live defaults) against births in their first frame
    shared_path("shelf-4dassoc")
    out = tmp_path / "births.json"
    assert load_tool("bench_live_births").main(["--frames", "60", "--json", str(out)]) == 0
    one, live = json.loads(out.read_text())["shelf"]
    assert (one["births"], live["births"]) == ("one frame", "live")
    assert "triangulated" not in one["statuses"]
    assert 0 < live["statuses"]["triangulated"] <= 20  # 4 frames per birth, and the second waits for the first
    assert sum(live["statuses"].values()) == sum(one["statuses"].values())  # the same people in the same frames
    a, b = one["metrics"]["reference"], live["metrics"]["reference"]
    for pcp_one, pcp_live in zip(a["pcp_per_actor"], b["pcp_per_actor"]):
        assert pcp_live >= pcp_one - 1.0
    assert b["mpjpe_mm"] <= a["mpjpe_mm"] + 1.0
    assert live["metrics"]["id_switches"] == one["metrics"]["id_switches"] == 0
