"""Groups per-camera keypoint messages of a live session into multi-view frames.

Each camera publishes its detections with its own capture timestamp. Messages whose timestamps
lie within `tolerance_ns` of a group's first message form one capture instant. A group is
emitted as soon as every active camera has contributed, or once it has waited `max_wait_ns`
(measured on the arrival clock) with whatever arrived. Nothing is dropped silently: every
message that does not make it into an emitted frame is counted with its reason and camera:

- ``late``: its group (or a newer one) was already emitted;
- ``duplicate``: the camera already contributed to the group;
- ``clock_jump``: its timestamp is more than `jump_ns` away from the other active cameras' latest
  accepted timestamps (a camera whose clock jumped, or one stamped far off from the start);
- ``garbage`` and the caller's other validation reasons (``oversize``, ``bad_timestamp``,
  ``implausible_clock``, ``out_of_image``, ``too_many_detections``): counted by the caller;
- ``missing``: an emitted frame lacked this camera, or, with `period_ns` given, a whole frame
  period passed with no group at all (an outage of every camera): a 7 s outage at 30 fps counts
  about 210 missing frames per camera, not one clock jump.

Counters are bounded: one per (reason, rig camera); messages on keys that name no rig camera are
aggregated under ``<reason>:other`` (``unknown_camera:other``), so garbage on many distinct keys
cannot grow the statistics. `SyncStats.snapshot()` copies them under a lock (the counters change
on Zenoh threads while the publish stage reads them).

A camera missing from `inactive_after` consecutive frames is marked inactive and no longer waited
for, so a vanished camera costs `max_wait_ns` latency only until it is noticed; it becomes active
again with its next message. A camera whose clock disagrees with the others is dropped (counted
``clock_jump``) until its timestamps agree again, so one camera stamped an hour ahead cannot move
the watermark. When a strict majority of the active cameras jumps to agreeing new times (a
restarted capture), the synchroniser starts over at the new times instead of rejecting everything
as late.
"""

from __future__ import annotations

import threading
from collections import Counter
from dataclasses import dataclass, field
from typing import Any


@dataclass
class CameraMessage:
    camera: str
    timestamp_ns: int
    arrival_ns: int
    payload: Any  # the camera's detections (list[Detection2D] for the engine)


@dataclass
class SyncedGroup:
    """One capture instant: timestamp_ns is the earliest member's; views maps camera -> payload."""

    timestamp_ns: int
    first_arrival_ns: int
    last_arrival_ns: int
    views: dict[str, Any] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)


OTHER_CAMERA = "other"  # the counters' name for every key that is not a rig camera


@dataclass
class SyncStats:
    """cameras: the rig's names (any other camera name is counted as OTHER_CAMERA)."""

    cameras: frozenset = frozenset()
    emitted: int = 0
    complete: int = 0
    dropped: Counter = field(default_factory=Counter)  # "reason:camera" -> count
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def count(self, reason: str, camera: str, n: int = 1) -> None:
        name = camera if camera in self.cameras else OTHER_CAMERA
        with self._lock:
            self.dropped[f"{reason}:{name}"] += n

    def snapshot(self) -> dict[str, int]:
        """A copy of the drop counters, safe to take from any thread."""
        with self._lock:
            return dict(self.dropped)


