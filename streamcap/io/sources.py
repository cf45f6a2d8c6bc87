"""Engine sources: where multi-view frames come from.

Every source has a `rig`, a `description` (for SessionInfo.source), `live` (True: frames arrive
in real time and the engine uses the live policy), `total` (frames, when known, for progress
bars) and is an async iterator of `streamcap.results.SourceItem`.

Offline sources wrap a plain iterator of `MultiViewFrame` (OpenPose folders, 4D Association
folders, MCAP recordings, the synthetic studio); reading runs in a worker thread so the event
loop stays free. An MCAP source can be paced (recorded pace × speed), stepped (wait for a
step request before each frame) and started at a time offset. The live Zenoh source lives in
`streamcap.io.zenoh_transport.ZenohCameraSource`.

Every source takes `cameras` (source.cameras, CLI --cameras A,B): only those cameras of its rig are
used (`select_cameras`: the rig keeps its calibration order; an unknown name is a SourceError
listing the rig's cameras). OpenPose folders and 4DA detection files of other cameras are not
read; recorded and studio frames lose the other views.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
from collections.abc import Awaitable, Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from streamcap.cameras.camera import Rig
from streamcap.cameras.time_offsets import load_time_offsets
from streamcap.engine.limits import InputLimits
from streamcap.frames import MultiViewFrame
from streamcap.results import SourceItem, now_ns

SOURCE_KINDS = ("openpose", "video", "4da", "mcap", "studio", "zenoh")

log = logging.getLogger(__name__)


class SourceError(ValueError):
    """A source cannot be opened: the message names the path or option and what was expected."""


def select_cameras(rig: Rig, cameras: Iterable[str] | None, where: str = "source.cameras") -> Rig:
    """The rig restricted to `cameras` (None or empty: the whole rig), in the rig's own (calibration)
    order. SourceError names an unknown or repeated camera and lists the rig's cameras."""
    if not cameras:
        return rig
    wanted = list(cameras)
    unknown = [c for c in wanted if c not in rig.names]
    if unknown:
        raise SourceError(f"{where}: unknown camera{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))}; "
                          f"the calibration has {rig.names}")
    repeated = sorted({c for c in wanted if wanted.count(c) > 1})
    if repeated:
        raise SourceError(f"{where}: camera(s) {repeated} named more than once")
    return Rig(tuple(c for c in rig.cameras if c.name in wanted))


def only_views(frames: Iterable[MultiViewFrame], names: Sequence[str]) -> Iterator[MultiViewFrame]:
    """The frames with only the views (and images, candidate peaks) of cameras `names`."""
    keep = set(names)
    for f in frames:
        images = {c: im for c, im in f.images.items() if c in keep} if f.images else f.images
        candidates = {c: k for c, k in f.candidates.items() if c in keep} if f.candidates else f.candidates
        yield dataclasses.replace(f, views={c: v for c, v in f.views.items() if c in keep}, images=images,
                                  candidates=candidates)


def _cameras_note(cameras, rig: Rig) -> str:
    """Suffix of a source description when a camera subset is selected."""
    return f" (cameras {','.join(rig.names)})" if cameras else ""


class FrameSource:
    """An offline source over an iterator of frames.

    pace: None (as fast as the engine takes them) or a speed factor (1.0 = recorded pace, by the
    frames' timestamps); step: optional coroutine function awaited before each frame (frame by
    frame replay); videos: optional `VideoFrames` whose images are attached to each frame;
    fps: the frames' rate and fps_origin where that number came from (printed in the summary).
    """

    live = False

    def __init__(
        self,
        rig: Rig,
        frames: Iterable[MultiViewFrame],
        description: str,
        total: int | None = None,
        *,
        pace: float | None = None,
        step: Callable[[], Awaitable[bool]] | None = None,
        videos: "VideoFrames | None" = None,
        on_close: Callable[[], None] | None = None,
        fps: float = 0.0,
        fps_origin: str = "",
    ) -> None:
        if pace is not None and pace <= 0:
            raise SourceError(f"{description}: speed must be > 0, got {pace}")
        self.rig = rig
        self._frames = frames
        self.description = description
        self.total = total
        self.pace = pace
        self.step = step
        self.videos = videos
        self._on_close = on_close
        self.fps = fps
        self.fps_origin = fps_origin
        self._reader = ThreadPoolExecutor(max_workers=1, thread_name_prefix="streamcap-source")

    def __aiter__(self):
        return self._iterate()

    async def _iterate(self):
        loop = asyncio.get_running_loop()
        it: Iterator[MultiViewFrame] = iter(self._frames)
        done = object()
        first_ts = start_ns = None
        while True:
            if self.step is not None and not await self.step():
                return
            t0 = now_ns()
            frame = await loop.run_in_executor(self._reader, next, it, done)
            if frame is done:
                return
            if self.videos is not None:
                frame.images = await loop.run_in_executor(self._reader, self.videos.read, frame.index)
            read_ms = (now_ns() - t0) / 1e6
            if self.pace is not None:
                if first_ts is None:
                    first_ts, start_ns = frame.timestamp_ns, now_ns()
                due = start_ns + (frame.timestamp_ns - first_ts) / self.pace
                delay = (due - now_ns()) / 1e9
                if delay > 0:
                    await asyncio.sleep(delay)
            yield SourceItem(frame=frame, received_ns=now_ns(), sync_ms=read_ms)

    async def aclose(self) -> None:
        self._reader.shutdown(wait=False, cancel_futures=True)
        if self.videos is not None:
            self.videos.close()
        if self._on_close is not None:
            self._on_close()


