"""JSON Lines of 3D keypoints: round trip, null joints, clear errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from streamcap.io.jsonl import KeypointsFrame, read_keypoints_jsonl, write_keypoints_jsonl
from streamcap.keypoints.wholebody135 import NUM_KEYPOINTS


def _kp(rng):
    kp = np.concatenate([rng.normal(size=(NUM_KEYPOINTS, 3)), rng.uniform(0.1, 1, (NUM_KEYPOINTS, 1))], axis=1)
    kp[30:40, :3] = np.nan
    kp[30:40, 3] = 0
    return kp


def test_round_trip_keeps_values_and_nulls(tmp_path, rng):
    frames = [KeypointsFrame(i, 1000 * i, {3: _kp(rng), 7: _kp(rng)}) for i in range(3)]
    path = tmp_path / "out.jsonl"
    assert write_keypoints_jsonl(path, frames) == 3
    line = json.loads(path.read_text().splitlines()[1])
    assert line["frame"] == 1 and line["timestamp_ns"] == 1000 and [p["id"] for p in line["people"]] == [3, 7]
    assert line["people"][0]["keypoints3d"][30] is None and len(line["people"][0]["keypoints3d"]) == NUM_KEYPOINTS
    back = list(read_keypoints_jsonl(path))
    for a, b in zip(frames, back):
        assert a.frame == b.frame and a.people.keys() == b.people.keys()
        for pid in a.people:
            np.testing.assert_allclose(b.people[pid], a.people[pid], atol=1e-6)


def test_reader_names_line_and_field(tmp_path):
    path = tmp_path / "bad.jsonl"
    path.write_text('{"frame": 0, "timestamp_ns": 0, "people": []}\n{"frame": 1, "timestamp_ns": 5, "people": [{"id": 1, "keypoints3d": [[0, 0, 0, 1]]}]}\n')
    with pytest.raises(ValueError, match=r"bad.jsonl:2: people\[0\].keypoints3d must be a list of 135"):
        list(read_keypoints_jsonl(path))
    path.write_text('{"frame": "x", "timestamp_ns": 0, "people": []}\n')
    with pytest.raises(ValueError, match=r"bad.jsonl:1: field 'frame' must be int"):
        list(read_keypoints_jsonl(path))


def test_writer_rejects_wrong_shape(tmp_path):
    with pytest.raises(ValueError, match=r"frame 4 person 2: keypoints3d must be \(135, 4\)"):
        write_keypoints_jsonl(tmp_path / "x.jsonl", [KeypointsFrame(4, 0, {2: np.zeros((25, 4))})])


def test_tracker_results_stream_to_jsonl(tmp_path, rng):
    from test_tracking import person, render, ring_rig

    from streamcap.io.jsonl import KeypointsJsonlWriter
    from streamcap.tracking import Tracker

    rig = ring_rig(3)
    tracker = Tracker(rig)
    truth = person(np.array([0.2, -0.1]))
    with KeypointsJsonlWriter(tmp_path / "live.jsonl") as w:
        for f in range(5):
            w.write(tracker.step(render(rig, f, [truth], rng)))
    back = list(read_keypoints_jsonl(tmp_path / "live.jsonl"))
    assert [b.frame for b in back] == list(range(5)) and all(len(b.people) == 1 for b in back)
    kp = next(iter(back[-1].people.values()))
    np.testing.assert_allclose(kp[:25, :3], truth, atol=0.03)
    assert np.isnan(kp[25:, :3]).all() and (kp[25:, 3] == 0).all()  # no hands or face were detected
