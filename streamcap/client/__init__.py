"""Client library: a session's body streams, live over Zenoh or from an MCAP recording, one API.

    from streamcap.client import open_stream
    with open_stream("zenoh://demo@tcp/127.0.0.1:7447") as stream:   # or open_stream("out/demo.mcap")
        skeleton = stream.skeleton()            # joint names, parents, rest offsets (numpy)
        for body in stream:                     # BodySample per person per frame, in order
            body.keypoints3d                    # (135, 4) x, y, z, conf (metres, world)
            body.local_rotations                # (55, 4) quaternions x, y, z, w, or None
            body.keypoint_evidence              # (135,) uint8 MISSING 0 / MODEL 1 / PREDICTED 2 / MEASURED 3 / SINGLE_VIEW 4, or None

Through a Zenoh router (README "Deploying across machines"): connect in client mode, with a Zenoh
JSON5 config file for TLS and authentication, as keyword arguments or in the URI's query:

    open_stream("zenoh://demo@tls/10.0.0.1:7447", mode="client", zenoh_config="viewer.json5")
    open_stream("zenoh://demo@tls/10.0.0.1:7447?mode=client&config=viewer.json5")

(A keyword argument overrides the URI's parameter. The URI's endpoints come before its `?`, so an
endpoint's own Zenoh metadata, `tcp/host:port?...`, goes in the config file instead.)

Live streams: the subscriber is declared first, then the engine's history queryable is asked for
what was published since `since` (frame index), and the two are merged without duplicates, so a
client that restarts with `since=<last frame it had> + 1` loses nothing still in the engine's
history window. The skeleton definition and session info come from queryables (late joiners
get them).

Waiting and ending (live): the client asks for the session for up to `wait_s` seconds (default
30), so it may start before the engine; one that had to wait also fetches the history from frame
0, so it gets the whole take. No engine answering within `wait_s` raises `StreamError`. Iteration
ends when the engine ends the session (a DELETE on streamcap/<s>/session, naming its last body
frame: the client first waits up to LAST_FRAME_GRACE_S for that frame, which a busy client can
see after the end) or after `idle_timeout_s` without a message (None: never); when the engine's
liveliness token (streamcap/<s>/engine) goes away without that end, e.g. the engine was killed,
iteration raises `EngineLost`. A truncated recording reads up to its last complete chunk:
`stream.truncated` and `stream.recovery_note` say so (and a warning is logged).
"""

from __future__ import annotations

import logging
import queue
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from google.protobuf.message import DecodeError

from streamcap.io.convert import body_frame_arrays, skeleton_arrays
from streamcap.io.schema import pb

__all__ = ["BodySample", "BodyStream", "EngineLost", "StreamError", "open_recording", "open_stream", "subscribe"]

log = logging.getLogger(__name__)

# after the engine's liveliness token goes, how long its end-of-session marker may still take to
# arrive (the two travel on different Zenoh channels, so their order is not guaranteed)
END_MARKER_GRACE_S = 2.0
# after the end marker, how long the last body frame it names may still take: each Zenoh subscriber
# calls back on a thread of its own, so a busy client can see the marker before body frames the
# engine sent ahead of it (a frame dropped under live congestion is given up after this)
LAST_FRAME_GRACE_S = 5.0


class StreamError(RuntimeError):
    """The stream cannot be opened: a malformed URI, or no engine answered for the session."""


class EngineLost(RuntimeError):
    """The engine's liveliness went away without it ending the session (killed, disconnected)."""