class VideoFrames:
    """One video file per camera, frames aligned by index with the keypoint frames.

    read(index) -> {camera: BGR uint8 (H, W, 3)}; reads sequentially and seeks only on a jump.
    A camera whose video has ended is absent from the dict (and counted in `missing`).
    frame_shifts: {camera: k}: index n reads that camera's video frame n + k (time offsets).
    """

    def __init__(self, paths: dict[str, str | Path], frame_shifts: dict[str, int] | None = None) -> None:
        import cv2

        self._cv2 = cv2
        self._caps = {}
        self._next = {}
        self.missing: dict[str, int] = {}
        self._shifts = {cam: int((frame_shifts or {}).get(cam, 0)) for cam in paths}
        for cam, p in paths.items():
            cap = cv2.VideoCapture(str(p))
            if not cap.isOpened():
                raise SourceError(f"video for camera {cam!r}: cannot open {p}")
            self._caps[cam] = cap
            self._next[cam] = 0

    def read(self, index: int) -> dict[str, np.ndarray]:
        images = {}
        for cam, cap in self._caps.items():
            own = index + self._shifts[cam]
            if own < 0:
                self.missing[cam] = self.missing.get(cam, 0) + 1
                continue
            if self._next[cam] != own:
                cap.set(self._cv2.CAP_PROP_POS_FRAMES, own)
            ok, image = cap.read()
            self._next[cam] = own + 1
            if ok:
                images[cam] = image
            else:
                self.missing[cam] = self.missing.get(cam, 0) + 1
        return images

    @staticmethod
    def rate(paths: dict[str, str | Path]) -> float:
        """The videos' frame rate from their headers (0 when they do not say)."""
        import cv2

        rates = []
        for p in paths.values():
            cap = cv2.VideoCapture(str(p))
            rates.append(cap.get(cv2.CAP_PROP_FPS) if cap.isOpened() else 0.0)
            cap.release()
        return float(max(rates, default=0.0))

    def close(self) -> None:
        for cap in self._caps.values():
            cap.release()


ASSUMED = "assumed: the data does not say; --fps / source.fps sets it"


def resolve_fps(configured: float, found: float, found_origin: str, default: float, where: str) -> tuple[float, str]:
    """The frame rate to use and where it came from: source.fps when set (a warning when the data
    says otherwise), else what the data says (`found` > 0), else `default`, marked assumed."""
    if configured:
        if found and abs(configured - found) > 0.01 * found:
            log.warning("%s: source.fps %g differs from %g in %s; using %g", where, configured, found, found_origin, configured)
        return configured, "source.fps"
    if found:
        return found, found_origin
    return default, ASSUMED


def frame_shifts(time_offsets: str | Path | None, rig: Rig, fps: float, where: str,
                 cameras: Sequence[str] | None = None) -> dict[str, int] | None:
    """A time offsets file (`streamcap calibrate sync`) -> {camera: whole frames at `fps`}: frame n
    reads camera c's frame n + round(offset_c * fps / the file's fps); None without a file."""
    if not time_offsets:
        return None
    offsets, offsets_fps = load_time_offsets(time_offsets)
    unknown = sorted(set(offsets) - set(rig.names))
    if unknown and not cameras:
        raise SourceError(f"{where}: time offsets {time_offsets}: camera(s) {unknown} not in the calibration {rig.names}")
    return {c: round(o * fps / offsets_fps) for c, o in offsets.items() if c in rig.names}