class FrameSynchronizer:
    """cameras: the rig's camera names; tolerance_ns: max timestamp spread within one instant
    (about a third of the frame period tolerates jitter); max_wait_ns: how long a partial group
    waits for stragglers; jump_ns: a timestamp further than this from the other cameras' is a
    clock jump; period_ns: the frame period, to count whole periods without any group as missing
    frames (None: not counted)."""

    def __init__(
        self,
        cameras: list[str],
        tolerance_ns: int,
        max_wait_ns: int,
        jump_ns: int = 2_000_000_000,
        inactive_after: int = 3,
        period_ns: int | None = None,
    ) -> None:
        self.cameras = list(cameras)
        self.tolerance_ns = int(tolerance_ns)
        self.max_wait_ns = int(max_wait_ns)
        self.jump_ns = int(jump_ns)
        self.inactive_after = int(inactive_after)
        self.period_ns = int(period_ns) if period_ns else None
        self.stats = SyncStats(cameras=frozenset(self.cameras))
        self._open: list[SyncedGroup] = []  # sorted by timestamp
        self._watermark_ns: int | None = None  # timestamp of the last emitted group
        self._last_emitted_ns: int | None = None  # to count an outage's frames
        self._accepted_ts: dict[str, tuple[int, int]] = {}  # camera -> (timestamp, arrival) of its latest message that agreed
        self._jumped: dict[str, int] = {}  # camera -> its latest timestamp that did not
        self._missing_streak: Counter = Counter()

    @property
    def active_cameras(self) -> list[str]:
        return [c for c in self.cameras if self._missing_streak[c] < self.inactive_after]

    def count_garbage(self, camera: str) -> None:
        self.stats.count("garbage", camera)

    def push(self, msg: CameraMessage) -> list[SyncedGroup]:
        """Add one camera message; returns the groups that became complete (oldest first)."""
        if msg.camera not in self.cameras:
            self.stats.count("unknown_camera", msg.camera)
            return []
        reference = self._reference_ns(msg.camera, msg.arrival_ns)
        if reference is not None and abs(msg.timestamp_ns - reference) > self.jump_ns:
            self.stats.count("clock_jump", msg.camera)
            self._jumped[msg.camera] = msg.timestamp_ns
            if not self._majority_jumped():
                return []
            self._restart()
        else:
            self._jumped.pop(msg.camera, None)
        self._accepted_ts[msg.camera] = (msg.timestamp_ns, msg.arrival_ns)
        if self._missing_streak[msg.camera] >= self.inactive_after:
            self._missing_streak[msg.camera] = 0  # back from the dead
        if self._watermark_ns is not None and msg.timestamp_ns <= self._watermark_ns + self.tolerance_ns:
            self.stats.count("late", msg.camera)
            return []
        group = self._group_for(msg)
        if group is None:
            return []
        group.views[msg.camera] = msg.payload
        group.last_arrival_ns = max(group.last_arrival_ns, msg.arrival_ns)
        return self._emit_ready(now_ns=msg.arrival_ns)

    def _reference_ns(self, camera: str, arrival_ns: int) -> int | None:
        """The capture time a message of `camera` arriving now should have: the newest timestamp
        accepted from another active camera, advanced by the arrival time since (so a silence of
        every camera is no clock jump); None before any."""
        active = set(self.active_cameras)
        others = [ts + (arrival_ns - arrived) for c, (ts, arrived) in self._accepted_ts.items() if c != camera and c in active]
        return max(others) if others else None

    def _majority_jumped(self) -> bool:
        """A strict majority of the active cameras jumped, to times that agree: the capture restarted."""
        active = self.active_cameras
        times = [self._jumped[c] for c in active if c in self._jumped]
        return 2 * len(times) > len(active) and max(times) - min(times) <= self.jump_ns

    def poll(self, now_ns: int) -> list[SyncedGroup]:
        """Emit groups that have waited `max_wait_ns` (call this periodically)."""
        return self._emit_ready(now_ns)

    def flush(self) -> list[SyncedGroup]:
        """Emit every open group (end of session)."""
        out = []
        while self._open:
            out.append(self._emit(self._open[0]))
        return out

    def _restart(self) -> None:
        for g in self._open:
            for cam in g.views:
                self.stats.count("clock_jump", cam)
        self._open.clear()
        self._watermark_ns = None
        self._last_emitted_ns = None  # a new clock: the step is no outage
        self._accepted_ts.clear()
        self._jumped.clear()

    def _group_for(self, msg: CameraMessage) -> SyncedGroup | None:
        for g in self._open:
            if abs(msg.timestamp_ns - g.timestamp_ns) <= self.tolerance_ns:
                if msg.camera in g.views:
                    self.stats.count("duplicate", msg.camera)
                    return None
                return g
        g = SyncedGroup(timestamp_ns=msg.timestamp_ns, first_arrival_ns=msg.arrival_ns, last_arrival_ns=msg.arrival_ns)
        self._open.append(g)
        self._open.sort(key=lambda x: x.timestamp_ns)
        return g

    def _emit_ready(self, now_ns: int) -> list[SyncedGroup]:
        out: list[SyncedGroup] = []
        active = set(self.active_cameras)
        while self._open:
            ready = [
                g for g in self._open
                if active <= set(g.views) or now_ns - g.first_arrival_ns >= self.max_wait_ns
            ]
            if not ready:
                break
            newest_ready = max(ready, key=lambda g: g.timestamp_ns)
            # emitting a group closes every older one too: frames leave in timestamp order
            while self._open and self._open[0].timestamp_ns <= newest_ready.timestamp_ns:
                out.append(self._emit(self._open[0]))
            active = set(self.active_cameras)
        return out

    def _emit(self, g: SyncedGroup) -> SyncedGroup:
        self._open.remove(g)
        g.missing = [c for c in self.cameras if c not in g.views]
        if self.period_ns and self._last_emitted_ns is not None:
            # whole frame periods with no message from any camera: an outage, counted in frames
            skipped = round((g.timestamp_ns - self._last_emitted_ns) / self.period_ns) - 1
            if skipped > 0:
                for c in self.cameras:
                    self.stats.count("missing", c, skipped)
        self._last_emitted_ns = g.timestamp_ns
        for c in self.cameras:
            if c in g.views:
                self._missing_streak[c] = 0
            else:
                self._missing_streak[c] += 1
                self.stats.count("missing", c)
        if not g.missing:
            self.stats.complete += 1
        self.stats.emitted += 1
        self._watermark_ns = g.timestamp_ns if self._watermark_ns is None else max(self._watermark_ns, g.timestamp_ns)
        return g
