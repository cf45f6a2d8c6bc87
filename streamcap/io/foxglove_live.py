"""Live Foxglove: the session served over the Foxglove WebSocket protocol (foxglove-sdk).

Topics (the recording's names, so one Foxglove layout serves both live and recorded sessions):

    /streamcap/scene    foxglove.SceneUpdate       skeletons, every frame (the MCAP's scene messages)
    /streamcap/cameras  foxglove.SceneUpdate       per-camera frusta and names (first frame, then with
                                                    every statistics message, for clients that join late)
    /streamcap/mesh     foxglove.SceneUpdate       fitted body meshes, when asked (meshes = true), at
                                                    most mesh_fps per second
    /streamcap/body     streamcap.v1.BodyFrame     per person, every frame (fit quality, latency)
    /streamcap/stats    streamcap.v1.PipelineStats the engine's statistics

All in the "world" frame (the calibration's world, metres, z up for the usual rigs).

Nothing here blocks the pipeline: `log()` only queues a message for each subscribed client, and
messages go out only when a client subscribed. A client that does not keep up (slow link, stalled
viewer) fills its socket buffers, then its backlog in the SDK: `backlog` messages
([sinks.foxglove] backlog, the SDK's message_backlog_size, default here 128, the SDK's own 1024),
after which the SDK drops that client's oldest queued data messages, every channel alike, to
make room for the newest (it keeps no count of them: foxglove-sdk 0.30 has no drop counter,
queue or status API, and no connect/disconnect callback; ServerListener only reports
(un)subscriptions). So a slow client sees gaps but always the latest frames, other clients are
unaffected, and a client's memory in the server stays bounded by `backlog` messages (meshes are
the big ones: ~1 MB per person, measured). If its control queue (same size) fills, the SDK disconnects
it. The one sign the SDK gives is an INFO log record "outbox for client <addr> full" (Rust
logging, off unless foxglove.set_log_level() enables it for the whole process), at most once per
rate-limit interval for all clients together (measured: one record for two clients stalled
together for 3 s), so it cannot count drops either. Meshes are skinned on a worker thread fed through a one-slot queue
whose overflow is dropped and counted ("foxglove_mesh_busy" in `dropped`, merged into the
session's statistics). A port already in use is an error at start (`FoxgloveLiveSink(...)`
raises OSError naming the address).
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
from collections import Counter

import foxglove
import numpy as np
import torch
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap_protobuf.schema import build_file_descriptor_set

from streamcap.body import load_model
from streamcap.io.foxglove_scene import MeshEntities, camera_frusta_scene_update
from streamcap.io.recording import TOPIC_BODY, TOPIC_CAMERAS, TOPIC_SCENE, TOPIC_STATS
from streamcap.io.schema import pb
from streamcap.io.sinks import SMPLX_PARAMS

TOPIC_MESH = "/streamcap/mesh"
STOP_WAIT_S = 2.0

log = logging.getLogger(__name__)


def _protobuf_channel(context, topic: str, message_class):
    schema = foxglove.Schema(name=message_class.DESCRIPTOR.full_name, encoding="protobuf",
                             data=build_file_descriptor_set(message_class).SerializeToString())
    return foxglove.Channel(topic, schema=schema, message_encoding="protobuf", context=context)


class FoxgloveLiveSink:
    """EncodedSink serving the session to Foxglove clients on ws://host:port."""

    def __init__(self, host: str, port: int, session_id: str, rig, *, meshes: bool = False, body_model: str = "default",
                 mesh_fps: float = 10.0, backlog: int = 128) -> None:
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=f"streamcap {session_id}", host=host, port=port, context=self._context,
                                                 message_backlog_size=int(backlog))
        except RuntimeError as e:  # the SDK's FoxgloveError: "Failed to bind port: Address already in use"
            raise OSError(f"--foxglove {host}:{port}: cannot serve there ({e})") from None
        self.host, self.port = host, self._server.port
        self.url = f"ws://{'localhost' if host in ('127.0.0.1', '::1') else host}:{self.port}"
        self._scene = _protobuf_channel(self._context, TOPIC_SCENE, SceneUpdate)
        self._cameras = _protobuf_channel(self._context, TOPIC_CAMERAS, SceneUpdate)
        self._body = _protobuf_channel(self._context, TOPIC_BODY, pb.BodyFrame)
        self._stats = _protobuf_channel(self._context, TOPIC_STATS, pb.PipelineStats)
        self._rig = rig
        self._last_ts = 0
        self._frusta_sent = False
        self._dropped: Counter = Counter()
        self._dropped_lock = threading.Lock()  # the mesh worker counts while the pipeline reads
        self._meshes = None
        if meshes:
            self._mesh_channel = _protobuf_channel(self._context, TOPIC_MESH, SceneUpdate)
            self._mesh_period_ns = int(1e9 / mesh_fps) if mesh_fps > 0 else 0
            self._last_mesh_ns = None
            self._meshes = queue.Queue(maxsize=1)
            self._mesh_worker = threading.Thread(target=self._skin_meshes, args=(body_model,), name="foxglove-mesh", daemon=True)
            self._mesh_worker.start()

    @property
    def dropped(self) -> dict[str, int]:
        with self._dropped_lock:
            return dict(self._dropped)

    def _count(self, reason: str) -> None:
        with self._dropped_lock:
            self._dropped[reason] += 1

    def _log_frusta(self, ts: int) -> None:
        if self._cameras.has_sinks():
            self._cameras.log(camera_frusta_scene_update(self._rig, ts).SerializeToString(), log_time=ts)
            self._frusta_sent = True

    def write(self, result, encoded) -> None:
        ts = self._last_ts = encoded.timestamp_ns
        if not self._frusta_sent:
            self._log_frusta(ts)
        if self._scene.has_sinks():
            self._scene.log(encoded.scene.SerializeToString(), log_time=ts)
        if self._body.has_sinks():
            for _, data in encoded.body_bytes:
                self._body.log(data, log_time=ts)
        if self._meshes is not None and self._mesh_channel.has_sinks():
            if self._last_mesh_ns is None or ts - self._last_mesh_ns >= self._mesh_period_ns:
                people = [(p.track_id, p.params) for p in result.people if p.params]
                try:
                    self._meshes.put_nowait((ts, people))
                    self._last_mesh_ns = ts
                except queue.Full:
                    self._count("foxglove_mesh_busy")

    def write_stats(self, stats) -> None:
        self._log_frusta(self._last_ts)
        if self._stats.has_sinks():
            self._stats.log(stats.SerializeToString(), log_time=self._last_ts)

    def _skin_meshes(self, body_model: str) -> None:
        try:
            model = load_model(body_model)
        except Exception as e:  # the skeletons still go out; say once why the meshes do not
            log.warning("foxglove meshes off: body model %r unavailable (%s)", body_model, e)
            model = None
        entities = MeshEntities(model.faces.cpu().numpy()) if model is not None else None
        while (item := self._meshes.get()) is not None:
            ts, people = item
            if model is None:
                continue
            update = SceneUpdate()
            try:
                for track_id, params in people:
                    batch = {k: torch.as_tensor(np.asarray(params[k], dtype=np.float32)[None]) for k in SMPLX_PARAMS if k in params}
                    with torch.no_grad():
                        vertices = model.forward(**batch).vertices[0].numpy()
                    update.entities.append(entities.entity(track_id, vertices, ts))
            except Exception as e:  # a bad parameter set costs that frame's meshes, never the worker
                self._count("foxglove_mesh_error")
                log.debug("foxglove mesh skipped: %s", e)
                continue
            self._mesh_channel.log(update.SerializeToString(), log_time=ts)

    def close(self) -> None:
        if self._meshes is not None:
            with contextlib.suppress(queue.Empty):
                self._meshes.get_nowait()  # the worker may be busy: make room for the stop mark
            self._meshes.put(None)
            self._mesh_worker.join(timeout=10)
        # stop() waits for every client's close handshake, which a client that stopped reading
        # never completes (measured: 40 s): the session ends without waiting for it
        stopper = threading.Thread(target=self._server.stop, name="foxglove-stop", daemon=True)
        stopper.start()
        stopper.join(STOP_WAIT_S)
