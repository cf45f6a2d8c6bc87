"""The asyncio pipeline: source -> [ingress queue] -> associate/track -> fit -> publish -> sinks.

Each compute stage runs in its own single-thread executor, so its state (tracker, fitter warm
starts, open files) is touched by one thread, frames stay in order, and the event loop — source
I/O, Zenoh callbacks, signal handling — never waits on a solve. Stages are joined by bounded
queues.

Policies:
- ``replay``: every frame is processed; the source waits when the ingress queue is full, so the
  output is deterministic (same input -> identical body frames).
- ``live``: nothing upstream ever waits; when a stage's queue is full the oldest pending frame is
  dropped and counted ("live_queue_full" at the ingress, "live_queue_full:<stage>" further in),
  so the engine never falls behind real time by more than one frame per queue slot. A birth (a
  person's first fit, ~40 ms of CPU: more than a 30 fps frame) is only started when the fit stage
  has slack — it was idle when the frame reached it and no newer frame waits — and then for at
  most `live_births_per_frame` people; otherwise the new person goes out triangulated for that
  frame and is fitted in a later one (`Fitter.fit`'s max_births). Replay fits every birth at once.

Association and tracking share one worker (the update of frame t must precede the association of
frame t+1); with a tracker that exposes both halves (`associate(frame)`, `update(frame,
association)`, as `streamcap.tracking.Tracker` does) they are timed as the "associate" and "track"
stages, otherwise `step(frame)` is timed as "track".

Every frame carries its `FrameTiming`; the publish stage encodes the frame once and hands the
same messages to every sink (what a Zenoh subscriber receives is what the MCAP log holds).
"""

from __future__ import annotations

import asyncio
import gc
import logging
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Protocol

from streamcap.engine.limits import OVER_CAP, InputLimits, cap_frame
from streamcap.engine.metrics import SessionMetrics
from streamcap.engine.stages import Fitter, Tracker, TriangulatedPassThrough, shin_lengths
from streamcap.results import FitStatus, FrameTiming, ProcessedFrame, SourceItem, is_published, now_ns

log = logging.getLogger(__name__)

POLICIES = ("replay", "live")
STAGES = ("track", "fit", "publish")
# live: a fit stage without slack this many frames in a row is behind anyway (frames are dropped
# in front of it); a new person is then fitted rather than left triangulated for as long as that lasts
LIVE_BIRTH_MAX_WAIT_FRAMES = 30


class FrameSink(Protocol):
    """What the publish stage drives (streamcap.io.sinks implements it)."""

    def write(self, result: ProcessedFrame) -> None: ...

    def write_stats(self, metrics: SessionMetrics, queues: dict[str, tuple[int, int]]) -> None: ...

    def close(self) -> None: ...


def rejection_key(reason: str) -> str:
    """A reader's "<camera>: <what happened>" message -> a countable key "<camera>: missing",
    "<camera>: over_cap" (streamcap.engine.limits) or "<camera>: invalid" (the full messages stay
    in the frame and the log)."""
    where, _, what = reason.partition(":")
    if OVER_CAP in what:
        kind = "over_cap"
    else:
        kind = "missing" if ("no file" in what or "missing" in what) else "invalid"
    return f"{where.strip()}: {kind}"


class _StageQueue:
    """Bounded queue in front of a stage, with the live or replay policy. Live: a put into a full
    queue drops the oldest pending frame and counts it under `drop_reason`."""

    def __init__(self, capacity: int, policy: str, metrics: SessionMetrics, drop_reason: str) -> None:
        self.capacity = capacity
        self.policy = policy
        self.metrics = metrics
        self.drop_reason = drop_reason
        self._items: deque = deque()
        self._not_empty = asyncio.Event()
        self._not_full = asyncio.Event()
        self._not_full.set()

    def qsize(self) -> int:
        """Frames waiting (the end-of-stream sentinel is not one)."""
        return len(self._items) - (bool(self._items) and self._items[-1] is None)

    async def put(self, item: Any) -> None:
        if item is not None and len(self._items) >= self.capacity:
            if self.policy == "live":
                self._items.popleft()
                self.metrics.dropped[self.drop_reason] += 1
            else:
                while len(self._items) >= self.capacity:
                    self._not_full.clear()
                    await self._not_full.wait()
        self._items.append(item)
        self._not_empty.set()

    async def get(self) -> Any:
        while not self._items:
            self._not_empty.clear()
            await self._not_empty.wait()
        item = self._items.popleft()
        self._not_full.set()
        return item