@dataclass
class BodySample:
    """One tracked person at one frame. Arrays are float32 numpy; absent ones are None / missing
    from `params` (e.g. no SMPL-X parameters when the engine passed triangulated keypoints).

    keypoint_evidence: (135,) uint8, what each keypoint rests on (streamcap.keypoints.evidence:
    MISSING 0, MODEL 1, PREDICTED 2, MEASURED 3, SINGLE_VIEW 4; docs/CONVENTIONS.md), None when the frame carries
    none (older engines/recordings: then confidence 0 means missing). keypoints3d is as on the
    wire: a MISSING keypoint is (0, 0, 0, 0), a MODEL one has its position and confidence 0."""

    track_id: int
    frame_index: int
    timestamp_ns: int
    status: str  # "fitted" | "triangulated" | "predicted" | "rolled_back" | "inconsistent" | "single_view"
    keypoints3d: np.ndarray | None
    local_rotations: np.ndarray | None
    root_translation: np.ndarray | None
    params: dict[str, np.ndarray] = field(default_factory=dict)
    latency_ns: dict[str, int] = field(default_factory=dict)
    skeleton_revision: int = 0
    keypoint_evidence: np.ndarray | None = None
    message: pb.BodyFrame | None = None

    @classmethod
    def from_message(cls, msg: pb.BodyFrame, where: str = "") -> BodySample:
        a = body_frame_arrays(msg, where)
        params = {k: a[k] for k in ("global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "jaw_pose",
                                     "leye_pose", "reye_pose", "betas", "expression", "transl") if k in a}
        return cls(track_id=a["track_id"], frame_index=a["frame_index"], timestamp_ns=a["timestamp_ns"], status=a["status"],
                   keypoints3d=a.get("keypoints3d"), local_rotations=a.get("local_rotations"),
                   root_translation=a.get("root_translation"), params=params, latency_ns=a["latency_ns"],
                   skeleton_revision=a["skeleton_revision"], keypoint_evidence=a.get("keypoint_evidence"), message=msg)


class BodyStream:
    """Common face of live and recorded streams: session_info, skeleton(track_id), iteration of
    BodySample in (frame_index, track order), frames() grouped per frame, frame_arrays() stacked."""

    session_info: pb.SessionInfo | None = None

    def __init__(self) -> None:
        self._skeletons: dict[int | None, pb.SkeletonDefinition] = {}

    def skeleton(self, track_id: int | None = None) -> dict[str, Any] | None:
        """The track's latest skeleton definition as arrays (streamcap.io.convert.skeleton_arrays),
        falling back to the model template; None if the engine published none."""
        msg = self._skeletons.get(track_id) or self._skeletons.get(None)
        return None if msg is None else skeleton_arrays(msg)

    def _add_skeleton(self, msg: pb.SkeletonDefinition) -> None:
        key = msg.track_id if msg.HasField("track_id") else None
        old = self._skeletons.get(key)
        if old is None or msg.revision >= old.revision:
            self._skeletons[key] = msg

    def __iter__(self) -> Iterator[BodySample]:
        raise NotImplementedError

    def frames(self) -> Iterator[tuple[int, int, list[BodySample]]]:
        """(frame_index, timestamp_ns, [BodySample per person]) per frame that had people; a frame
        is yielded when the next one starts (or the stream ends)."""
        current: list[BodySample] = []
        for body in self:
            if current and body.frame_index != current[0].frame_index:
                yield current[0].frame_index, current[0].timestamp_ns, current
                current = []
            current.append(body)
        if current:
            yield current[0].frame_index, current[0].timestamp_ns, current

    def frame_arrays(self) -> Iterator[dict[str, Any]]:
        """Per frame, the people stacked: frame_index, timestamp_ns, track_ids (P,) int64,
        keypoints3d (P, 135, 4), local_rotations (P, 55, 4) or None (when any person lacks them),
        root_translation (P, 3) or None, keypoint_evidence (P, 135) uint8 or None (when any person
        lacks it), status (P,) str."""
        for frame_index, timestamp_ns, bodies in self.frames():
            def stack(name):
                values = [getattr(b, name) for b in bodies]
                return None if any(v is None for v in values) else np.stack(values)
            yield {
                "frame_index": frame_index,
                "timestamp_ns": timestamp_ns,
                "track_ids": np.array([b.track_id for b in bodies], dtype=np.int64),
                "keypoints3d": stack("keypoints3d"),
                "local_rotations": stack("local_rotations"),
                "root_translation": stack("root_translation"),
                "keypoint_evidence": stack("keypoint_evidence"),
                "status": np.array([b.status for b in bodies]),
            }

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RecordingBodyStream(BodyStream):
    """Body frames of an MCAP recording (streamcap.io.recording), from `since` (frame index)."""

    def __init__(self, path: str | Path, since: int = 0) -> None:
        from streamcap.io import recording as R  # lazy: a client loads only the transport its URI names

        super().__init__()
        self._R = R
        self.path = Path(path)
        self._reader = R.RecordingReader(self.path)
        self.since = since
        self.truncated = self._reader.truncated
        self.recovery_note = self._reader.summary().recovery_note if self.truncated else ""
        if self.truncated:
            log.warning("%s is truncated (the writer did not finish): reading up to its last complete chunk (%s)",
                        self.path, self.recovery_note)
        self.session_info = self._reader.session_info()
        for m in self._reader.messages(R.TOPIC_SKELETON):
            self._add_skeleton(m.message)

    def __iter__(self) -> Iterator[BodySample]:
        where = f"{self.path} {self._R.TOPIC_BODY}"
        for m in self._reader.messages(self._R.TOPIC_BODY):
            if m.message.frame_index >= self.since:
                yield BodySample.from_message(m.message, where)

    def close(self) -> None:
        self._reader.close()


