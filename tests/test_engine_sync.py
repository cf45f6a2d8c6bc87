"""The live synchroniser: grouping within tolerance, jitter, late/missing/vanished cameras, clock jumps."""

from __future__ import annotations

import numpy as np

from streamcap.engine.sync import CameraMessage, FrameSynchronizer

MS = 1_000_000
CAMS = ["a", "b", "c"]
PERIOD = 33 * MS


def make(**kw) -> FrameSynchronizer:
    args = dict(tolerance_ns=10 * MS, max_wait_ns=60 * MS, jump_ns=2_000 * MS, inactive_after=3)
    args.update(kw)
    return FrameSynchronizer(CAMS, **args)


def msg(cam, ts, arrival=None, payload=None):
    return CameraMessage(cam, ts, ts if arrival is None else arrival, payload if payload is not None else f"{cam}@{ts}")


def test_groups_within_tolerance_despite_jitter_and_arrival_order(rng):
    sync = make()
    emitted = []
    for k in range(50):
        t = 1_000 * MS + k * PERIOD
        jitter = rng.integers(-4 * MS, 4 * MS, size=3)
        order = rng.permutation(3)
        for i in order:
            emitted += sync.push(msg(CAMS[i], int(t + jitter[i]), arrival=t + 5 * MS))
    assert len(emitted) == 50
    assert all(sorted(g.views) == CAMS and not g.missing for g in emitted)
    ts = [g.timestamp_ns for g in emitted]
    assert ts == sorted(ts)
    for g in emitted:  # every payload in a group comes from the same instant
        stamps = [int(p.split("@")[1]) for p in g.views.values()]
        assert max(stamps) - min(stamps) <= 10 * MS
    assert sync.stats.complete == 50 and not sync.stats.dropped


def test_missing_camera_waits_max_wait_then_is_counted_and_becomes_inactive():
    sync = make()
    t0 = 1_000 * MS
    out = sync.push(msg("a", t0)) + sync.push(msg("b", t0))
    assert out == []  # still waiting for c
    assert sync.poll(t0 + 59 * MS) == []
    late = sync.poll(t0 + 61 * MS)
    assert len(late) == 1 and late[0].missing == ["c"]
    assert sync.stats.dropped["missing:c"] == 1
    # after `inactive_after` misses c is no longer waited for: a/b groups go out immediately
    for k in range(1, 6):
        t = t0 + k * PERIOD
        out = sync.push(msg("a", t)) + sync.push(msg("b", t))
        out += sync.poll(t + 61 * MS) if k < 3 else []
        assert len(out) == 1 and out[0].missing == ["c"]
    assert sync.stats.dropped["missing:c"] == 6
    assert "c" not in sync.active_cameras
    # c comes back: active again and waited for
    t = t0 + 6 * PERIOD
    assert sync.push(msg("c", t)) == []
    assert "c" in sync.active_cameras
    out = sync.push(msg("a", t)) + sync.push(msg("b", t))
    assert len(out) == 1 and sorted(out[0].views) == CAMS


def test_late_and_duplicate_messages_are_counted_not_merged():
    sync = make()
    t0 = 1_000 * MS
    g = sync.push(msg("a", t0)) + sync.push(msg("b", t0)) + sync.push(msg("c", t0))
    assert len(g) == 1
    assert sync.push(msg("b", t0 + 2 * MS)) == []  # belongs to an emitted instant
    assert sync.stats.dropped["late:b"] == 1
    t1 = t0 + PERIOD
    sync.push(msg("a", t1))
    sync.push(msg("a", t1 + 1 * MS))
    assert sync.stats.dropped["duplicate:a"] == 1
    out = sync.push(msg("b", t1)) + sync.push(msg("c", t1))
    assert len(out) == 1 and out[0].views["a"] == f"a@{t1}"


def test_unknown_camera_and_garbage_counted():
    sync = make()
    assert sync.push(msg("zz", 5)) == []
    sync.count_garbage("a")
    assert sync.stats.dropped["unknown_camera:other"] == 1 and sync.stats.dropped["garbage:a"] == 1


def test_one_camera_clock_jump_is_dropped_and_counted_others_continue():
    sync = make()
    t0 = 10_000 * MS
    for cam in CAMS:
        sync.push(msg(cam, t0))
    t1 = t0 + PERIOD
    assert sync.push(msg("c", t1 - 5_000 * MS, arrival=t1)) == []  # c's clock jumped back 5 s
    assert sync.stats.dropped["clock_jump:c"] == 1
    out = sync.push(msg("a", t1)) + sync.push(msg("b", t1)) + sync.poll(t1 + 61 * MS)
    assert len(out) == 1 and out[0].missing == ["c"]


