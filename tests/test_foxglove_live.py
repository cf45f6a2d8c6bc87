"""Live Foxglove: a real WebSocket client (`websockets`, the Foxglove WebSocket protocol, subprotocol foxglove.sdk.v1) on loopback
subscribes to a fitted studio session's topics and decodes every message with the schema the
server advertised; clients that stall or vanish never hold the pipeline up; a port in use is a
clear error at start."""

from __future__ import annotations

import asyncio
import base64
import json
import socket
import struct
import threading
import time

import numpy as np
import pytest
import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from conftest import free_port
from streamcap.cli import config_for_run, main
from streamcap.engine.config import ConfigError, validate
from streamcap.session import run_session
from streamcap.io.foxglove_live import TOPIC_MESH
from streamcap.io.recording import TOPIC_BODY, TOPIC_CAMERAS, TOPIC_SCENE, TOPIC_STATS
from streamcap.keypoints.evidence import MISSING

FRAMES = 24
STALL_FRAMES = 400
DEADLINE_S = 120.0


def _decoder(channel: dict):
    """The message class the advertised (base64 FileDescriptorSet) schema describes."""
    assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf"
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


class Client:
    """Connects, subscribes to `topics`, decodes message data until `stop` is set."""

    def __init__(self, url: str, topics: tuple[str, ...]) -> None:
        self.url, self.topics = url, topics
        self.messages: dict[str, list] = {t: [] for t in topics}
        self.subscribed = threading.Event()
        self.stop = threading.Event()
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)
        self._thread.start()

    async def _connect(self):
        loop = asyncio.get_running_loop()
        end = loop.time() + DEADLINE_S
        while True:  # the server starts with the session
            try:
                return await websockets.connect(self.url, subprotocols=["foxglove.sdk.v1"], max_size=None)
            except OSError:
                if loop.time() > end:
                    raise
                await asyncio.sleep(0.05)

    async def _run(self) -> None:
        try:
            ws = await self._connect()
            channels, subs = {}, {}
            while set(channels) != set(self.topics):
                msg = json.loads(await asyncio.wait_for(ws.recv(), DEADLINE_S))
                if msg["op"] == "advertise":
                    channels.update({c["topic"]: c for c in msg["channels"] if c["topic"] in self.topics})
            for k, topic in enumerate(self.topics, 1):
                subs[k] = (topic, _decoder(channels[topic]))
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": k, "channelId": channels[t]["id"]} for k, (t, _) in subs.items()]}))
            self.subscribed.set()
            while not self.stop.is_set():
                try:
                    data = await asyncio.wait_for(ws.recv(), 0.2)
                except asyncio.TimeoutError:
                    continue
                except websockets.ConnectionClosedOK:  # the session ended and stopped the server
                    return
                if isinstance(data, bytes) and data[0] == 0x01:  # MessageData: sub id u32, log time u64, payload
                    sub_id, log_time = struct.unpack_from("<IQ", data, 1)
                    topic, cls = subs[sub_id]
                    self.messages[topic].append((log_time, cls.FromString(data[13:])))
            await ws.close()
        except BaseException as e:  # reported by the test
            self.error = e
            self.subscribed.set()

    def join(self) -> None:
        self.stop.set()
        self._thread.join(DEADLINE_S)


def _session(port: int, frames: int = FRAMES, on_frame=None, fit: bool = True, **foxglove) -> dict:
    config = ({
        "session": {"id": "foxtest"},
        "source": {"kind": "studio", "scene": "hug", "views": 4, "people": 2, "frames": frames},
        "fit": {"enabled": fit},
        "engine": {"stats_every": 5},
        "sinks": {"foxglove": {"listen": f"127.0.0.1:{port}", **foxglove}},
    })
    return run_session(config, on_frame=on_frame, handle_signals=False)


@pytest.fixture(scope="module")
def live_session():
    port = free_port()
    topics = (TOPIC_SCENE, TOPIC_CAMERAS, TOPIC_BODY, TOPIC_STATS, TOPIC_MESH)
    client = Client(f"ws://127.0.0.1:{port}", topics)
    results = {}

    def on_frame(result, metrics):
        if result.frame.index == 0:  # hold the first frame until the client listens
            assert client.subscribed.wait(DEADLINE_S)
        results[result.frame.timestamp_ns] = [(p.track_id, p.keypoints3d.copy(), p.keypoint_evidence) for p in result.people]

    outcome = _session(port, on_frame=on_frame, meshes=True, mesh_fps=0.0)
    client.join()
    assert client.error is None, repr(client.error)
    return outcome, results, client.messages


def test_scene_messages_carry_the_engine_skeletons(live_session):
    outcome, results, got = live_session
    assert outcome.foxglove_url.startswith("ws://")
    scenes = got[TOPIC_SCENE]
    assert len(scenes) >= FRAMES - 1, f"{len(scenes)} scene messages for {FRAMES} frames"
    compared = 0
    for log_time, update in scenes:
        people = results[log_time]
        assert sorted(e.id for e in update.entities) == sorted(f"person/{t}" for t, _, _ in people)
        for entity in update.entities:
            assert entity.frame_id == "world"
            kp, evidence = next((kp, ev) for t, kp, ev in people if f"person/{t}" == entity.id)
            points = np.array([(p.x, p.y, p.z) for p in entity.lines[0].points])
            present = kp[(np.asarray(evidence) != MISSING) if evidence is not None else kp[:, 3] > 0, :3]
            # every drawn point is one of the person's keypoints (to float precision)
            d = np.linalg.norm(points[:, None] - present[None], axis=-1).min(axis=1)
            assert points.size and d.max() < 1e-9
            compared += 1
    assert compared >= FRAMES