class ZenohBodyStream(BodyStream):
    """A live session's body streams over Zenoh (see the module docstring)."""

    def __init__(self, session_id: str, *, connect=(), listen=(), mode: str | None = None,
                 zenoh_config: str | Path | None = None, since: int | None = None,
                 idle_timeout_s: float | None = 5.0, query_timeout_s: float = 2.0, wait_s: float = 30.0) -> None:
        import zenoh

        from streamcap.io import zenoh_transport as zt  # lazy: a client loads only the transport its URI names

        super().__init__()
        self._zenoh = zenoh
        self._zt = zt
        self.keys = zt.Keys(session_id)
        self.rejected: Counter = Counter()  # reason -> count of live messages that could not be used
        self.idle_timeout_s = idle_timeout_s
        # ("body", BodyFrame) | ("end", (frame_index, track_id) of its last body frame, or None): the
        # engine ended the session | ("lost", None): its token went
        self._queue: queue.Queue[tuple[str, Any]] = queue.Queue()
        try:
            cfg = zt.zenoh_config(listen=listen, connect=connect, mode=mode, config_file=zenoh_config)
            self.endpoints = [*zt.connect_endpoints(cfg), *zt.listen_endpoints(cfg)]
            self._session = zt.open_session(cfg)
        except (zt.ZenohConfigError, zt.ZenohStartError) as e:
            raise StreamError(f"session {session_id!r}: {e}") from None
        try:
            self._subscribers = [
                self._session.declare_subscriber(self.keys.body(), self._on_sample),
                self._session.declare_subscriber(self.keys.session, self._on_session_sample),
                self._session.liveliness().declare_subscriber(self.keys.engine, self._on_engine_token, history=True),
            ]
            waited = self._fetch_metadata(query_timeout_s, wait_s)
            if since is None and waited:
                since = 0  # the engine came up after us: its history holds the whole take so far
            self._backlog = self._fetch_history(since, query_timeout_s) if since is not None else []
        except BaseException:
            self._session.close()
            raise
        self._delivered: set[tuple[int, int]] = set()
        self._last_frame = -1

    def _on_sample(self, sample) -> None:  # zenoh thread
        try:
            msg = pb.BodyFrame.FromString(sample.payload.to_bytes())
        except DecodeError:  # counted and skipped: one bad message must not end the stream
            self.rejected[f"{sample.key_expr}: undecodable BodyFrame"] += 1
            return
        self._queue.put(("body", msg))

    def _on_session_sample(self, sample) -> None:  # zenoh thread
        if sample.kind != self._zenoh.SampleKind.DELETE:
            return
        last_body = None  # an engine that published no body frame names none
        if sample.attachment is not None:
            try:
                last_body = self._zt.last_body_of_end_marker(sample.attachment.to_bytes())
            except ValueError as e:  # counted; the end still ends the stream
                self.rejected[f"{sample.key_expr}: {e}"] += 1
        self._queue.put(("end", last_body))

    def _on_engine_token(self, sample) -> None:  # zenoh thread
        if sample.kind == self._zenoh.SampleKind.DELETE:
            self._queue.put(("lost", None))

    def _sample(self, msg: pb.BodyFrame, where: str) -> BodySample | None:
        try:
            return BodySample.from_message(msg, where)
        except ValueError as e:
            self.rejected[f"{where}: {e}"] += 1
            return None

    def _query(self, key: str, timeout_s: float, parameters: str = "") -> list[bytes]:
        selector = f"{key}?{parameters}" if parameters else key
        out = []
        # NONE: every reply counts (history and skeleton replies share one key; the default
        # consolidation would keep only the latest)
        for reply in self._session.get(selector, timeout=timeout_s, consolidation=self._zenoh.ConsolidationMode.NONE):
            if reply.ok is not None:
                out.append(reply.ok.payload.to_bytes())
            else:
                raise RuntimeError(f"zenoh query {selector}: {reply.err.payload.to_bytes().decode(errors='replace')}")
        return out

    def _fetch_metadata(self, timeout_s: float, wait_s: float) -> bool:
        """Session info and skeletons; True when the engine was not up at the first ask."""
        deadline = time.monotonic() + wait_s
        asks = 0
        while True:  # the engine may be starting up: retry until it answers or wait_s runs out
            infos = self._query(self.keys.session, min(timeout_s, max(0.2, deadline - time.monotonic())))
            asks += 1
            if infos:
                break
            if asks == 1:
                log.info("no engine answers for session %r at %s yet: waiting up to %g s",
                         self.keys.session_id, self._endpoints_text(), wait_s)
            if time.monotonic() >= deadline:
                raise StreamError(f"no engine answered for session {self.keys.session_id!r} at {self._endpoints_text()} "
                                  f"within {wait_s:g} s (is it running, with that session id and endpoint?)")
            time.sleep(0.05)
        self.session_info = pb.SessionInfo.FromString(infos[0])
        self.refresh_skeletons(timeout_s)
        return asks > 1

    def refresh_skeletons(self, timeout_s: float = 2.0) -> None:
        """Ask again for skeleton definitions (per-track ones appear as tracks are confirmed)."""
        for payload in self._query(self.keys.skeleton, timeout_s):
            self._add_skeleton(pb.SkeletonDefinition.FromString(payload))

    def _fetch_history(self, since: int, timeout_s: float) -> list[pb.BodyFrame]:
        items = [pb.BodyFrame.FromString(p) for p in self._query(self.keys.history, timeout_s, f"since={int(since)}")]
        return sorted(items, key=lambda m: (m.frame_index, m.track_id))

    def alive_tracks(self, timeout_s: float = 1.0) -> list[int]:
        """Track ids whose liveliness token is up now."""
        ids = []
        for reply in self._session.liveliness().get(self.keys.alive(), timeout=timeout_s):
            if reply.ok is not None:
                ids.append(int(str(reply.ok.key_expr).rsplit("/", 1)[-1]))
        return sorted(ids)

    def _endpoints_text(self) -> str:
        return ", ".join(self.endpoints) or "this process"

    def _deliverable(self, msg: pb.BodyFrame, where: str) -> BodySample | None:
        """The message as a BodySample, or None when already delivered, out of order or unusable."""
        return self._sample(msg, where) if self._accept(msg.frame_index, msg.track_id) else None

    def _received(self, frame_index: int, track_id: int) -> bool:
        """Whether that body frame (or a later frame) came, delivered or rejected."""
        return frame_index < self._last_frame or (frame_index, track_id) in self._delivered

    def _accept(self, frame_index: int, track_id: int) -> bool:
        key = (frame_index, track_id)
        if key in self._delivered or frame_index < self._last_frame:
            return False  # history and live overlap: deliver once, in order
        self._delivered.add(key)
        if frame_index > self._last_frame:
            self._last_frame = frame_index
            self._delivered = {k for k in self._delivered if k[0] == frame_index}  # bounded memory
        return True

    def __iter__(self) -> Iterator[BodySample]:
        where = self.keys.body()
        while self._backlog:
            if (body := self._deliverable(self._backlog.pop(0), where)) is not None:
                yield body
        lost_at = None  # monotonic time the engine's token went, while waiting for its end marker
        ended_at = last_body = None  # when the end marker came, and the last body frame it names
        while True:
            if ended_at is not None and (last_body is None or self._received(*last_body)):
                while True:  # the last body frame is in: deliver what is queued
                    try:
                        kind, msg = self._queue.get_nowait()
                    except queue.Empty:
                        return
                    if kind == "body" and (body := self._deliverable(msg, where)) is not None:
                        yield body
            if ended_at is not None:
                timeout = max(0.0, ended_at + LAST_FRAME_GRACE_S - time.monotonic())
            elif lost_at is not None:
                timeout = max(0.0, lost_at + END_MARKER_GRACE_S - time.monotonic())
            else:
                timeout = self.idle_timeout_s
            try:
                kind, msg = self._queue.get(timeout=timeout)
            except queue.Empty:
                if ended_at is not None:
                    log.info("session %r ended after frame %d track %d, which did not come within %g s (dropped under "
                             "congestion, or sent before this client subscribed)", self.keys.session_id, *last_body,
                             LAST_FRAME_GRACE_S)
                    return
                if lost_at is None:
                    return  # idle timeout
                when = f"after frame {self._last_frame}" if self._last_frame >= 0 else "before any frame"
                raise EngineLost(f"session {self.keys.session_id!r}: the engine at {self._endpoints_text()} went away {when} "
                                 "without ending the session (killed or disconnected)") from None
            if kind == "end":
                if ended_at is None:
                    ended_at, last_body = time.monotonic(), msg
            elif kind == "lost":
                lost_at = time.monotonic() if lost_at is None else lost_at
            elif (body := self._deliverable(msg, where)) is not None:
                yield body

    def close(self) -> None:
        if self._session is not None:
            for sub in self._subscribers:
                sub.undeclare()
            self._session.close()
            self._session = None


