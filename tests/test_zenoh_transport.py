"""Zenoh transport on loopback (peer mode, no scouting, explicit endpoints, distinct free ports)."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest
import zenoh

from conftest import free_port
from streamcap.cameras.camera import Camera, Rig
from streamcap.client import subscribe
from streamcap.frames import Detection2D, MultiViewFrame
from streamcap.io.convert import body_frame_to_proto, session_info_to_proto, skeleton_to_proto
from streamcap.io.zenoh_transport import (
    BodyStreamPublisher, CameraPublisher, Keys, ZenohCameraSource, camera_message, wait_until, zenoh_config,
)


def small_rig(n: int = 3) -> Rig:
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n
        R = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
        cams.append(Camera(f"cam{i}", K=[[500, 0, 320], [0, 500, 240], [0, 0, 1]], dist=np.zeros(5), R=R, t=[0, 0, 4], size=(640, 480)))
    return Rig(tuple(cams))


def body(track_id: int, frame_index: int) -> bytes:
    kp = np.zeros((135, 4), np.float32)
    kp[:, 0] = frame_index
    kp[:, 1] = track_id
    kp[:, 3] = 1
    return body_frame_to_proto(track_id=track_id, frame_index=frame_index, timestamp_ns=frame_index * 10, session_id="s",
                               keypoints3d=kp, quality={"status": "triangulated"}).SerializeToString()


@pytest.fixture
def engine_side():
    """An engine-side session listening on a free loopback port with a BodyStreamPublisher."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rig = small_rig()
    info = session_info_to_proto("s", 123, rig, source="test")
    skeleton = skeleton_to_proto("test-model", np.arange(55 * 3, dtype=float).reshape(55, 3) / 100)
    with zenoh.open(zenoh_config(listen=[endpoint])) as session:
        pub = BodyStreamPublisher(session, "s", info, skeleton, history_size=100, alive_grace=2)
        yield endpoint, pub
        pub.close()


def wait_for_body_subscriber(pub: BodyStreamPublisher, timeout_s: float = 30.0) -> None:
    """Until the client's body subscription has reached the engine side (a probe publisher there matches it)."""
    probe = pub._session.declare_publisher("streamcap/s/body/probe")
    try:
        assert wait_until(lambda: probe.matching_status.matching, timeout_s), "the body subscription never reached the engine"
    finally:
        probe.undeclare()


def test_endpoint_and_session_id_are_validated():
    with pytest.raises(ValueError, match="endpoint"):
        zenoh_config(listen=["127.0.0.1:7447"])
    with pytest.raises(ValueError, match="session id"):
        Keys("a/b")


def test_live_subscriber_gets_every_frame_in_order_and_metadata(engine_side):
    endpoint, pub = engine_side
    with subscribe("s", connect=[endpoint], idle_timeout_s=1.0) as stream:
        assert stream.session_info.session_id == "s" and [c.name for c in stream.session_info.rig.cameras] == ["cam0", "cam1", "cam2"]
        sk = stream.skeleton()
        assert sk["model_name"] == "test-model" and len(sk["joint_names"]) == 55
        np.testing.assert_allclose(sk["rest_joints"], np.arange(165).reshape(55, 3) / 100, atol=1e-6)
        wait_for_body_subscriber(pub)
        for f in range(30):
            pub.publish_frame(f, [(0, body(0, f)), (1, body(1, f))])
        got = [(b.frame_index, b.track_id) for b in stream]
    assert got == [(f, t) for f in range(30) for t in (0, 1)]


def test_late_joiner_gets_skeleton_and_history_since(engine_side):
    endpoint, pub = engine_side
    for f in range(20):
        pub.publish_frame(f, [(3, body(3, f))])
    with subscribe("s", connect=[endpoint], since=12, idle_timeout_s=0.3) as stream:
        assert stream.skeleton() is not None
        bodies = list(stream)
    assert [b.frame_index for b in bodies] == list(range(12, 20))
    assert all(b.keypoints3d[0, 0] == b.frame_index and b.status == "triangulated" for b in bodies)


def test_history_is_bounded(engine_side):
    endpoint, pub = engine_side
    for f in range(150):
        pub.publish_frame(f, [(0, body(0, f))])
    with subscribe("s", connect=[endpoint], since=0, idle_timeout_s=0.3) as stream:
        frames = [b.frame_index for b in stream]
    assert frames == list(range(50, 150))  # history_size=100


