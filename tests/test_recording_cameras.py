"""Recordings carry the camera frusta (the live Foxglove server's /streamcap/cameras) once per file,
so Foxglove's 3D panel shows the rig with the skeletons of a recorded session too."""

from __future__ import annotations

import numpy as np

from streamcap.session import run_session
from streamcap.io import recording as R
from streamcap.io.convert import rig_from_proto


def test_every_recording_file_has_the_camera_frusta_once(tmp_path):
    out = tmp_path / "rec.mcap"
    run_session({"source": {"kind": "studio", "scene": "hug", "views": 3, "people": 1, "frames": 12, "seed": 3},
                 "fit": {"enabled": False},
                 "sinks": {"mcap": {"path": str(out), "split": "0.2s"}, "zenoh": {"enabled": False}}},
                handle_signals=False)
    parts = sorted(tmp_path.glob("rec-*.mcap"))
    assert len(parts) >= 2
    for part in parts:
        with R.RecordingReader(part) as reader:
            rig = rig_from_proto(reader.session_info().rig)
            cameras = [m for m in reader.messages(R.TOPIC_CAMERAS)]
            first_frame = next(reader.messages(R.TOPIC_INPUT_FRAMES)).log_time_ns
            assert reader.summary().message_counts[R.TOPIC_CAMERAS] == 1 == len(cameras)
        update = cameras[0].message
        assert cameras[0].log_time_ns <= first_frame  # there when the file opens in Foxglove
        assert [e.id for e in update.entities] == [f"camera/{c.name}" for c in rig]
        for entity, cam in zip(update.entities, rig):
            assert entity.frame_id == "world" and entity.texts[0].text == cam.name
            p = entity.lines[0].points
            np.testing.assert_allclose([p[0].x, p[0].y, p[0].z], cam.center, atol=1e-9)  # the apex at the camera centre
            corners = np.array([[q.x, q.y, q.z] for q in p[1:]])
            depth = (corners - cam.center) @ cam.R[2]  # along the optical axis
            np.testing.assert_allclose(depth, 0.4, atol=1e-9)
            assert not np.any(cam.dist)  # the studio's cameras: the far corners project to the image's corners
            w, h = cam.size
            np.testing.assert_allclose(cam.project(corners), [[0, 0], [w, 0], [w, h], [0, h]], atol=1e-6)