def openpose_source(root: str | Path, calibration: str | Path, layout: str = "auto", fps: float = 0.0,
                    videos: dict[str, str] | None = None, cameras: Sequence[str] | None = None,
                    limits: InputLimits | None = None, time_offsets: str | Path | None = None) -> FrameSource:
    """OpenPose JSON folders (one subfolder per camera) + a calibration file or folder.
    limits: the input caps on file size and people per file (streamcap.engine.limits).

    fps: the frames' rate; 0 = the videos' rate when there are videos, else 30 (assumed).
    layout: "auto" = the 25-point layout the keypoints fit (read_openpose_folder).

    cameras: only these calibration cameras; the folder tree may then hold more camera folders
    (each selected camera must match one folder by name); videos of other cameras are ignored.
    time_offsets: a time offsets file (`streamcap calibrate sync`): frame n reads camera c's file
    n + round(offset_frames), scaled to this source's fps; cameras it does not name are not shifted."""
    from streamcap.cameras.calibration import load_calibration  # lazy: a source loads only its own reader (cv2, mcap, scipy, the studio)
    from streamcap.io.openpose import read_openpose_folder  # lazy: a source loads only its own reader (cv2, mcap, scipy, the studio)

    if not calibration:
        raise SourceError(f"openpose:{root}: a calibration is needed (--calibration FILE|DIR)")
    rig = select_cameras(load_calibration(calibration), cameras, f"openpose:{root}: source.cameras")
    if cameras and videos:
        videos = {c: v for c, v in videos.items() if c in rig.names}
    fps, origin = resolve_fps(fps, VideoFrames.rate(videos) if videos else 0.0, "the videos", 30.0, f"openpose:{root}")
    shifts = frame_shifts(time_offsets, rig, fps, f"openpose:{root}", cameras)
    seq = read_openpose_folder(root, rig, layout=layout, fps=fps, limits=limits, frame_shifts=shifts)
    return FrameSource(rig, seq, f"openpose:{root}" + _cameras_note(cameras, rig) + f", {seq.layout_note}"
                       + (f" (time offsets {time_offsets})" if shifts else ""), total=len(seq),
                       videos=VideoFrames(videos, shifts) if videos else None, fps=fps, fps_origin=origin)


def video_source(spec: str | Path, calibration: str | Path, fps: float = 0.0, cameras: Sequence[str] | None = None,
                 detector=None, time_offsets: str | Path | None = None) -> FrameSource:
    """One video per calibration camera (a folder, or a glob pattern), detected with the built-in
    detector (`detector`: a streamcap.detect.DetectorConfig). Videos pair with cameras by name like
    OpenPose folders; cameras: only these calibration cameras (then every one needs its video).
    time_offsets: as openpose_source's (each camera's video shifted by whole frames)."""
    from streamcap.cameras.calibration import load_calibration  # lazy: a source loads only its own reader (cv2, mcap, scipy, the studio)
    from streamcap.io.video import VideoDetections, VideoError, find_videos, match_videos  # lazy: a source loads only its own reader (cv2, mcap, scipy, the studio)

    if not calibration:
        raise SourceError(f"video:{spec}: a calibration is needed (--calibration FILE|DIR)")
    rig = select_cameras(load_calibration(calibration), cameras, f"video:{spec}: source.cameras")
    try:
        videos = match_videos(find_videos(spec), rig.names)
        shifts = frame_shifts(time_offsets, rig, fps or VideoFrames.rate(videos) or 30.0, f"video:{spec}", cameras)
        frames = VideoDetections(videos, detector, fps=fps, frame_shifts=shifts)
    except VideoError as e:
        raise SourceError(f"video:{spec}: {e}") from None
    return FrameSource(rig, frames, f"video:{spec}" + _cameras_note(cameras, rig), total=len(frames), on_close=frames.close,
                       fps=frames.fps, fps_origin="source.fps" if fps else "the videos")


def fourdassoc_source(root: str | Path, fps: float = 0.0, cameras: Sequence[str] | None = None) -> FrameSource:
    """A folder laid out like shelf-4dassoc (calibration.json + detection/); cameras: only these views.
    fps: 0 = 25 (Shelf's rate; the files do not say)."""
    from streamcap.io.fourdassoc import load_fourdassoc_dataset  # lazy: a source loads only its own reader (cv2, mcap, scipy, the studio)

    fps, origin = resolve_fps(fps, 0.0, "", 25.0, f"4da:{root}")
    rig, frames = load_fourdassoc_dataset(root, fps=fps, cameras=cameras)
    return FrameSource(rig, frames, f"4da:{root}" + _cameras_note(cameras, rig), total=len(frames), fps=fps, fps_origin=origin)


