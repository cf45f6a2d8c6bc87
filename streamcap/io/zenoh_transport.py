"""Zenoh transport: key space, safe session configuration, the live camera source and the
body-stream publisher the engine's Zenoh sink uses.

Key space of a session `<s>` (all payloads are streamcap.v1 protobuf messages):

    streamcap/<s>/input/<camera>   MultiViewFrame with that camera's one View (live cameras publish)
    streamcap/<s>/image/<camera>   foxglove.CompressedImage (JPEG) a camera node sends for recordings
                                   (streamcap.io.zenoh_images)
    streamcap/<s>/body/<track_id>  BodyFrame, one per tracked person per frame
    streamcap/<s>/stats            PipelineStats
    streamcap/<s>/skeleton         SkeletonDefinition (queryable: late joiners ask for it)
    streamcap/<s>/session          SessionInfo (queryable)
    streamcap/<s>/history          queryable: BodyFrames still in the engine's history window,
                                   selector parameter `since=<frame_index>` (inclusive)
    streamcap/<s>/alive/<track_id> liveliness token while the person is tracked
    streamcap/<s>/engine           liveliness token while the engine publishes the session; before
                                   withdrawing it at a clean end the engine puts a DELETE on
                                   streamcap/<s>/session (so a client tells an end from a crash),
                                   its attachment "<frame_index>/<track_id>" naming the last
                                   BodyFrame published (none when there was none)

Sessions are peer mode with multicast and gossip scouting off, shared memory off, and explicit endpoints only (the
zenoh default scouts the network and listens on every interface); a standard Zenoh JSON5 config
file adds TLS, authentication and access control (README: Deploying across machines). Listening
beyond loopback with neither TLS nor authentication logs a warning. Every session is closed by a
context manager, because a callback subscriber still declared at interpreter exit hangs it.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import re
import socket
import threading
import time
from collections import deque
from collections.abc import Iterable, Sequence
from pathlib import Path

import zenoh

from streamcap.engine.limits import InputLimits, outside_image
from streamcap.engine.sync import CameraMessage, FrameSynchronizer
from streamcap.frames import MultiViewFrame
from streamcap.io.convert import detection_to_proto, frame_from_proto
from streamcap.io.schema import pb
from streamcap.results import SourceItem, now_ns

PREFIX = "streamcap"
log = logging.getLogger(__name__)
_ZENOH_DEFAULTS = zenoh.Config()
# the engine's Zenoh message limit above engine.max_input_bytes: room for key, encoding and
# attachment, so a message just over the cap still arrives and is counted oversize by the source
ZENOH_MESSAGE_HEADROOM = 64 * 1024


class Keys:
    """Key expressions of one session (see the module docstring)."""

    def __init__(self, session_id: str) -> None:
        if not session_id or any(c in session_id for c in "/*$?#"):
            raise ValueError(f"zenoh session id: expected a non-empty name without / * $ ? #, got {session_id!r}")
        self.session_id = session_id
        self.root = f"{PREFIX}/{session_id}"

    def input(self, camera: str = "*") -> str:
        return f"{self.root}/input/{camera}"

    def image(self, camera: str = "*") -> str:
        return f"{self.root}/image/{camera}"

    def body(self, track_id: int | str = "*") -> str:
        return f"{self.root}/body/{track_id}"

    def alive(self, track_id: int | str = "*") -> str:
        return f"{self.root}/alive/{track_id}"

    @property
    def engine(self) -> str:
        return f"{self.root}/engine"

    @property
    def stats(self) -> str:
        return f"{self.root}/stats"

    @property
    def skeleton(self) -> str:
        return f"{self.root}/skeleton"

    @property
    def session(self) -> str:
        return f"{self.root}/session"

    @property
    def history(self) -> str:
        return f"{self.root}/history"


class ZenohConfigError(ValueError):
    """A Zenoh configuration or endpoint that cannot work: the message names it and why."""


LOOPBACK_HOSTS = ("localhost", "::1")


def _endpoint_host(endpoint: str) -> tuple[str, str]:
    """"tcp/127.0.0.1:7447?x#y" -> ("tcp", "127.0.0.1"); "tls/[::1]:7447" -> ("tls", "::1")."""
    protocol, _, address = endpoint.partition("/")
    address = re.split(r"[?#]", address, maxsplit=1)[0]
    host = address.rsplit(":", 1)[0] if ":" in address else address
    return protocol, host.strip("[]")


def _is_loopback(host: str) -> bool:
    return host in LOOPBACK_HOSTS or host.startswith("127.")


def _check_endpoint(endpoint: str) -> None:
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise ZenohConfigError(f"zenoh endpoint {endpoint!r}: expected <protocol>/<address>:<port>, e.g. tcp/127.0.0.1:7447")
    protocol, host = _endpoint_host(endpoint)
    if protocol in ("tcp", "udp", "tls", "quic") and host:
        try:
            socket.getaddrinfo(host, None)
        except (socket.gaierror, UnicodeError):
            raise ZenohConfigError(f"zenoh endpoint {endpoint}: host {host!r} is not an address and does not resolve") from None


def _is_set(cfg: zenoh.Config, key: str) -> bool:
    """Whether `key` differs from zenoh's default (unset options read as null)."""
    return json.loads(cfg.get_json(key)) != json.loads(_ZENOH_DEFAULTS.get_json(key))


CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}


def zenoh_config(listen: Iterable[str] = (), connect: Iterable[str] = (), mode: str | None = None,
                 config_file: str | Path | None = None, max_message_bytes: int | None = None) -> zenoh.Config:
    """A Zenoh config that listens only where told: multicast and gossip scouting off unless asked.

    listen/connect: endpoints such as "tcp/127.0.0.1:7447" (they replace the file's). With
    neither, the session talks to nothing outside the process. config_file: a standard Zenoh
    JSON5 config for what the flags do not cover (TLS, authentication, access control, ...);
    what it sets is kept, except that streamcap never inherits zenoh's own defaults of listening
    on every interface and scouting the network. mode: "peer" | "client" | "router" (default: the
    file's, else peer). A connect endpoint that does not answer yet is retried in the background
    every 0.5 s at most (CONNECT_RETRY, unless the file sets connect/retry; start order does not matter); one that cannot resolve is an error. max_message_bytes: the
    largest message Zenoh reassembles for this session (transport/link/rx/max_message_size, zenoh's
    default 1 GiB; the file's value wins): a bigger one is dropped by Zenoh, link kept, before it
    costs its size in memory.
    """
    listen, connect = list(listen), list(connect)
    if mode not in (None, "peer", "client", "router"):
        raise ZenohConfigError(f"zenoh mode {mode!r}: expected peer, client or router")
    for e in (*listen, *connect):
        _check_endpoint(e)
    if config_file:
        path = Path(config_file)
        if not path.is_file():
            raise ZenohConfigError(f"zenoh config {path}: file not found")
        try:
            cfg = zenoh.Config.from_file(str(path))
        except Exception as e:
            raise ZenohConfigError(f"zenoh config {path}: {zenoh_reason(e)}") from None
    else:
        cfg = zenoh.Config()
    if mode is not None or not _is_set(cfg, "mode"):
        cfg.insert_json5("mode", json.dumps(mode or "peer"))
    for key in ("scouting/multicast/enabled", "scouting/gossip/enabled"):
        if not _is_set(cfg, key):
            cfg.insert_json5(key, "false")
    # Shared memory off: a peer maps every other local peer's 16 MB segment and keeps it mapped after
    # that peer is gone (measured: +20 MB engine RSS per camera publisher restart); streamcap's
    # messages are kilobytes, so copying them costs nothing measurable.
    if not _is_set(cfg, "transport/shared_memory/enabled"):
        cfg.insert_json5("transport/shared_memory/enabled", "false")
    if max_message_bytes is not None and not _is_set(cfg, "transport/link/rx/max_message_size"):
        cfg.insert_json5("transport/link/rx/max_message_size", str(int(max_message_bytes)))
    if listen or not _is_set(cfg, "listen/endpoints"):
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
    if not _is_set(cfg, "connect/retry"):
        # an endpoint that is not up yet is tried every 0.5 s at most (zenoh's default backs off to
        # 4 s, longer than a short session lives: a client started before its engine missed it)
        cfg.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
    _warn_if_exposed(cfg, str(config_file or "flags"))
    return cfg


def listen_endpoints(cfg: zenoh.Config) -> list[str]:
    """The endpoints a config listens on (a per-mode table resolved for its mode)."""
    return _endpoints(cfg, "listen")


