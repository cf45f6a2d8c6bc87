"""`streamcap camera`: a node publishing a real video's detections on the engine's input keys (real Zenoh)."""

from __future__ import annotations

import threading

import pytest
import zenoh

from conftest import free_port
from streamcap.cli import main
from streamcap.io.camera_node import CameraInputError, run_camera_node
from streamcap.io.convert import frame_from_proto
from streamcap.io.schema import pb
from streamcap.io.zenoh_transport import wait_until, zenoh_config

from tests.test_detect import models_or_skip
from tests.test_video_source import write_clip


def test_camera_node_publishes_detections_on_the_input_key(pose2sim_dir, tmp_path):
    models_or_skip()
    clip = tmp_path / "cam01.mp4"
    write_clip(pose2sim_dir / "single_person_balancing" / "videos" / "cam01.mp4", clip, 3)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    received = []
    with zenoh.open(zenoh_config(listen=[endpoint])) as engine:
        sub = engine.declare_subscriber("streamcap/s1/input/*", lambda s: received.append((str(s.key_expr), s.payload.to_bytes())))
        stats = run_camera_node(str(clip), "cam_01", "s1", connect=[endpoint], loop=True, max_frames=5, wait_s=20)
        assert wait_until(lambda: len(received) == 5, 20)
        sub.undeclare()
    assert stats.published == 5 and stats.loops >= 1
    frames = [frame_from_proto(pb.MultiViewFrame.FromString(payload)) for _, payload in received]
    assert {key for key, _ in received} == {"streamcap/s1/input/cam_01"}
    assert all(len(f.views["cam_01"]) >= 1 for f in frames)  # the subject, detected in every frame
    stamps = [f.timestamp_ns for f in frames]
    assert stamps == sorted(stamps) and stamps[-1] - stamps[0] >= 4 * 1e9 / 60 * 0.9  # paced at the file's 60 fps


def test_camera_node_input_that_does_not_open_names_the_camera(tmp_path, capsys):
    with pytest.raises(CameraInputError, match="camera 'cam_02': input file .*missing.mp4 not found"):
        run_camera_node(str(tmp_path / "missing.mp4"), "cam_02", "s1")
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"not a video")
    assert main(["camera", "--input", str(bad), "--name", "cam_03", "--session", "s1"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cam_03" in err[0]