def test_all_cameras_jump_restarts_the_synchroniser():
    sync = make()
    t0 = 10_000 * MS
    for cam in CAMS:
        sync.push(msg(cam, t0))
    t1 = 100 * MS  # capture restarted: every clock went back ~10 s
    out = []
    for cam in CAMS:
        out += sync.push(msg(cam, t1, arrival=t0 + PERIOD))
    t2 = t1 + PERIOD
    for cam in CAMS:
        out += sync.push(msg(cam, t2, arrival=t0 + 2 * PERIOD))
    assert [g.timestamp_ns for g in out][-1] == t2
    assert all(sorted(g.views) == CAMS for g in out[-1:])
    assert sync.stats.dropped["clock_jump:a"] >= 1 and sync.stats.dropped["clock_jump:b"] >= 1  # the first two to jump; the restart accepts c


def test_groups_leave_in_timestamp_order_when_a_newer_one_completes_first():
    sync = make()
    t0, t1 = 1_000 * MS, 1_000 * MS + PERIOD
    sync.push(msg("a", t0))
    sync.push(msg("b", t0))
    out = sync.push(msg("a", t1)) + sync.push(msg("b", t1)) + sync.push(msg("c", t1))
    assert [g.timestamp_ns for g in out] == [t0, t1]
    assert out[0].missing == ["c"] and not out[1].missing
    assert np.all(np.diff([g.timestamp_ns for g in out]) > 0)


def run_steady(sync, t0, frames, skip=(), stamp=None):
    """Every camera at every period from t0 (arrival = timestamp); stamp(cam, f, ts) may restamp."""
    out = []
    for f in range(frames):
        ts = t0 + f * PERIOD
        for cam in CAMS:
            if (cam, f) in skip:
                continue
            out += sync.push(msg(cam, ts if stamp is None else stamp(cam, f, ts), arrival=ts))
        out += sync.poll(ts + PERIOD - 1)
    return out


def test_a_camera_stamped_an_hour_ahead_first_cannot_move_the_watermark():
    sync = make()
    t0 = 10_000 * MS
    hour = 3_600_000 * MS
    out = run_steady(sync, t0, 30, stamp=lambda cam, f, ts: ts + hour if cam == "a" else ts)
    # a's first message came first and was accepted; b and c agree, outvote it, and the session runs at their time
    real = [g for g in out if g.timestamp_ns < t0 + hour]
    assert len(real) >= 28 and all(sorted(g.views) == ["b", "c"] for g in real[1:])
    assert all(g.timestamp_ns < t0 + 30 * PERIOD for g in out[1:])
    assert sync.stats.dropped["clock_jump:a"] >= 28
    assert sync.stats.dropped["late:b"] + sync.stats.dropped["late:c"] <= 1


def test_frames_an_hour_off_mid_session_are_dropped_and_counted_then_the_camera_recovers():
    sync = make()
    t0 = 10_000 * MS
    hour = 3_600_000 * MS
    off = {10: hour, 11: hour, 12: hour, 20: -hour, 21: -hour}
    out = run_steady(sync, t0, 40, stamp=lambda cam, f, ts: ts + off.get(f, 0) if cam == "c" else ts)
    stamps = [g.timestamp_ns for g in out]
    assert max(stamps) - min(stamps) < 40 * PERIOD  # nothing an hour away was emitted
    assert np.all(np.diff(stamps) > 0) and len(out) == 40
    assert sync.stats.dropped["clock_jump:c"] == len(off)
    assert sorted(out[-1].views) == CAMS  # c is back once its clock agrees again


def test_an_outage_of_every_camera_is_counted_in_frames():
    sync = make(period_ns=PERIOD)
    t0 = 10_000 * MS
    gap = {(cam, f) for cam in CAMS for f in range(10, 10 + 210)}  # 7 s of nothing at 30 fps
    out = run_steady(sync, t0, 240, skip=gap)
    assert len(out) == 30
    for cam in CAMS:
        assert 205 <= sync.stats.dropped[f"missing:{cam}"] <= 215
    assert sum(v for k, v in sync.stats.dropped.items() if k.startswith(("late", "clock_jump"))) == 0


def test_every_clock_stepping_an_hour_restarts_without_counting_an_outage():
    sync = make(period_ns=PERIOD)
    t0 = 10_000 * MS
    out = run_steady(sync, t0, 40, stamp=lambda cam, f, ts: ts + 3_600_000 * MS if f >= 20 else ts)
    assert len(out) >= 38 and out[-1].timestamp_ns == t0 + 39 * PERIOD + 3_600_000 * MS
    assert sum(v for k, v in sync.stats.dropped.items() if k.startswith("missing")) <= 3


def test_counters_stay_bounded_for_many_unknown_keys():
    sync = make()
    for i in range(5000):
        sync.push(msg(f"spoof{i}", 1000 * MS))
        sync.count_garbage(f"junk{i}")
    snap = sync.stats.snapshot()
    assert snap == {"unknown_camera:other": 5000, "garbage:other": 5000}