def connect_endpoints(cfg: zenoh.Config) -> list[str]:
    """The endpoints a config connects to (a per-mode table resolved for its mode)."""
    return _endpoints(cfg, "connect")


def _endpoints(cfg: zenoh.Config, which: str) -> list[str]:
    endpoints = json.loads(cfg.get_json(f"{which}/endpoints"))
    if isinstance(endpoints, dict):
        endpoints = endpoints.get(json.loads(cfg.get_json("mode")) or "peer") or []
    return list(endpoints)


def _warn_if_exposed(cfg: zenoh.Config, where: str) -> None:
    """Warn when a config listens beyond loopback with neither TLS nor authentication."""
    auth = json.loads(cfg.get_json("transport/auth/usrpwd"))
    authenticated = bool(auth.get("dictionary_file") or auth.get("user"))
    for endpoint in listen_endpoints(cfg):
        protocol, host = _endpoint_host(endpoint)
        if not _is_loopback(host) and protocol not in ("tls", "quic") and not authenticated:
            log.warning("zenoh (%s): listening on %s, beyond loopback, with neither TLS nor authentication: any host "
                        "that reaches it can read and publish every streamcap key (README: Deploying across machines)",
                        where, endpoint)


_RUST_LOCATION = re.compile(r"\s*at /\S+\.rs:\d+\.?")


def zenoh_reason(error: BaseException) -> str:
    """A zenoh error as one readable line (without the Rust source locations it carries)."""
    text = _RUST_LOCATION.sub("", str(error))
    text = re.sub(r'^Json5Err\(Message \{ msg: "(.*?)", location.*$', r"\1", text, flags=re.S)
    return " ".join(text.split()).rstrip(".") or type(error).__name__


class ZenohStartError(RuntimeError):
    """Zenoh could not start with the requested endpoints/config (a one-line reason)."""


def open_session(cfg: zenoh.Config) -> zenoh.Session:
    """zenoh.open, with a failure (port in use, bad endpoint, missing TLS key...) as ZenohStartError.
    With RUST_LOG set (e.g. RUST_LOG=zenoh=info), zenoh's own log goes to stderr."""
    if os.environ.get("RUST_LOG"):
        zenoh.init_log_from_env_or("error")
    try:
        return zenoh.open(cfg)
    except Exception as e:
        where = ", ".join(listen_endpoints(cfg)) or "no listen endpoint"
        raise ZenohStartError(f"zenoh could not start (listen: {where}): {zenoh_reason(e)}") from None


def wait_until(predicate, timeout_s: float, interval_s: float = 0.005) -> bool:
    """Poll `predicate()` until true or `timeout_s` passes; returns its last value."""
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval_s)


# ---------------------------------------------------------------------------------------------
# Body stream publishing (the engine side)


def end_marker(frame_index: int, track_id: int) -> bytes:
    """The end marker's attachment: the session's last body frame, "<frame_index>/<track_id>"."""
    return f"{int(frame_index)}/{int(track_id)}".encode()


def last_body_of_end_marker(attachment: bytes) -> tuple[int, int]:
    """(frame_index, track_id) an end marker's attachment names; ValueError when it is malformed."""
    frame, _, track = attachment.decode(errors="replace").partition("/")
    try:
        return int(frame), int(track)
    except ValueError:
        raise ValueError(f"end marker attachment {attachment[:40]!r}: expected <frame_index>/<track_id>") from None


