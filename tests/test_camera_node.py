"""`streamcap camera`: a node publishing a real video's detections on the engine's input keys (real Zenoh)."""

from __future__ import annotations

import threading
import time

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
    with pytest.raises(CameraInputError, match=r"camera 'cam_04': cannot open input '97' \(device not available\)"):
        run_camera_node("97", "cam_04", "s1")  # no such capture device
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"not a video")
    assert main(["camera", "--input", str(bad), "--name", "cam_03", "--session", "s1"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cam_03" in err[0]


def test_engine_keeps_running_when_a_node_stops_and_takes_it_back_when_it_restarts(pose2sim_dir, tmp_path):
    """Two camera nodes on real clips feed a live engine; one stops, then restarts: the engine
    counts that camera missing meanwhile and has its views again after the restart."""
    import asyncio

    from streamcap.session import run_session_async

    models_or_skip()
    videos = pose2sim_dir / "single_person_balancing" / "videos"
    for cam in ("cam01", "cam03"):
        write_clip(videos / f"{cam}.mp4", tmp_path / f"{cam}.mp4", 4, fps=2)  # slow enough for real time here
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = ({
        "session": {"id": "nodes"},
        "source": {"kind": "zenoh", "calibration": str(pose2sim_dir / "calibration" / "Calib_qualisys.toml"),
                   "cameras": ["cam_01", "cam_03"], "fps": 5.0, "idle_timeout_s": 3.0},
        "engine": {"policy": "live"},
        "fit": {"enabled": False},
        "sinks": {"zenoh": {"enabled": True, "listen": [endpoint]}},
    })
    seen: list[set[str]] = []
    restarted = threading.Event()
    first_after_restart: list[int] = []

    def on_frame(result, metrics):
        seen.append({c for c, v in result.frame.views.items() if c in ("cam_01", "cam_03")})
        if restarted.is_set() and not first_after_restart:
            first_after_restart.append(len(seen) - 1)

    def nodes():
        done = threading.Event()
        steady = threading.Thread(target=lambda: (run_camera_node(str(tmp_path / "cam01.mp4"), "cam_01", "nodes", connect=[endpoint],
                                                                  loop=True, stop=done.is_set, wait_s=60), None))
        steady.start()
        run_camera_node(str(tmp_path / "cam03.mp4"), "cam_03", "nodes", connect=[endpoint], loop=True, max_frames=3, wait_s=60)
        time.sleep(1.5)  # the node is down: the engine goes on with cam_01 alone
        restarted.set()
        run_camera_node(str(tmp_path / "cam03.mp4"), "cam_03", "nodes", connect=[endpoint], loop=True, max_frames=3, wait_s=60)
        done.set()
        steady.join(30)

    async def main():
        engine = asyncio.create_task(run_session_async(config, handle_signals=False, on_frame=on_frame))
        await asyncio.to_thread(nodes)
        return await asyncio.wait_for(engine, 60)

    outcome = asyncio.run(main())
    assert outcome.metrics.rejected["cam_03: missing"] >= 1  # counted while the node was down
    assert first_after_restart, "no frame after the restart"
    down_then_back = seen[first_after_restart[0]:]
    assert any("cam_03" in views for views in down_then_back)  # the restarted node rejoined
    assert any(views == {"cam_01"} for views in seen)  # frames went on with one camera