def test_cameras_bodies_stats_and_meshes_decode(live_session):
    outcome, results, got = live_session
    (_, cameras), *_ = got[TOPIC_CAMERAS]
    assert sorted(e.id for e in cameras.entities) == [f"camera/cam{i:02d}" for i in range(4)]
    frustum = cameras.entities[0].lines[0]
    assert len(frustum.points) == 5 and len(frustum.indices) == 16
    bodies = got[TOPIC_BODY]
    assert {b.track_id for _, b in bodies} == {t for people in results.values() for t, _, _ in people}
    assert all(b.session_id == "foxtest" and len(b.local_rotations) == 55 * 4 for _, b in bodies)
    stats = got[TOPIC_STATS]
    assert stats and stats[-1][1].frames_processed >= FRAMES - 5
    meshes = [(t, e) for t, u in got[TOPIC_MESH] for e in u.entities]
    assert meshes, "meshes were asked for and none arrived"
    for log_time, entity in meshes[:3]:
        tri = entity.triangles[0]
        vertices = np.array([(p.x, p.y, p.z) for p in tri.points])
        assert len(tri.indices) % 3 == 0 and int(max(tri.indices)) < len(vertices)
        track = int(entity.id.split("/")[1])
        kp = next(kp for t, kp, _ in results[log_time] if t == track)
        # the mesh is this person's body: its extent matches the keypoints' within a few centimetres
        known = kp[kp[:, 3] > 0, :3]
        assert np.abs(vertices.mean(axis=0)[:2] - known.mean(axis=0)[:2]).max() < 0.15
        assert abs(vertices[:, 2].max() - known[:, 2].max()) < 0.15


def test_stalled_and_vanished_clients_do_not_hold_the_pipeline():
    port = free_port()
    vanished = threading.Event()
    stalled_socks = []

    async def stall_then_vanish():
        # one client subscribes to everything and never reads; another subscribes and then drops
        # its TCP connection without a close handshake
        for role in ("stall", "vanish"):
            ws = None
            for _ in range(2000):
                try:
                    ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], max_size=None)
                    break
                except OSError:
                    await asyncio.sleep(0.05)
            channels = []
            while len(channels) < 4:
                msg = json.loads(await ws.recv())
                if msg["op"] == "advertise":
                    channels += msg["channels"]
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": k, "channelId": c["id"]} for k, c in enumerate(channels, 1)]}))
            if role == "stall":
                sock = ws.transport.get_extra_info("socket")
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
                ws.transport.pause_reading()
                stalled_socks.append(ws)
            else:
                await asyncio.sleep(0.3)
                ws.transport.abort()
        vanished.set()
        while not done.is_set():
            await asyncio.sleep(0.05)
        stalled_socks[0].transport.abort()

    done = threading.Event()
    clients = threading.Thread(target=lambda: asyncio.run(stall_then_vanish()), daemon=True)
    clients.start()

    def on_frame(result, metrics):
        if result.frame.index == 0:
            assert vanished.wait(DEADLINE_S), "the test clients did not connect"

    # no fit: frames come fast, so the stalled client's buffers and its backlog in the server fill
    start = time.perf_counter()
    outcome = _session(port, frames=STALL_FRAMES, on_frame=on_frame, fit=False, backlog=16)
    elapsed = time.perf_counter() - start
    done.set()
    clients.join(DEADLINE_S)
    assert outcome.metrics.frames_out == STALL_FRAMES and stalled_socks
    assert elapsed < 60, f"the session took {elapsed:.0f} s"


def test_port_in_use_is_an_error_at_start(capsys):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        rc = main(["run", "--source", "studio", "--no-fit", "--quiet", "--max-frames", "3", "--foxglove", str(port)])
    err = capsys.readouterr().err
    assert rc != 0
    assert f"--foxglove 127.0.0.1:{port}: cannot serve there" in err and "in use" in err


@pytest.mark.parametrize("listen", ["host:", "127.0.0.1:-1", "99999", "x:y"])
def test_a_bad_foxglove_address_is_a_config_error(listen):
    with pytest.raises(ConfigError, match="sinks.foxglove.listen"):
        validate(({"sinks": {"foxglove": {"listen": listen}}}))


def test_a_foxglove_backlog_below_one_message_is_a_config_error():
    with pytest.raises(ConfigError, match="sinks.foxglove.backlog"):
        validate({"sinks": {"foxglove": {"listen": "0", "backlog": 0}}})


def test_the_live_output_flags_reach_the_configuration():
    config = config_for_run(["--source", "studio", "--foxglove", "0.0.0.0:9000", "--foxglove-meshes", "--vmc", "10.0.0.2:39539"])
    assert config.to_dict()["sinks"]["foxglove"] == {"listen": "0.0.0.0:9000", "meshes": True, "mesh_fps": 10.0,
                                                         "backlog": 128}
    assert config.to_dict()["sinks"]["vmc"] == {"target": "10.0.0.2:39539", "max_people": 4}
    assert config_for_run(["--source", "studio"]).sinks.foxglove.listen == ""