def open_recording(path: str | Path, since: int = 0) -> BodyStream:
    """Body frames of a streamcap MCAP recording (FileNotFoundError when there is none)."""
    return RecordingBodyStream(path, since=since)


def subscribe(session_id: str, *, connect=(), listen=(), mode: str | None = None, zenoh_config: str | Path | None = None,
              since: int | None = None, idle_timeout_s: float | None = 5.0, query_timeout_s: float = 2.0,
              wait_s: float = 30.0) -> BodyStream:
    """A live session's body streams. connect/listen: Zenoh endpoints (e.g. the engine's
    --zenoh-listen endpoint, or a router's); mode: Zenoh's "peer" (default) or "client" (through
    a router); zenoh_config: a Zenoh JSON5 config file (TLS, authentication; its endpoints and mode
    are used unless given here); since: also fetch frames >= since from the engine's history;
    wait_s: keep asking for the session this long when the engine is not up yet (then StreamError;
    also for a config that cannot work or a router that does not answer in client mode);
    idle_timeout_s: end the iteration after this long without a message (None: never). Ends and
    EngineLost: see the module docstring."""
    return ZenohBodyStream(session_id, connect=connect, listen=listen, mode=mode, zenoh_config=zenoh_config, since=since,
                           idle_timeout_s=idle_timeout_s, query_timeout_s=query_timeout_s, wait_s=wait_s)


