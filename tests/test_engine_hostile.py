"""A hostile or broken peer against the live engine, on real Zenoh (loopback) and real MCAP files:
garbage on many keys, negative and implausible timestamps, spoofed coordinates, oversized
messages, an outage of every camera, a restarting camera node, inputs over the caps (issue 15,
"Measured on main")."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from conftest import free_port
from engine_scene import capture, write_openpose_dataset
from streamcap.cameras.calibration import save_calibration
from streamcap.client import subscribe
from streamcap.session import run_session, run_session_async
from streamcap.engine.config import ConfigError, validate
from streamcap.engine.limits import InputLimits
from streamcap.frames import Detection2D
from streamcap.io.openpose import write_openpose_json
from streamcap.io.recording import TOPIC_BODY, TOPIC_INPUT_FRAMES, TOPIC_STATS, RecordingReader
from streamcap.io.schema import pb
from streamcap.io.zenoh_transport import CameraPublisher, Keys, ZenohCameraSource, camera_message, wait_until, zenoh_config

HOUR_NS = 3600 * 10**9


def test_hostile_camera_messages_are_counted_by_reason_and_never_reach_a_frame():
    rig, frames = capture(num_frames=12, num_views=3)
    keys = Keys("hostile")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    spoof = Detection2D(np.column_stack([np.full(135, 3e38), np.full(135, 3e38), np.ones(135)]))
    crowd = [frames[0].views["cam0"][0]] * 5
    limits = InputLimits(max_people_per_view=4, max_input_bytes=64 * 1024)
    snapshots_failed = []

    def read_stats_while_counting(src, stop):
        while not stop.is_set():  # what the publish stage does while Zenoh threads count
            try:
                src.synchronizer.stats.snapshot()
            except RuntimeError as e:
                snapshots_failed.append(e)

    async def main(engine_session, camera_session):
        src = ZenohCameraSource(rig, engine_session, "hostile", fps=30, idle_timeout_s=0.5, limits=limits)
        cams = CameraPublisher(camera_session, "hostile", rig.names)
        got = []

        async def consume():
            async for item in src:
                got.append(item)

        task = asyncio.create_task(consume())
        stop = threading.Event()
        reader = threading.Thread(target=read_stats_while_counting, args=(src, stop))
        reader.start()
        assert await asyncio.to_thread(cams.wait_for_subscriber, 5.0)
        t0 = time.time_ns()
        for f, frame in enumerate(frames):
            ts = t0 + f * 33_333_333
            for i in range(200):  # garbage on many distinct camera keys
                camera_session.put(keys.input(f"spoof{f}_{i}"), b"\x00junk")
            for cam, dets in frame.views.items():
                if cam == "cam0" and f == 3:
                    cams.publish(cam, camera_message(cam, f, -5, dets))  # a negative capture time
                elif (cam == "cam1" and f in (4, 5)) or (cam == "cam0" and f == 0):
                    cams.publish(cam, camera_message(cam, f, ts + HOUR_NS, dets))  # a clock an hour ahead, also first
                elif cam == "cam2" and f == 6:
                    cams.publish(cam, camera_message(cam, f, ts, [spoof]))  # spoofed, sent before the real one
                    cams.publish(cam, camera_message(cam, f, ts, dets))
                elif cam == "cam0" and f == 7:
                    cams.publish(cam, b"\x00" * (65 * 1024))  # over max_input_bytes
                elif cam == "cam1" and f == 8:
                    cams.publish(cam, camera_message(cam, f, ts, crowd))  # over max_people_per_view
                else:
                    cams.publish(cam, camera_message(cam, f, ts, dets))
            await asyncio.sleep(0.033)
        await asyncio.wait_for(task, 20)
        stop.set()
        reader.join()
        cams.close()
        return src, got

    with zenoh.open(zenoh_config(listen=[endpoint])) as a, zenoh.open(zenoh_config(connect=[endpoint])) as b:
        src, got = asyncio.run(main(a, b))
    dropped = src.synchronizer.stats.snapshot()
    assert not snapshots_failed
    assert dropped["unknown_camera:other"] == 12 * 200  # every spoofed key, in one counter
    assert all(k.rsplit(":", 1)[1] in {"cam0", "cam1", "cam2", "other"} for k in dropped)
    assert dropped["bad_timestamp:cam0"] == 1
    assert dropped["implausible_clock:cam1"] == 2 and dropped["implausible_clock:cam0"] == 1
    assert dropped["out_of_image:cam2"] == 1 and "duplicate:cam2" not in dropped
    assert dropped["oversize:cam0"] == 1
    assert dropped["too_many_detections:cam1"] == 1
    assert [i.frame.index for i in got] == list(range(12))
    stamps = [i.frame.timestamp_ns for i in got]
    assert np.all(np.diff(stamps) > 0) and stamps[-1] - stamps[0] < 10**9  # no frame an hour off, none negative
    # frame 6: the spoof did not make the real cam2 message a duplicate (whether cam0 and cam1 make
    # that frame depends on timing: on a busy machine a message held up past the synchroniser's
    # wait is counted, not emitted; seen once in a full suite run)
    assert "cam2" in got[6].frame.views, dropped
    assert np.abs(got[6].frame.views["cam2"][0].keypoints[:, :2]).max() < 1e4  # the real camera's detections
    assert "cam1" not in got[4].frame.views and "cam0" not in got[3].frame.views


def test_live_engine_survives_hostile_peers_reports_an_outage_and_records_every_frame(tmp_path):
    rig, frames = capture(num_frames=75, num_views=4)
    calib = tmp_path / "rig.toml"
    save_calibration(rig, calib, "pose2sim")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "live.mcap"
    config = ({
        "session": {"id": "hostile"},
        "source": {"kind": "zenoh", "calibration": str(calib), "fps": 30.0, "max_wait_s": 0.05, "idle_timeout_s": 3.0},
        "engine": {"policy": "live", "stats_interval_s": 0.2},
        "fit": {"enabled": False},
        "sinks": {"mcap": {"path": str(out)}, "zenoh": {"enabled": True, "listen": [endpoint], "alive_grace_s": 0.3}},
    })
    keys = Keys("hostile")
    outage = range(30, 75 - 15)  # frames 30..59: 1 s with no camera at all
    during_outage = {"stats": [], "alive": []}

    def cameras():
        with zenoh.open(zenoh_config(connect=[endpoint])) as session, subscribe("hostile", connect=[endpoint], idle_timeout_s=None) as client:
            stats = []
            stats_sub = session.declare_subscriber(keys.stats, lambda s: stats.append((time.monotonic(), s.payload.to_bytes())))
            pub = CameraPublisher(session, "hostile", rig.names)
            assert pub.wait_for_subscriber(60.0)
            t0 = time.time_ns()
            for f, frame in enumerate(frames):
                ts = t0 + f * 33_333_333
                if f == outage.start:
                    assert wait_until(lambda: client.alive_tracks(timeout_s=0.3) != [], 3.0)  # people tracked before
                    outage_started = time.monotonic()
                if f in outage:
                    if f == outage.stop - 1:  # the end of the outage: what the session said meanwhile
                        during_outage["stats"] = [n for t, n in stats if t > outage_started + 0.1]
                        during_outage["alive"] = client.alive_tracks(timeout_s=0.3)
                else:
                    for i in range(100):  # garbage on ever new keys while the stats go out
                        session.put(keys.input(f"junk{f}_{i}"), b"\xff")
                    for cam, dets in frame.views.items():
                        stamp = -ts if (cam == "cam1" and f == 20) else ts  # a negative capture time
                        pub.publish(cam, camera_message(cam, f, stamp, dets))
                time.sleep(max(0.0, (t0 + (f + 1) * 33_333_333 - time.time_ns()) / 1e9))
            pub.close()
            stats_sub.undeclare()

    async def main():
        engine = asyncio.create_task(run_session_async(config, handle_signals=False))
        cams = asyncio.create_task(asyncio.to_thread(cameras))
        await asyncio.wait({engine, cams}, return_when=asyncio.FIRST_EXCEPTION)
        if engine.done() and engine.exception() is not None:
            raise engine.exception()
        await cams
        return await asyncio.wait_for(engine, 30)

    outcome = asyncio.run(main())
    m = outcome.metrics
    dropped = {r.reason: r.count for r in outcome.stats.dropped_by_reason}
    assert dropped["sync_unknown_camera:other"] == 100 * (75 - len(outage))
    assert dropped["sync_bad_timestamp:cam1"] == 1
    for cam in rig.names:  # the outage in frames (30 periods without any camera), not a clock jump;
        # on a busy machine a message may also come too late for its frame: missing there, counted late
        outage_missing = dropped[f"sync_missing:{cam}"] - dropped.get(f"sync_late:{cam}", 0) - (1 if cam == "cam1" else 0)
        assert 28 <= outage_missing <= 32, dropped
    assert not any(k.startswith("sync_clock_jump") for k in dropped), dropped
    assert len(during_outage["stats"]) >= 2  # statistics kept coming with no frame at all
    last = pb.PipelineStats.FromString(during_outage["stats"][-1])
    assert len(last.dropped_by_reason) <= 4 * 3 + 2  # bounded whatever keys were used
    assert during_outage["alive"] == []  # nobody is alive with every camera gone
    with RecordingReader(out) as r:
        s = r.summary()
        stats = [x.message for x in r.messages(TOPIC_STATS)]
        bodies = [x.message for x in r.messages(TOPIC_BODY)]
    assert not s.truncated
    assert s.message_counts[TOPIC_INPUT_FRAMES] == m.frames_out == stats[-1].frames_processed  # every processed frame
    assert m.frames_out >= 40 and {b.frame_index for b in bodies}


CAMERA_NODE = """
import sys
import numpy as np
import zenoh
from streamcap.frames import Detection2D
from streamcap.io.zenoh_transport import CameraPublisher, camera_message, zenoh_config
import time
with zenoh.open(zenoh_config(connect=[sys.argv[1]])) as s:
    pub = CameraPublisher(s, "restarts", ["cam0"])
    assert pub.wait_for_subscriber(60)
    for f in range(5):
        pub.publish("cam0", camera_message("cam0", f, time.time_ns(), [Detection2D(np.ones((135, 3)))]))
    pub.close()
