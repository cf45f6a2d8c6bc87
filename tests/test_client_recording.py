"""The client library over a recording: the same API as live streams."""

from __future__ import annotations

import numpy as np

from engine_scene import cached_recording
from streamcap.client import open_recording, open_stream
from streamcap.io.recording import TOPIC_BODY, RecordingReader


def test_recording_stream_bodies_frames_and_arrays():
    rec = cached_recording(45)
    with RecordingReader(rec) as r:
        expected = [(m.message.frame_index, m.message.track_id) for m in r.messages(TOPIC_BODY)]
    with open_stream(str(rec)) as stream:
        assert stream.session_info.session_id == "rec"
        sk = stream.skeleton()
        assert len(sk["joint_names"]) == 55 and sk["parents"][0] == -1 and len(sk["keypoint_names"]) == 135
        assert stream.skeleton(track_id=99) is not None  # falls back to the template
        bodies = list(stream)
    assert [(b.frame_index, b.track_id) for b in bodies] == expected
    assert all(b.keypoints3d.shape == (135, 4) and b.status == "triangulated" for b in bodies)
    with open_recording(rec, since=30) as stream:
        arrays = list(stream.frame_arrays())
    assert arrays[0]["frame_index"] == 30 and [a["frame_index"] for a in arrays] == list(range(30, 45))
    a = arrays[-1]
    assert a["keypoints3d"].shape == (len(a["track_ids"]), 135, 4) and a["local_rotations"] is None
    first = next(b for b in bodies if b.frame_index == 44 and b.track_id == a["track_ids"][0])
    np.testing.assert_array_equal(a["keypoints3d"][0], first.keypoints3d)