class BodyStreamPublisher:
    """Publishes one session's body frames, stats, skeleton and session info on a Zenoh session.

    history_size: BodyFrames kept for the history queryable (a client that restarts asks for
    what it missed; memory stays bounded). congestion: "block" (replay: never drop) or "drop"
    (live: a slow subscriber must not stall the engine; it recovers from the history).
    alive_grace: frames a track may be absent before its liveliness token is withdrawn;
    alive_grace_s: seconds without a frame of the track after which `withdraw_stale()` (called
    with every statistics message, which go out on a timer) withdraws it too, so liveliness
    follows the evidence when frames stop coming at all (every camera gone).
    """

    def __init__(
        self,
        session: zenoh.Session,
        session_id: str,
        session_info: pb.SessionInfo,
        skeleton: pb.SkeletonDefinition,
        *,
        history_size: int = 4096,
        congestion: str = "block",
        alive_grace: int = 30,
        alive_grace_s: float = 2.0,
    ) -> None:
        if congestion not in ("block", "drop"):
            raise ValueError(f"zenoh congestion: expected 'block' or 'drop', got {congestion!r}")
        self.keys = Keys(session_id)
        self._session = session
        self._session_info = session_info.SerializeToString()
        self._skeletons: dict[int | None, bytes] = {None: skeleton.SerializeToString()}
        self._congestion = zenoh.CongestionControl.BLOCK if congestion == "block" else zenoh.CongestionControl.DROP
        self._history: deque[tuple[int, int, bytes]] = deque(maxlen=history_size)
        self._lock = threading.Lock()
        self._publishers: dict[int, zenoh.Publisher] = {}
        self._tokens: dict[int, zenoh.LivelinessToken] = {}
        self._last_seen: dict[int, int] = {}
        self._last_body: tuple[int, int] | None = None  # (frame_index, track_id) last put, named by the end marker
        self._last_seen_ns: dict[int, int] = {}
        self._alive_grace = alive_grace
        self._alive_grace_ns = int(alive_grace_s * 1e9)
        self._stats_pub = session.declare_publisher(self.keys.stats, congestion_control=self._congestion)
        self._queryables = [
            session.declare_queryable(self.keys.session, self._reply_session),
            session.declare_queryable(self.keys.skeleton, self._reply_skeleton),
            session.declare_queryable(self.keys.history, self._reply_history),
        ]
        self._engine_token = session.liveliness().declare_token(self.keys.engine)

    # queryable callbacks run on zenoh threads
    def _reply_session(self, query: zenoh.Query) -> None:
        query.reply(self.keys.session, self._session_info)

    def _reply_skeleton(self, query: zenoh.Query) -> None:
        with self._lock:
            skeletons = list(self._skeletons.values())
        for payload in skeletons:
            query.reply(self.keys.skeleton, payload)

    def _reply_history(self, query: zenoh.Query) -> None:
        since = query.parameters.get("since")
        try:
            since_index = int(since) if since is not None else 0
        except ValueError:
            query.reply_err(f"history: parameter since={since!r}: expected an integer frame index".encode())
            return
        with self._lock:
            items = [(t, payload) for f, t, payload in self._history if f >= since_index]
        for track_id, payload in items:
            query.reply(self.keys.history, payload, attachment=str(track_id).encode())

    def set_skeleton(self, skeleton: pb.SkeletonDefinition) -> None:
        """A per-track (track_id set) or template skeleton definition; late joiners get all of them."""
        key = skeleton.track_id if skeleton.HasField("track_id") else None
        with self._lock:
            self._skeletons[key] = skeleton.SerializeToString()

    def publish_frame(self, frame_index: int, bodies: Sequence[tuple[int, bytes]]) -> None:
        """bodies: (track_id, serialized BodyFrame) of one frame, in track order."""
        with self._lock:
            for track_id, payload in bodies:
                self._history.append((frame_index, track_id, payload))
        for track_id, payload in bodies:
            pub = self._publishers.get(track_id)
            if pub is None:
                pub = self._session.declare_publisher(self.keys.body(track_id), congestion_control=self._congestion)
                self._publishers[track_id] = pub
                self._tokens[track_id] = self._session.liveliness().declare_token(self.keys.alive(track_id))
            pub.put(payload)
            self._last_body = (frame_index, track_id)
            self._last_seen[track_id] = frame_index
            self._last_seen_ns[track_id] = now_ns()
        for track_id, last in list(self._last_seen.items()):
            if frame_index - last > self._alive_grace:
                self._withdraw(track_id)

    def withdraw_stale(self) -> None:
        """Withdraw the tokens of tracks without a frame for alive_grace_s (frames or not)."""
        now = now_ns()
        for track_id, seen in list(self._last_seen_ns.items()):
            if now - seen > self._alive_grace_ns:
                self._withdraw(track_id)

    def _withdraw(self, track_id: int) -> None:
        self._tokens.pop(track_id).undeclare()
        self._publishers.pop(track_id).undeclare()
        del self._last_seen[track_id], self._last_seen_ns[track_id]

    def publish_stats(self, stats: pb.PipelineStats) -> None:
        self._stats_pub.put(stats.SerializeToString())
        self.withdraw_stale()

    def close(self) -> None:
        """End the session cleanly: the end marker, then every token, publisher and queryable.

        The marker names the last body frame: a client's Zenoh subscribers call back on threads of
        their own, so the marker may reach it before body frames sent ahead of it (under load),
        and the client waits for that frame. It blocks rather than drops under congestion: a
        lost marker would read as a crash."""
        end = None if self._last_body is None else end_marker(*self._last_body)
        self._session.delete(self.keys.session, attachment=end, congestion_control=zenoh.CongestionControl.BLOCK)
        for token in self._tokens.values():
            token.undeclare()
        self._engine_token.undeclare()
        for pub in self._publishers.values():
            pub.undeclare()
        for q in self._queryables:
            q.undeclare()
        self._stats_pub.undeclare()
        self._tokens.clear()
        self._publishers.clear()
        self._queryables.clear()