"""


def zenoh_shared_memory_mappings() -> int:
    with open("/proc/self/maps") as f:
        return sum(".zenoh" in line for line in f)


def test_a_restarting_camera_node_leaves_nothing_mapped_in_the_engine(tmp_path):
    """A camera publisher restarted on the same host: the engine used to map each new process's
    16 MB Zenoh shared-memory segment and keep it (+20 MB RSS per restart)."""
    if not Path("/proc/self/maps").exists():
        pytest.skip("needs /proc/self/maps (Linux)")
    rig, _ = capture(num_frames=1, num_views=1)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    received = []
    node = tmp_path / "camera_node.py"
    node.write_text(CAMERA_NODE)
    with zenoh.open(zenoh_config(listen=[endpoint])) as engine:
        sub = engine.declare_subscriber(Keys("restarts").input(), lambda s: received.append(len(s.payload)))
        for restart in range(2):
            subprocess.run([sys.executable, str(node), endpoint], check=True, timeout=120,
                           cwd=Path(__file__).resolve().parents[1])
            assert wait_until(lambda: len(received) == 5 * (restart + 1), 10.0)
            assert zenoh_shared_memory_mappings() == 0
        sub.undeclare()


def test_inputs_over_the_caps_reject_one_view_each_and_the_offline_run_goes_on(tmp_path):
    pose, calib = write_openpose_dataset(tmp_path / "data", num_frames=12)
    rig, frames = capture(num_frames=12)
    one = frames[3].views["cam0"][0]

    def view_file(cam, f):
        return pose / cam / f"{cam}_{f:06d}_keypoints.json"

    write_openpose_json(view_file("cam0", 3), [one] * 65)  # just over max_people_per_view = 64
    with open(view_file("cam1", 4), "r+b") as fh:
        fh.truncate(2**30)  # a 1 GB sparse file: refused by its size, never read
    view_file("cam2", 5).write_text("[" * 200_000 + "]" * 200_000)  # too deep for the JSON parser
    write_openpose_json(view_file("cam3", 6), [one] * 40)  # the frame then holds 50 > 45 detections
    outcome = run_session(({
        "session": {"id": "caps"}, "fit": {"enabled": False}, "engine": {"max_detections_per_frame": 45},
        "source": {"kind": "openpose", "path": str(pose), "calibration": str(calib)},
        "sinks": {"mcap": {"path": str(tmp_path / "caps.mcap")}}}), handle_signals=False)
    m = outcome.metrics
    assert m.frames_out == 12
    assert {k: v for k, v in m.rejected.items() if v} == {
        "cam0: over_cap": 1, "cam1: over_cap": 1, "cam2: over_cap": 1, "cam3: over_cap": 1}
    with RecordingReader(tmp_path / "caps.mcap") as r:
        inputs = {x.message.frame_index: x.message for x in r.messages(TOPIC_INPUT_FRAMES)}
    assert any("engine.max_input_bytes" in reason for reason in inputs[4].rejected)
    assert any("nested too deep" in reason for reason in inputs[5].rejected)
    views6 = {v.camera: len(v.detections) for v in inputs[6].views}
    assert views6["cam3"] == 0 and sum(views6.values()) <= 45


def test_the_new_limits_are_validated_with_the_key_named():
    for key, value in (("engine.max_people_per_view", 0), ("engine.max_input_bytes", "4MB"), ("engine.stats_interval_s", 0),
                       ("engine.image_margin", -1), ("sinks.zenoh.alive_grace_s", "soon")):
        table, _, name = key.rpartition(".")
        override: dict = {}
        node = override
        for part in table.split("."):
            node = node.setdefault(part, {})
        node[name] = value
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            validate((override))
    assert InputLimits.from_config(validate({}).engine) == InputLimits()
