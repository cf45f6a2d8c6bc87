"""A live Zenoh session with bad input: garbage, a vanishing camera, clock jumps, empty frames."""

from __future__ import annotations

import asyncio
import time

import zenoh

from conftest import free_port
from engine_scene import capture
from streamcap.cameras.calibration import save_calibration
from streamcap.session import run_session_async
from streamcap.io.recording import TOPIC_BODY, TOPIC_STATS, RecordingReader
from streamcap.io.zenoh_transport import CameraPublisher, camera_message, zenoh_config


def test_bad_live_input_is_counted_and_the_session_keeps_running(tmp_path):
    rig, frames = capture(num_frames=60)
    calib = tmp_path / "rig.toml"
    save_calibration(rig, calib, "pose2sim")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "live.mcap"
    config = {
        "session": {"id": "badlive"},
        "source": {"kind": "zenoh", "calibration": str(calib), "fps": 30.0, "max_wait_s": 0.05, "idle_timeout_s": 1.0},
        "engine": {"policy": "live", "stats_every": 10},
        "fit": {"enabled": False},
        "sinks": {"mcap": {"path": str(out)}, "zenoh": {"listen": [endpoint]}},
    }

    def cameras():
        with zenoh.open(zenoh_config(connect=[endpoint])) as session:
            pub = CameraPublisher(session, "badlive", rig.names)
            assert pub.wait_for_subscriber(30.0)
            t0 = time.time_ns()
            for f, frame in enumerate(frames):
                ts = t0 + f * 33_333_333
                for cam, dets in frame.views.items():
                    if cam == "cam1" and 10 <= f < 15:
                        pub.publish(cam, b"\x08\x96\x01garbage")  # not a MultiViewFrame
                    elif cam == "cam5" and 20 <= f < 50:
                        continue  # the camera vanished
                    elif cam == "cam2" and f == 30:
                        pub.publish(cam, camera_message(cam, f, ts - 5_000_000_000, dets))  # clock jumped back 5 s
                    elif 40 <= f < 45:
                        pub.publish(cam, camera_message(cam, f, ts, []))  # nobody in view
                    else:
                        pub.publish(cam, camera_message(cam, f, ts, dets))
                time.sleep(max(0.0, (t0 + (f + 1) * 33_333_333 - time.time_ns()) / 1e9))
            pub.close()

    async def main():
        engine = asyncio.create_task(run_session_async(config, handle_signals=False))
        await asyncio.to_thread(cameras)
        return await asyncio.wait_for(engine, 30)

    outcome = asyncio.run(main())
    m = outcome.metrics
    dropped = {r.reason: r.count for r in outcome.stats.dropped_by_reason}
    assert dropped["sync_garbage:cam1"] == 5
    assert dropped["sync_missing:cam5"] >= 28  # 30 frames without it (the first ones may merge with jitter)
    assert dropped["sync_clock_jump:cam2"] >= 1
    # the live policy may drop frames on a busy machine: every frame is published or counted as dropped
    live_dropped = sum(n for reason, n in m.dropped.items() if reason.startswith("live_queue_full"))
    assert m.frames_out + live_dropped == m.frames_in >= 55  # the session kept running through all of it
    assert m.frames_out >= 30 and m.frames_empty >= 5 - live_dropped
    assert m.rejected["cam5: missing"] >= 28 and m.rejected["cam1: missing"] == 5  # garbage leaves the view out
    with RecordingReader(out) as r:
        stats = [x.message for x in r.messages(TOPIC_STATS)]
        bodies = [x.message for x in r.messages(TOPIC_BODY)]
    late_bodies = [b for b in bodies if b.frame_index >= max(b.frame_index for b in bodies) - 5]
    assert {x.reason for x in stats[-1].dropped_by_reason} >= {"sync_garbage:cam1", "sync_missing:cam5"}
    assert {b.track_id for b in late_bodies} and len({b.track_id for b in late_bodies}) == 2  # both people tracked again