def studio_source(scene: str = "hug", views: int = 8, people: int = 2, frames: int = 120, seed: int = 0,
                  fps: float = 0.0, detector: str = "realistic", cameras: Sequence[str] | None = None,
                  speed: float | None = None) -> FrameSource:
    """The synthetic studio (streamcap.studio.stream_scene): a simulated take, no files needed,
    simulated while it is read (the first frame comes after at most studio.STREAM_TAKE_FRAMES
    frames of motion, whatever `frames`). cameras: only these of its `views` cameras (cam00, cam01, ...); fps: the rate it
    simulates at (0 = 30); speed: None = as fast as possible, else the scene's frame rate times `speed` (1.0: a live take)."""
    from streamcap.studio import stream_scene  # lazy: a source loads only its own reader (cv2, mcap, scipy, the studio)

    origin = "source.fps" if fps else "the studio's default"
    fps = fps or 30.0
    studio_rig, stream = stream_scene(scene, num_people=people, num_views=views, num_frames=frames, fps=fps, seed=seed,
                                      detector=detector)
    rig = select_cameras(studio_rig, cameras, f"studio:{scene}: source.cameras")
    description = f"studio:{scene}:{people}p{views}v:seed{seed}" + _cameras_note(cameras, rig)
    return FrameSource(rig, only_views(stream, rig.names) if cameras else stream, description, total=frames, pace=speed,
                       fps=fps, fps_origin=origin)


def recorded_frames(reader, start_ns: int | None = None) -> Iterator[MultiViewFrame]:
    """Input frames of an open RecordingReader, in capture order, from `start_ns` (log time)."""
    from streamcap.io.convert import frame_from_proto  # lazy: a source loads only its own reader (cv2, mcap, scipy, the studio)
    from streamcap.io.recording import TOPIC_INPUT_FRAMES  # lazy: a source loads only its own reader (cv2, mcap, scipy, the studio)

    where = f"{reader.path} {TOPIC_INPUT_FRAMES}"
    for m in reader.messages(TOPIC_INPUT_FRAMES, starting_at=start_ns):
        try:
            yield frame_from_proto(m.message, where=where)
        except ValueError as e:  # a malformed recorded frame is replayed empty, with the reason counted
            yield MultiViewFrame(index=int(m.message.frame_index), timestamp_ns=int(m.message.timestamp_ns),
                                 views={}, rejected=[f"{where}: invalid frame: {e}"])


def recorded_fps(reader, frames: int = 31) -> float:
    """The frame rate of a recording's input frames: the median interval of the first `frames`
    timestamps (0 when fewer than two frames)."""
    from streamcap.io.recording import TOPIC_INPUT_FRAMES  # lazy: a source loads only its own reader (cv2, mcap, scipy, the studio)

    stamps = [m.message.timestamp_ns for _, m in zip(range(frames), reader.messages(TOPIC_INPUT_FRAMES))]
    intervals = np.diff(np.asarray(stamps, dtype=np.float64))
    intervals = intervals[intervals > 0]
    return round(1e9 / float(np.median(intervals)), 3) if intervals.size else 0.0


def mcap_source(path: str | Path, *, speed: float | None = None, step: Callable[[], Awaitable[bool]] | None = None,
                start_s: float = 0.0, cameras: Sequence[str] | None = None) -> FrameSource:
    """The input frames of a streamcap recording. speed: None = as fast as possible, else the
    recorded pace times `speed`; step: awaited before each frame; start_s: seek to this many
    seconds after the first input frame; cameras: only these cameras of the recorded rig."""
    from streamcap.io.convert import rig_from_proto  # lazy: a source loads only its own reader (cv2, mcap, scipy, the studio)
    from streamcap.io.recording import TOPIC_INPUT_FRAMES, RecordingReader  # lazy: a source loads only its own reader (cv2, mcap, scipy, the studio)

    if not Path(path).is_file():
        raise SourceError(f"replay: recording not found: {path}")
    reader = RecordingReader(path)
    info = reader.session_info()
    rig = select_cameras(rig_from_proto(info.rig, where=str(path)), cameras, f"replay:{path}: source.cameras")
    summary = reader.summary()
    total = summary.message_counts.get(TOPIC_INPUT_FRAMES, 0)
    if total == 0:
        raise SourceError(f"replay: {path} has no {TOPIC_INPUT_FRAMES} messages to replay")
    if summary.truncated:
        log.warning("%s is truncated (the writer did not finish): replaying its %d complete input frames (%s)",
                    path, total, summary.recovery_note)
    start_ns = None
    if start_s:
        first = next(reader.messages(TOPIC_INPUT_FRAMES)).log_time_ns
        start_ns = first + int(start_s * 1e9)
        if start_ns > summary.end_ns:  # the last frame's log time ends the recording
            raise SourceError(f"replay: --from {start_s:g} s is past the end of {path} "
                              f"(its input frames span {(summary.end_ns - first) / 1e9:.2f} s)")
    frames = recorded_frames(reader, start_ns)
    source = FrameSource(rig, only_views(frames, rig.names) if cameras else frames, f"replay:{path}" + _cameras_note(cameras, rig), total=total,
                         pace=speed, step=step, fps=recorded_fps(reader), fps_origin="the recording's timestamps")
    source.clock_start_ns = info.start_time_ns
    return source
