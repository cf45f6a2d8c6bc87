"""The studio streams frames: a long synthetic take starts at once, stays continuous, and a session
of 100 000 frames records from the start and stops promptly when asked (Ctrl-C)."""

from __future__ import annotations

import time

import numpy as np

from streamcap.session import run_session
from streamcap.io.recording import TOPIC_INPUT_FRAMES, RecordingReader
from streamcap.studio import render_scene, stream_scene


def centroid(frame):
    pts = [d.keypoints[d.keypoints[:, 2] > 0, :2].mean(axis=0) for d in frame.views["cam00"]]
    return np.mean(pts, axis=0)


def test_a_long_take_streams_the_rendered_take_then_plays_it_back_and_forth():
    take = render_scene("walk", num_people=1, num_views=2, num_frames=12, seed=3, detector="clean")
    rig, frames = stream_scene("walk", num_people=1, num_views=2, num_frames=10**9, seed=3, detector="clean", take_frames=12)
    assert rig.names == take.rig.names
    got = [next(frames) for _ in range(40)]
    assert [f.index for f in got] == list(range(40))
    assert np.all(np.diff([f.timestamp_ns for f in got]) > 0)
    for a, b in zip(got[:12], take.frames):  # the first frames are render_scene's
        assert [d.keypoints.tolist() for d in a.views["cam00"]] == [d.keypoints.tolist() for d in b.views["cam00"]]
    # then backward from frame 10 of the motion (no frame repeated at the turn), then forward again
    assert np.allclose(centroid(got[12]), centroid(take.frames[10]), atol=1.0)
    assert np.allclose(centroid(got[22]), centroid(take.frames[0]), atol=1.0)
    assert np.allclose(centroid(got[23]), centroid(take.frames[1]), atol=1.0)


def test_a_session_of_100000_studio_frames_starts_at_once_and_stops_promptly(tmp_path):
    """On main the studio rendered the whole take first (9.8 GB, > 10 min for 100 000 frames)."""
    out = tmp_path / "demo.mcap"
    held = {}

    def on_start(outcome, pipeline):
        held["pipeline"] = pipeline

    def on_frame(result, metrics):
        if metrics.frames_out == 30 and "stop_s" not in held:
            held["stop_s"] = time.monotonic()
            held["pipeline"].request_stop()  # what Ctrl-C does

    outcome = run_session(({
        "session": {"id": "long"}, "fit": {"enabled": False},
        "source": {"kind": "studio", "scene": "walk", "views": 3, "people": 1, "frames": 100_000},
        "sinks": {"mcap": {"path": str(out)}}}), handle_signals=False, on_start=on_start, on_frame=on_frame)
    stopped_after_s = time.monotonic() - held["stop_s"]
    assert stopped_after_s < 10 and 30 <= outcome.metrics.frames_out < 100
    with RecordingReader(out) as r:
        s = r.summary()
    assert not s.truncated and s.message_counts[TOPIC_INPUT_FRAMES] == outcome.metrics.frames_out
