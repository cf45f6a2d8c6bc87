"""Client library: a session's body streams, live over Zenoh or from an MCAP recording, one API.

    from streamcap.client import open_stream
    with open_stream("zenoh://demo@tcp/127.0.0.1:7447") as stream:   # or open_stream("out/demo.mcap")
        skeleton = stream.skeleton()            # joint names, parents, rest offsets (numpy)
        for body in stream:                     # BodySample per person per frame, in order
            body.keypoints3d                    # (135, 4) x, y, z, conf (metres, world)
            body.local_rotations                # (55, 4) quaternions x, y, z, w, or None
            body.keypoint_evidence              # (135,) uint8 MISSING 0 / MODEL 1 / PREDICTED 2 / MEASURED 3, or None

Live streams: the subscriber is declared first, then the engine's history queryable is asked for
what was published since `since` (frame index), and the two are merged without duplicates, so a
client that restarts with `since=<last frame it had> + 1` loses nothing still in the engine's
history window. The skeleton definition and session info come from queryables (late joiners
get them). Iteration ends after `idle_timeout_s` without a message (None: never).
"""

from __future__ import annotations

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

__all__ = ["BodySample", "BodyStream", "open_recording", "open_stream", "subscribe"]


@dataclass
class BodySample:
    """One tracked person at one frame. Arrays are float32 numpy; absent ones are None / missing
    from `params` (e.g. no SMPL-X parameters when the engine passed triangulated keypoints).

    keypoint_evidence: (135,) uint8, what each keypoint rests on (streamcap.keypoints.evidence:
    MISSING 0, MODEL 1, PREDICTED 2, MEASURED 3; docs/CONVENTIONS.md), None when the frame carries
    none (older engines/recordings: then confidence 0 means missing). keypoints3d is as on the
    wire: a MISSING keypoint is (0, 0, 0, 0), a MODEL one has its position and confidence 0."""

    track_id: int
    frame_index: int
    timestamp_ns: int
    status: str  # "fitted" | "triangulated" | "predicted" | "rolled_back" | "inconsistent"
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
        from streamcap.io import recording as R

        super().__init__()
        self._R = R
        self.path = Path(path)
        self._reader = R.RecordingReader(self.path)
        self.since = since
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

    def __init__(self, session_id: str, *, connect=(), listen=(), since: int | None = None,
                 idle_timeout_s: float | None = 5.0, query_timeout_s: float = 2.0, wait_s: float = 0.0) -> None:
        import zenoh

        from streamcap.io.zenoh_transport import Keys, zenoh_config

        super().__init__()
        self._zenoh = zenoh
        self.keys = Keys(session_id)
        self.rejected: Counter = Counter()  # reason -> count of live messages that could not be used
        self.idle_timeout_s = idle_timeout_s
        self._queue: queue.Queue[tuple[int, int, pb.BodyFrame]] = queue.Queue()
        self._session = zenoh.open(zenoh_config(listen=listen, connect=connect))
        try:
            self._subscriber = self._session.declare_subscriber(self.keys.body(), self._on_sample)
            self._fetch_metadata(query_timeout_s, wait_s)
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
        self._queue.put((msg.frame_index, msg.track_id, msg))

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

    def _fetch_metadata(self, timeout_s: float, wait_s: float) -> None:
        deadline = time.monotonic() + wait_s
        while True:  # the engine may be starting up: retry until it answers or wait_s runs out
            infos = self._query(self.keys.session, timeout_s)
            if infos or time.monotonic() >= deadline:
                break
            time.sleep(0.05)
        if infos:
            self.session_info = pb.SessionInfo.FromString(infos[0])
        self.refresh_skeletons(timeout_s)

    def refresh_skeletons(self, timeout_s: float = 2.0) -> None:
        """Ask again for skeleton definitions (per-track ones appear as tracks are confirmed)."""
        for payload in self._query(self.keys.skeleton, timeout_s):
            self._add_skeleton(pb.SkeletonDefinition.FromString(payload))

    def _fetch_history(self, since: int, timeout_s: float) -> list[tuple[int, int, pb.BodyFrame]]:
        items = [pb.BodyFrame.FromString(p) for p in self._query(self.keys.history, timeout_s, f"since={int(since)}")]
        return sorted(((m.frame_index, m.track_id, m) for m in items), key=lambda x: (x[0], x[1]))

    def alive_tracks(self, timeout_s: float = 1.0) -> list[int]:
        """Track ids whose liveliness token is up now."""
        ids = []
        for reply in self._session.liveliness().get(self.keys.alive(), timeout=timeout_s):
            if reply.ok is not None:
                ids.append(int(str(reply.ok.key_expr).rsplit("/", 1)[-1]))
        return sorted(ids)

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
            f, t, msg = self._backlog.pop(0)
            if self._accept(f, t) and (body := self._sample(msg, where)) is not None:
                yield body
        while True:
            try:
                f, t, msg = self._queue.get(timeout=self.idle_timeout_s)
            except queue.Empty:
                return
            if self._accept(f, t) and (body := self._sample(msg, where)) is not None:
                yield body

    def close(self) -> None:
        if self._session is not None:
            self._subscriber.undeclare()
            self._session.close()
            self._session = None


def open_recording(path: str | Path, since: int = 0) -> BodyStream:
    """Body frames of a streamcap MCAP recording."""
    return RecordingBodyStream(path, since=since)


def subscribe(session_id: str, *, connect=(), listen=(), since: int | None = None,
              idle_timeout_s: float | None = 5.0, query_timeout_s: float = 2.0, wait_s: float = 0.0) -> BodyStream:
    """A live session's body streams. connect/listen: Zenoh endpoints (e.g. the engine's
    --zenoh-listen endpoint); since: also fetch frames >= since from the engine's history;
    wait_s: keep asking for the session this long when the engine is not up yet."""
    return ZenohBodyStream(session_id, connect=connect, listen=listen, since=since,
                           idle_timeout_s=idle_timeout_s, query_timeout_s=query_timeout_s, wait_s=wait_s)


def open_stream(uri: str, **kwargs) -> BodyStream:
    """"zenoh://<session>@<endpoint>[,<endpoint>...]" (connects there) or a recording path."""
    if uri.startswith("zenoh://"):
        rest = uri[len("zenoh://"):]
        session_id, _, endpoints = rest.partition("@")
        return subscribe(session_id, connect=[e for e in endpoints.split(",") if e], **kwargs)
    return open_recording(uri, **kwargs)
