"""Engine sources: where multi-view frames come from.

Every source has a `rig`, a `description` (for SessionInfo.source), `live` (True: frames arrive
in real time and the engine uses the live policy), `total` (frames, when known, for progress
bars) and is an async iterator of `streamcap.engine.pipeline.SourceItem`.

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
from collections.abc import Awaitable, Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from streamcap.cameras.camera import Rig
from streamcap.engine.metrics import now_ns
from streamcap.engine.pipeline import SourceItem
from streamcap.frames import MultiViewFrame

SOURCE_KINDS = ("openpose", "4da", "mcap", "studio", "zenoh")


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
    """The frames with only the views (and images) of cameras `names`."""
    keep = set(names)
    for f in frames:
        images = {c: im for c, im in f.images.items() if c in keep} if f.images else f.images
        yield dataclasses.replace(f, views={c: v for c, v in f.views.items() if c in keep}, images=images)


def _cameras_note(cameras, rig: Rig) -> str:
    """Suffix of a source description when a camera subset is selected."""
    return f" (cameras {','.join(rig.names)})" if cameras else ""


class FrameSource:
    """An offline source over an iterator of frames.

    pace: None (as fast as the engine takes them) or a speed factor (1.0 = recorded pace, by the
    frames' timestamps); step: optional coroutine function awaited before each frame (frame by
    frame replay); videos: optional `VideoFrames` whose images are attached to each frame.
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

    def close(self) -> None:
        for cap in self._caps.values():
            cap.release()


def openpose_source(root: str | Path, calibration: str | Path, layout: str = "body25", fps: float = 30.0,
                    videos: dict[str, str] | None = None, cameras: Sequence[str] | None = None,
                    time_offsets: str | Path | None = None) -> FrameSource:
    """OpenPose JSON folders (one subfolder per camera) + a calibration file or folder.

    cameras: only these calibration cameras; the folder tree may then hold more camera folders
    (each selected camera must match one folder by name); videos of other cameras are ignored.
    time_offsets: a time offsets file (`streamcap calibrate sync`): frame n reads camera c's file
    n + round(offset_frames), scaled to this source's fps; cameras it does not name are not shifted."""
    from streamcap.calibrate.sync import load_time_offsets
    from streamcap.cameras.calibration import load_calibration
    from streamcap.io.openpose import read_openpose_folder

    if not calibration:
        raise SourceError(f"openpose:{root}: a calibration is needed (--calibration FILE|DIR)")
    rig = select_cameras(load_calibration(calibration), cameras, f"openpose:{root}: source.cameras")
    if cameras and videos:
        videos = {c: v for c, v in videos.items() if c in rig.names}
    shifts = None
    if time_offsets:
        offsets, offsets_fps = load_time_offsets(time_offsets)
        unknown = sorted(set(offsets) - set(rig.names))
        if unknown and not cameras:
            raise SourceError(f"openpose:{root}: time offsets {time_offsets}: camera(s) {unknown} not in the calibration {rig.names}")
        shifts = {c: round(o * fps / offsets_fps) for c, o in offsets.items() if c in rig.names}
    seq = read_openpose_folder(root, rig, layout=layout, fps=fps, frame_shifts=shifts)
    return FrameSource(rig, seq, f"openpose:{root}" + _cameras_note(cameras, rig) + (f" (time offsets {time_offsets})" if shifts else ""), total=len(seq),
                       videos=VideoFrames(videos, shifts) if videos else None)


def fourdassoc_source(root: str | Path, fps: float = 25.0, cameras: Sequence[str] | None = None) -> FrameSource:
    """A folder laid out like shelf-4dassoc (calibration.json + detection/); cameras: only these views."""
    from streamcap.io.fourdassoc import load_fourdassoc_dataset

    rig, frames = load_fourdassoc_dataset(root, fps=fps, cameras=cameras)
    return FrameSource(rig, frames, f"4da:{root}" + _cameras_note(cameras, rig), total=len(frames))


def studio_source(scene: str = "hug", views: int = 8, people: int = 2, frames: int = 120, seed: int = 0,
                  fps: float = 30.0, detector: str = "realistic", cameras: Sequence[str] | None = None) -> FrameSource:
    """The synthetic studio (streamcap.studio.render_scene): a simulated take, no files needed.
    cameras: only these of its `views` cameras (cam00, cam01, ...)."""
    from streamcap.studio import render_scene

    capture = render_scene(scene, num_people=people, num_views=views, num_frames=frames, fps=fps, seed=seed, detector=detector)
    rig = select_cameras(capture.rig, cameras, f"studio:{scene}: source.cameras")
    description = f"studio:{scene}:{people}p{views}v:seed{seed}" + _cameras_note(cameras, rig)
    frames_ = list(only_views(capture.frames, rig.names)) if cameras else capture.frames
    return FrameSource(rig, frames_, description, total=len(frames_))


def recorded_frames(reader, start_ns: int | None = None) -> Iterator[MultiViewFrame]:
    """Input frames of an open RecordingReader, in capture order, from `start_ns` (log time)."""
    from streamcap.io.convert import frame_from_proto
    from streamcap.io.recording import TOPIC_INPUT_FRAMES

    where = f"{reader.path} {TOPIC_INPUT_FRAMES}"
    for m in reader.messages(TOPIC_INPUT_FRAMES, starting_at=start_ns):
        try:
            yield frame_from_proto(m.message, where=where)
        except ValueError as e:  # a malformed recorded frame is replayed empty, with the reason counted
            yield MultiViewFrame(index=int(m.message.frame_index), timestamp_ns=int(m.message.timestamp_ns),
                                 views={}, rejected=[f"{where}: invalid frame: {e}"])


def mcap_source(path: str | Path, *, speed: float | None = None, step: Callable[[], Awaitable[bool]] | None = None,
                start_s: float = 0.0, cameras: Sequence[str] | None = None) -> FrameSource:
    """The input frames of a streamcap recording. speed: None = as fast as possible, else the
    recorded pace times `speed`; step: awaited before each frame; start_s: seek to this many
    seconds after the first input frame; cameras: only these cameras of the recorded rig."""
    from streamcap.io.convert import rig_from_proto
    from streamcap.io.recording import TOPIC_INPUT_FRAMES, RecordingReader

    if not Path(path).is_file():
        raise SourceError(f"replay: recording not found: {path}")
    reader = RecordingReader(path)
    info = reader.session_info()
    rig = select_cameras(rig_from_proto(info.rig, where=str(path)), cameras, f"replay:{path}: source.cameras")
    summary = reader.summary()
    total = summary.message_counts.get(TOPIC_INPUT_FRAMES, 0)
    if total == 0:
        raise SourceError(f"replay: {path} has no {TOPIC_INPUT_FRAMES} messages to replay")
    start_ns = None
    if start_s:
        first = next(reader.messages(TOPIC_INPUT_FRAMES)).log_time_ns
        start_ns = first + int(start_s * 1e9)
    frames = recorded_frames(reader, start_ns)
    source = FrameSource(rig, only_views(frames, rig.names) if cameras else frames, f"replay:{path}" + _cameras_note(cameras, rig), total=total,
                         pace=speed, step=step)
    source.clock_start_ns = info.start_time_ns
    return source