# ---------------------------------------------------------------------------------------------
# Live cameras


def camera_message(camera: str, frame_index: int, timestamp_ns: int, detections) -> bytes:
    """Serialized MultiViewFrame holding one camera's detections (what a live camera publishes)."""
    msg = pb.MultiViewFrame(frame_index=frame_index, timestamp_ns=int(timestamp_ns))
    msg.views.add(camera=camera, detections=[detection_to_proto(d) for d in detections])
    return msg.SerializeToString()


class CameraPublisher:
    """Publishes per-camera keypoint messages on `streamcap/<s>/input/<camera>` (a live camera,
    or a recording/synthetic scene pretending to be one)."""

    def __init__(self, session: zenoh.Session, session_id: str, cameras: Sequence[str]) -> None:
        self.keys = Keys(session_id)
        self._pubs = {c: session.declare_publisher(self.keys.input(c), congestion_control=zenoh.CongestionControl.BLOCK) for c in cameras}

    def wait_for_subscriber(self, timeout_s: float = 5.0) -> bool:
        return wait_until(lambda: all(p.matching_status.matching for p in self._pubs.values()), timeout_s)

    def publish(self, camera: str, payload: bytes) -> None:
        self._pubs[camera].put(payload)

    def publish_frame(self, frame: MultiViewFrame, timestamp_ns: int | None = None) -> None:
        """Every view of `frame` as its camera's message (same timestamp)."""
        ts = frame.timestamp_ns if timestamp_ns is None else timestamp_ns
        for cam, dets in frame.views.items():
            self.publish(cam, camera_message(cam, frame.index, ts, dets))

    def close(self) -> None:
        for p in self._pubs.values():
            p.undeclare()
        self._pubs.clear()


