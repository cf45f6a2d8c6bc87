"""The studio streams frames: a long synthetic take starts at once, stays continuous, and a demo
of 100 000 frames records from the start and stops promptly on Ctrl-C."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from streamcap.io.recording import TOPIC_INPUT_FRAMES, RecordingReader
from streamcap.studio import render_scene, stream_scene

REPO = Path(__file__).resolve().parents[1]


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


def test_demo_of_100000_frames_records_from_the_start_and_stops_on_ctrl_c(tmp_path):
    out = tmp_path / "demo.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "streamcap.cli", "demo", "--frames", "100000", "--views", "4",
                             "--no-zenoh", "--no-fit", "--quiet", "--mcap", str(out)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (out.exists() and out.stat().st_size > 50_000):
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.1)
        assert out.exists() and out.stat().st_size > 50_000, "no frames recorded within 120 s"
        proc.send_signal(signal.SIGINT)
        sent = time.monotonic()
        stdout, stderr = proc.communicate(timeout=30)
        stopped_after_s = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    assert "stopped by signal" in stdout and stopped_after_s < 15
    with RecordingReader(out) as r:
        s = r.summary()
    assert not s.truncated and 0 < s.message_counts[TOPIC_INPUT_FRAMES] < 100_000