def open_stream(uri: str, **kwargs) -> BodyStream:
    """"zenoh://<session>@<endpoint>[,<endpoint>...][?mode=client&config=FILE]" (connects there;
    keyword arguments as for `subscribe`, overriding the URI's mode/config) or a recording path;
    StreamError for a malformed zenoh URI."""
    if uri.startswith("zenoh:"):
        session_id, endpoints, options = parse_zenoh_uri(uri)
        return subscribe(session_id, connect=endpoints, **{**options, **{k: v for k, v in kwargs.items() if v is not None}})
    return open_recording(uri, **kwargs)


URI_OPTIONS = {"mode": "mode", "config": "zenoh_config"}  # URI query parameter -> subscribe() keyword


def parse_zenoh_uri(uri: str) -> tuple[str, list[str], dict[str, str]]:
    """"zenoh://<session>@<endpoint>[,<endpoint>...][?mode=M&config=FILE]" -> (session id, endpoints,
    {"mode": M, "zenoh_config": FILE} for the parameters given); StreamError otherwise. Endpoints
    may be left out when the config file names them ("zenoh://demo?mode=client&config=viewer.json5")."""
    from streamcap.io.zenoh_transport import Keys, zenoh_config  # lazy: a client loads only the transport its URI names

    expected = ("expected zenoh://<session>@<endpoint>[,<endpoint>...][?mode=client&config=FILE], "
                "e.g. zenoh://demo@tcp/127.0.0.1:7447")
    address, _, query = uri.removeprefix("zenoh://").partition("?")
    session_id, at, rest = address.partition("@")
    endpoints = [e for e in rest.split(",") if e]
    options = {}
    for item in query.split("&") if query else []:
        name, eq, value = item.partition("=")
        if name not in URI_OPTIONS or not eq or not value:
            raise StreamError(f"{uri!r}: query parameter {item!r}: expected mode=<peer|client> or config=<zenoh config file>")
        options[URI_OPTIONS[name]] = value
    if not uri.startswith("zenoh://") or not session_id or not (endpoints or "zenoh_config" in options) or (at and not endpoints):
        raise StreamError(f"{uri!r}: {expected}")
    try:
        Keys(session_id)
        zenoh_config(connect=endpoints)
    except ValueError as e:
        raise StreamError(f"{uri!r}: {e}") from None
    return session_id, endpoints, options