class Pipeline:
    """source: an async iterator of `SourceItem`s (streamcap.io.sources); tracker: association +
    tracking; fitter: `Fitter`; sinks: `FrameSink`s; policy: "replay" or "live"; queue_size:
    capacity of every inter-stage queue (live: of the first; live_stage_slots: of the fit and publish
    stages' queues, whose overflow drops the oldest frame, counted); live_births_per_frame: live,
    new people fitted in a frame with slack (0: all, in every frame); stats_every: frames between statistics messages;
    stats_interval_s: a statistics message also goes out when this long passed without one, frames
    or not (an outage or garbage-only input is reported while it lasts); limits: the input caps
    (`streamcap.engine.limits`), applied to every frame before tracking; on_frame: optional
    callback after each published frame (progress bars, status lines)."""

    def __init__(
        self,
        source,
        tracker: Tracker,
        fitter: Fitter,
        sinks: list[FrameSink],
        *,
        policy: str = "replay",
        queue_size: int = 4,
        live_stage_slots: int = 2,
        live_births_per_frame: int = 1,
        max_frames: int | None = None,
        stats_every: int = 30,
        stats_interval_s: float = 1.0,
        limits: InputLimits | None = None,
        on_frame: Callable[[ProcessedFrame, SessionMetrics], None] | None = None,
    ) -> None:
        if policy not in POLICIES:
            raise ValueError(f"engine policy: expected one of {POLICIES}, got {policy!r}")
        if queue_size < 1:
            raise ValueError(f"engine queue_size: expected >= 1, got {queue_size}")
        if live_stage_slots < 1:
            raise ValueError(f"engine live_stage_slots: expected >= 1, got {live_stage_slots}")
        if live_births_per_frame < 0:
            raise ValueError(f"engine live_births_per_frame: expected >= 0, got {live_births_per_frame}")
        self.source = source
        self.tracker = tracker
        self.fitter = fitter
        self.sinks = list(sinks)
        self.policy = policy
        self.queue_size = queue_size
        self.live_stage_slots = live_stage_slots
        self.live_births_per_frame = live_births_per_frame
        self.max_frames = max_frames
        self.stats_every = max(1, stats_every)
        self.stats_interval_s = float(stats_interval_s)
        self.limits = limits or InputLimits()
        self.on_frame = on_frame
        self._last_stats_ns = now_ns()
        self.metrics = SessionMetrics()
        self._stop = asyncio.Event()
        self._queues: dict[str, Any] = {}
        self._busy = dict.fromkeys(STAGES, False)  # stage -> working on a frame now (event loop's view)
        self._births_withheld = 0  # live: frames in a row the fit stage had no slack for a birth
        self._sequence = 0

    def request_stop(self) -> None:
        """Finish the frames already inside the pipeline, then close every sink (signal-safe)."""
        self._stop.set()

    def queue_depths(self) -> dict[str, tuple[int, int]]:
        """{queue name: (depth, capacity)} now."""
        return {name: (q.qsize(), q.capacity) for name, q in self._queues.items()}

    async def run(self) -> SessionMetrics:
        """Run until the source ends, `max_frames` frames were read, or `request_stop()`; always
        closes the sinks."""
        # live: few slots between stages, so a slow stage soon takes the newest frame (latency stays
        # near a stage time or two instead of a queue's worth)
        inner = self.live_stage_slots if self.policy == "live" else self.queue_size
        self._queues = {
            "track": _StageQueue(self.queue_size, self.policy, self.metrics, "live_queue_full"),
            "fit": _StageQueue(inner, self.policy, self.metrics, "live_queue_full:fit"),
            "publish": _StageQueue(inner, self.policy, self.metrics, "live_queue_full:publish"),
        }
        executors = {name: ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"streamcap-{name}") for name in STAGES}
        stage_fns = {"track": self._track, "fit": self._fit, "publish": self._publish}
        # What exists now (modules, models, compiled kernels: ~200k objects) lives as long as the run;
        # frozen, the cyclic collector's full passes skip it instead of stalling a frame for ~0.1 s
        # about once a minute. (No gc.collect() first: it would stall the start by as much.)
        gc.freeze()
        ticker = None
        try:
            workers = [
                asyncio.create_task(self._stage(name, stage_fns[name], executors[name], nxt))
                for name, nxt in zip(STAGES, (*STAGES[1:], None))
            ]
            feeder = asyncio.create_task(self._feed())
            ticker = asyncio.create_task(self._stats_timer(executors["publish"]))
            stopper = asyncio.create_task(self._stop.wait())
            done, _ = await asyncio.wait({feeder, stopper, *workers}, return_when=asyncio.FIRST_COMPLETED)
            if stopper in done:  # stop requested: stop reading, finish what is inside
                while not feeder.done():
                    # repeated: on Python 3.11 asyncio.wait_for (the live source's poll) swallows a
                    # cancel that meets a finished wait (CPython gh-86296), and a live source
                    # then reads on forever
                    feeder.cancel()
                    await asyncio.wait({feeder}, timeout=0.5)
            # the feeder always ends the stream with a sentinel, so the stages drain and return
            done, pending = await asyncio.wait({feeder, *workers}, return_when=asyncio.FIRST_EXCEPTION)
            stopper.cancel()
            failed = [t for t in done if not t.cancelled() and t.exception() is not None]
            if failed:
                for t in pending | {feeder}:
                    t.cancel()
                await asyncio.gather(*pending, feeder, return_exceptions=True)
                raise failed[0].exception()
        finally:
            if ticker is not None:
                ticker.cancel()
            gc.unfreeze()
            await asyncio.get_running_loop().run_in_executor(executors["publish"], self._close_sinks)
            for ex in executors.values():
                ex.shutdown(wait=True)
            aclose = getattr(self.source, "aclose", None)
            if aclose is not None:
                await aclose()
        return self.metrics

    async def _feed(self) -> None:
        queue = self._queues["track"]
        try:
            async for item in self.source:
                self.metrics.frames_in += 1
                timing = FrameTiming(received_ns=item.received_ns)
                timing.stage_ms["sync"] = item.sync_ms
                item.frame = cap_frame(item.frame, self.limits)
                for reason in item.frame.rejected:
                    self.metrics.rejected[rejection_key(reason)] += 1
                timing.queue_depth["track"] = queue.qsize()
                await queue.put((ProcessedFrame(frame=item.frame, timing=timing), now_ns()))
                if self.max_frames is not None and self.metrics.frames_in >= self.max_frames:
                    break
        finally:
            await queue.put(None)  # never blocks: the sentinel bypasses the capacity

    async def _stage(self, name: str, fn, executor: ThreadPoolExecutor, next_name: str | None) -> None:
        loop = asyncio.get_running_loop()
        q_in = self._queues[name]
        q_out = self._queues[next_name] if next_name else None
        while True:
            entry = await q_in.get()
            if entry is None:
                if q_out is not None:
                    await q_out.put(None)
                return
            result, enqueued_ns = entry
            start = now_ns()
            result.timing.queue_ms[name] = (start - enqueued_ns) / 1e6
            self._busy[name] = True
            try:
                await loop.run_in_executor(executor, fn, result)
            finally:
                self._busy[name] = False
            # a stage body that timed itself (track split into associate + track) keeps its numbers
            result.timing.stage_ms.setdefault(name, (now_ns() - start) / 1e6)
            if q_out is not None:
                result.timing.queue_depth[next_name] = q_out.qsize()
                result.timing.stage_busy[next_name] = self._busy[next_name]
                await q_out.put((result, now_ns()))
            else:
                self.metrics.record(result.timing, [FitStatus(p.status).value for p in result.people],
                                    [s for p in result.people for s in shin_lengths(p.keypoints3d)])
                if self.metrics.frames_out % self.stats_every == 0:
                    await loop.run_in_executor(executor, self._write_stats)
                if self.on_frame is not None:
                    self.on_frame(result, self.metrics)

    # -- stage bodies (each runs in its own worker thread) --------------------------------------

    def _track(self, result: ProcessedFrame) -> None:
        try:
            self._track_frame(result)
        except Exception as e:  # one bad frame is counted and skipped; the session goes on
            cancel = getattr(self.tracker, "cancel", None)
            if callable(cancel):
                cancel()
            self._stage_failed("track", result, e)
            result.tracked = []

    def _fit(self, result: ProcessedFrame) -> None:
        published = [p for p in result.tracked if is_published(p)]
        max_births = self._max_births(result.timing)
        try:
            result.people = list(self.fitter.fit(published, result.frame, max_births)) if published else []
        except Exception as e:  # the frame goes out with its triangulated keypoints instead
            self._stage_failed("fit", result, e)
            result.people = list(TriangulatedPassThrough().fit(published, result.frame))

    def _max_births(self, timing: FrameTiming) -> int | None:
        """The births this frame's fit may start (None: all). Live: `live_births_per_frame` when
        the fit stage has slack — it was idle when the frame reached it and no newer frame waits
        behind it — else 0 (a birth would make this frame late and the next ones wait or drop),
        until LIVE_BIRTH_MAX_WAIT_FRAMES frames in a row had none."""
        if self.policy != "live" or not self.live_births_per_frame:
            return None
        slack = not timing.stage_busy.get("fit") and not timing.queue_depth.get("fit") and not self._queues["fit"].qsize()
        if slack or self._births_withheld >= LIVE_BIRTH_MAX_WAIT_FRAMES:
            self._births_withheld = 0
            return self.live_births_per_frame
        self._births_withheld += 1
        return 0

    def _stage_failed(self, stage: str, result: ProcessedFrame, error: Exception) -> None:
        reason = f"stage_error:{stage}"
        if not self.metrics.rejected[reason]:  # the first one with its traceback, the rest counted
            log.warning("%s failed on frame %d (counted as %s, frame skipped)", stage, result.frame.index, reason,
                        exc_info=error)
        self.metrics.rejected[reason] += 1

    def _track_frame(self, result: ProcessedFrame) -> None:
        frame, tracker = result.frame, self.tracker
        if callable(getattr(tracker, "associate", None)) and callable(getattr(tracker, "update", None)):
            start = now_ns()
            association = tracker.associate(frame)
            mid = now_ns()
            out = tracker.update(frame, association)
            result.timing.stage_ms["associate"] = (mid - start) / 1e6
            result.timing.stage_ms["track"] = (now_ns() - mid) / 1e6
        else:
            out = tracker.step(frame)
        result.tracked = list(getattr(out, "people", out))  # a tracker TrackedFrame or a plain list

    def _publish(self, result: ProcessedFrame) -> None:
        result.sequence = self._sequence
        self._sequence += 1
        for sink in self.sinks:
            sink.write(result)
        result.timing.published_ns = now_ns()

    async def _stats_timer(self, executor: ThreadPoolExecutor) -> None:
        """Statistics every stats_interval_s even when no frame comes (run on the publish thread,
        like the per-frame ones)."""
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(self.stats_interval_s)
            if (now_ns() - self._last_stats_ns) / 1e9 >= self.stats_interval_s:
                await loop.run_in_executor(executor, self._write_stats)

    def _write_stats(self) -> None:
        self._last_stats_ns = now_ns()
        queues = self.queue_depths()
        for sink in self.sinks:
            sink.write_stats(self.metrics, queues)

    def _close_sinks(self) -> None:
        errors = []
        try:
            self._write_stats()
        except Exception as e:  # a failing sink must not keep the others from closing
            errors.append(e)
        for sink in self.sinks:
            try:
                sink.close()
            except Exception as e:
                errors.append(e)
        if errors:
            raise errors[0]
