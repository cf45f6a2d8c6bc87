"""Per-frame timing and session counters of the engine.

Every frame carries a `FrameTiming` (when it entered the engine, how long each stage took, how
long it waited in each queue and how deep that queue was); `SessionMetrics` accumulates them into
latency percentiles and counts of what was dropped and why, for the statistics messages.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

from streamcap.results import FrameTiming, now_ns


class RollingPercentiles:
    """Percentiles over the last `window` samples (bounded memory however long the session)."""

    def __init__(self, window: int = 2048) -> None:
        self._values: deque[float] = deque(maxlen=window)

    def add(self, value: float) -> None:
        if np.isfinite(value):
            self._values.append(float(value))

    def percentile(self, q: float) -> float:
        if not self._values:
            return float("nan")
        return float(np.percentile(np.fromiter(self._values, dtype=np.float64), q))

    def samples(self) -> list[float]:
        return list(self._values)

    def __len__(self) -> int:
        return len(self._values)


@dataclass
class SessionMetrics:
    """Counters and latency percentiles of one engine session.

    dropped: reason -> count, e.g. "live_queue_full" (the live policy dropped the oldest pending
    frame), "sync_late:cam_01" (a camera message arrived after its group was emitted).
    bodies_by_status: fit status ("fitted", "predicted", ...) -> published body frames.
    stage: stage name -> compute time percentiles; queue: stage name -> time waited in its queue.
    shin_m: knee-to-ankle lengths of the published bodies (a plausibility check: a wrong keypoint
    layout or calibration gives lengths no human has).
    """

    frames_in: int = 0
    frames_out: int = 0
    frames_empty: int = 0
    bodies_out: int = 0
    dropped: Counter = field(default_factory=Counter)
    rejected: Counter = field(default_factory=Counter)
    bodies_by_status: Counter = field(default_factory=Counter)
    end_to_end: RollingPercentiles = field(default_factory=RollingPercentiles)
    stage: dict[str, RollingPercentiles] = field(default_factory=dict)
    queue: dict[str, RollingPercentiles] = field(default_factory=dict)
    shin_m: RollingPercentiles = field(default_factory=RollingPercentiles)
    max_queue_depth: dict[str, int] = field(default_factory=dict)
    started_ns: int = field(default_factory=now_ns)

    def record(self, timing: FrameTiming, statuses: list[str], shins_m: list[float] = ()) -> None:
        """One published frame: its timing, the fit status of each body and their shin lengths."""
        self.frames_out += 1
        self.bodies_out += len(statuses)
        self.bodies_by_status.update(statuses)
        if not statuses:
            self.frames_empty += 1
        self.end_to_end.add(timing.end_to_end_ms)
        for name, ms in timing.stage_ms.items():
            self.stage.setdefault(name, RollingPercentiles()).add(ms)
        for name, ms in timing.queue_ms.items():
            self.queue.setdefault(name, RollingPercentiles()).add(ms)
        for length in shins_m:
            self.shin_m.add(length)
        for name, depth in timing.queue_depth.items():
            self.max_queue_depth[name] = max(self.max_queue_depth.get(name, 0), depth)

    @property
    def elapsed_s(self) -> float:
        return (now_ns() - self.started_ns) / 1e9

    @property
    def fps(self) -> float:
        s = self.elapsed_s
        return self.frames_out / s if s > 0 else 0.0

    def summary(self) -> dict:
        """Plain-dict view (JSON-ready) of the counters and latency percentiles (milliseconds)."""
        return {
            "frames_in": self.frames_in,
            "frames_out": self.frames_out,
            "frames_empty": self.frames_empty,
            "bodies_out": self.bodies_out,
            "bodies_by_status": dict(self.bodies_by_status),
            "fps": round(self.fps, 2),
            "dropped": dict(self.dropped),
            "rejected": dict(self.rejected),
            "latency_ms": {"p50": self.end_to_end.percentile(50), "p99": self.end_to_end.percentile(99)},
            "stage_ms_p50": {k: v.percentile(50) for k, v in self.stage.items()},
            "stage_ms_p99": {k: v.percentile(99) for k, v in self.stage.items()},
            "queue_ms_p50": {k: v.percentile(50) for k, v in self.queue.items()},
            "shin_m_p50": self.shin_m.percentile(50),
            "shin_samples": len(self.shin_m),
            "max_queue_depth": dict(self.max_queue_depth),
        }

    def status_line(self) -> str:
        drops = sum(self.dropped.values())
        return (
            f"frames {self.frames_out}/{self.frames_in}  {self.fps:6.1f} fps  "
            f"latency p50 {self.end_to_end.percentile(50):6.1f} ms p99 {self.end_to_end.percentile(99):6.1f} ms  "
            f"dropped {drops}"
        )