class ZenohCameraSource:
    """The live source: one subscriber on `streamcap/<s>/input/*`, a `FrameSynchronizer`, and
    multi-view frames out (async iterator of SourceItem). Garbage payloads, unknown cameras, late,
    duplicate and clock-jumped messages are counted in `synchronizer.stats` and never stop the
    session. Frames are numbered in emission order; a frame's timestamp is its group's earliest.

    A message is checked before it reaches the synchroniser, and dropped with its reason counted:
    ``oversize`` (more than limits.max_input_bytes, not decoded), ``garbage`` (not a one-view
    MultiViewFrame of the key's camera), ``too_many_detections`` (over limits.max_people_per_view),
    ``bad_timestamp`` (not a positive int64), ``implausible_clock`` (further than
    max_clock_offset_s from this host's Unix clock: live cameras stamp Unix-epoch times),
    ``out_of_image`` (a confident keypoint more than limits.image_margin image sizes outside the
    camera's image: spoofed or broken coordinates).

    idle_timeout_s: end the session after this long without any camera message (None: run until
    stopped).
    """

    live = True
    total = None

    def __init__(
        self,
        rig,
        session: zenoh.Session,
        session_id: str,
        *,
        fps: float = 30.0,
        tolerance_s: float | None = None,
        max_wait_s: float | None = None,
        jump_s: float = 2.0,
        idle_timeout_s: float | None = None,
        limits: InputLimits | None = None,
        max_clock_offset_s: float = 10.0,
    ) -> None:
        period = 1.0 / fps
        self.rig = rig
        self.keys = Keys(session_id)
        self.description = f"zenoh:{self.keys.input()}"
        self.clock_start_ns = time.time_ns()  # live cameras stamp frames with Unix-epoch times
        self.synchronizer = FrameSynchronizer(
            rig.names,
            tolerance_ns=int((tolerance_s if tolerance_s is not None else period / 3) * 1e9),
            max_wait_ns=int((max_wait_s if max_wait_s is not None else 2 * period) * 1e9),
            jump_ns=int(jump_s * 1e9),
            period_ns=int(period * 1e9),
        )
        self.limits = limits or InputLimits()
        self._max_clock_offset_ns = int(max_clock_offset_s * 1e9)
        self._image_sizes = {c.name: c.size for c in rig}
        self._session = session
        self._poll_s = min(period / 4, 0.01)
        self._idle_timeout_s = idle_timeout_s
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._queue: asyncio.Queue | None = None
        self._subscriber = None
        self._next_index = 0
        self._last_message_ns = now_ns()

    def _on_sample(self, sample: zenoh.Sample) -> None:  # zenoh thread
        arrival = now_ns()
        key_camera = str(sample.key_expr).rsplit("/", 1)[-1]
        self._last_message_ns = arrival
        checked = self._check(key_camera, sample.payload)
        if isinstance(checked, str):
            self.synchronizer.stats.count(checked, key_camera)
            return
        msg, detections = checked
        with self._lock:
            groups = self.synchronizer.push(CameraMessage(key_camera, msg.timestamp_ns, arrival, detections))
        self._deliver(groups)

    def _check(self, camera: str, payload: zenoh.ZBytes):
        """(message, detections) of a valid camera message, else the reason it is dropped."""
        if camera not in self._image_sizes:
            return "unknown_camera"
        if len(payload) > self.limits.max_input_bytes:
            return "oversize"
        try:
            msg = pb.MultiViewFrame.FromString(payload.to_bytes())
        except Exception:
            return "garbage"
        if len(msg.views) != 1 or msg.views[0].camera != camera:
            return "garbage"
        if len(msg.views[0].detections) > self.limits.max_people_per_view:
            return "too_many_detections"
        if msg.timestamp_ns <= 0:
            return "bad_timestamp"
        if abs(msg.timestamp_ns - time.time_ns()) > self._max_clock_offset_ns:
            return "implausible_clock"
        try:
            detections = frame_from_proto(msg).views[camera]
        except Exception:
            return "garbage"
        if outside_image(detections, self._image_sizes[camera], self.limits.image_margin):
            return "out_of_image"
        return msg, detections

    def _deliver(self, groups) -> None:
        if groups and self._loop is not None:
            self._loop.call_soon_threadsafe(self._enqueue, groups)

    def _enqueue(self, groups) -> None:
        for g in groups:
            frame = MultiViewFrame(
                index=self._next_index,
                timestamp_ns=g.timestamp_ns,
                views={c: g.views[c] for c in self.rig.names if c in g.views},
                rejected=[f"{c}: missing (no message within max_wait)" for c in g.missing],
            )
            self._next_index += 1
            sync_ms = (g.last_arrival_ns - g.first_arrival_ns) / 1e6
            self._queue.put_nowait(SourceItem(frame=frame, received_ns=g.last_arrival_ns, sync_ms=sync_ms))

    def __aiter__(self):
        return self._iterate()

    async def _iterate(self):
        self._loop = asyncio.get_running_loop()
        self._queue = asyncio.Queue()
        self._last_message_ns = now_ns()
        self._subscriber = self._session.declare_subscriber(self.keys.input(), self._on_sample)
        try:
            while True:
                try:
                    yield await asyncio.wait_for(self._queue.get(), timeout=self._poll_s)
                    continue
                except asyncio.TimeoutError:
                    pass
                with self._lock:
                    groups = self.synchronizer.poll(now_ns())
                self._enqueue(groups)
                if self._idle_timeout_s is not None and (now_ns() - self._last_message_ns) / 1e9 > self._idle_timeout_s:
                    with self._lock:
                        self._enqueue(self.synchronizer.flush())
                    while not self._queue.empty():
                        yield self._queue.get_nowait()
                    return
        finally:
            await self.aclose()

    async def aclose(self) -> None:
        if self._subscriber is not None:
            self._subscriber.undeclare()
            self._subscriber = None