def test_liveliness_token_per_tracked_person(engine_side):
    endpoint, pub = engine_side
    with subscribe("s", connect=[endpoint], idle_timeout_s=0.2) as stream:
        pub.publish_frame(0, [(4, body(4, 0)), (5, body(5, 0))])
        assert wait_until(lambda: stream.alive_tracks() == [4, 5], 3.0)
        for f in range(1, 5):  # track 5 vanishes; after alive_grace=2 frames its token goes
            pub.publish_frame(f, [(4, body(4, f))])
        assert wait_until(lambda: stream.alive_tracks() == [4], 3.0)


def test_camera_source_synchronises_and_counts_garbage():
    rig = small_rig()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    det = Detection2D(np.ones((135, 3)))

    async def main(engine_session, camera_session):
        src = ZenohCameraSource(rig, engine_session, "live", fps=30, idle_timeout_s=0.5)
        cams = CameraPublisher(camera_session, "live", rig.names)
        got = []

        async def consume():
            async for item in src:
                got.append(item)

        task = asyncio.create_task(consume())
        assert await asyncio.to_thread(cams.wait_for_subscriber, 5.0)
        t0 = time.time_ns()
        for f in range(10):
            ts = t0 + f * 33_000_000
            for cam in rig.names:
                if f == 4 and cam == "cam1":
                    cams.publish(cam, b"\x00garbage\xff")
                elif f == 6:
                    cams.publish(cam, camera_message(cam, f, ts, []))  # a frame with nobody in it
                else:
                    cams.publish(cam, camera_message(cam, f, ts, [det]))
            await asyncio.sleep(0.033)
        await asyncio.wait_for(task, 10)
        cams.close()
        return src, got

    with zenoh.open(zenoh_config(listen=[endpoint])) as a, zenoh.open(zenoh_config(connect=[endpoint])) as b:
        src, got = asyncio.run(main(a, b))
    assert [i.frame.index for i in got] == list(range(10))
    assert src.synchronizer.stats.dropped["garbage:cam1"] == 1
    assert sorted(got[4].frame.views) == ["cam0", "cam2"] and "cam1: missing (no message within max_wait)" in got[4].frame.rejected
    assert all(len(v) == 0 for v in got[6].frame.views.values()) and len(got[6].frame.views) == 3
    assert all(isinstance(i.frame, MultiViewFrame) for i in got)


def test_subscriber_counts_and_skips_garbage_body_messages(engine_side):
    endpoint, pub = engine_side
    with subscribe("s", connect=[endpoint], idle_timeout_s=1.0) as stream:
        wait_for_body_subscriber(pub)
        short = body_frame_to_proto(track_id=2, frame_index=1, timestamp_ns=10, session_id="s",
                                    keypoints3d=np.zeros((135, 4), np.float32), quality={"status": "triangulated"})
        del short.keypoints3d[-4:]  # 134 keypoints: decodes, but its arrays are the wrong size
        pub.publish_frame(0, [(2, body(2, 0))])
        pub.publish_frame(1, [(2, b"\xff\xff not a protobuf")])
        pub.publish_frame(1, [(2, short.SerializeToString())])
        pub.publish_frame(2, [(2, body(2, 2))])
        got = [b.frame_index for b in stream]
        rejected = dict(stream.rejected)
    assert got == [0, 2]
    assert sum(v for k, v in rejected.items() if "undecodable" in k) == 1
    assert sum(v for k, v in rejected.items() if "keypoints3d" in k) == 1


def test_zenoh_refuses_a_message_over_max_message_bytes_and_keeps_the_link(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    got = []
    limit = 256 * 1024
    with zenoh.open(zenoh_config(listen=[endpoint], max_message_bytes=limit)) as engine, \
            zenoh.open(zenoh_config(connect=[endpoint])) as peer:
        sub = engine.declare_subscriber("streamcap/s/input/*", lambda sample: got.append(len(sample.payload)))
        pub = peer.declare_publisher("streamcap/s/input/cam0", congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_until(lambda: pub.matching_status.matching, 30)
        for size in (1000, 4 * limit, limit - 1024, 2000):
            pub.put(b"\x00" * size)
        assert wait_until(lambda: 2000 in got, 30), got
        sub.undeclare()
    assert got == [1000, limit - 1024, 2000]
    # a Zenoh config file's own value wins
    (tmp_path / "z.json5").write_text('{transport: {link: {rx: {max_message_size: 123456}}}}')
    cfg = zenoh_config(config_file=tmp_path / "z.json5", max_message_bytes=limit)
    assert cfg.get_json("transport/link/rx/max_message_size") == "123456"
    assert zenoh_config(max_message_bytes=limit).get_json("transport/link/rx/max_message_size") == str(limit)
