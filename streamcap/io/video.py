"""Video files in, 2D detections out: one video per camera, the built-in detector on every frame.

`find_videos` lists a folder's videos (or a glob's); `match_videos` pairs them with calibration
cameras by name exactly as OpenPose folders are paired (`streamcap.io.openpose.match_camera_folders`:
"cam01.mp4" is camera "cam_01"). `VideoDetections` decodes and detects each camera's video in its
own worker thread (OpenCV's decoder and the TFLite interpreter release the GIL, so cameras run on
separate cores) and yields `MultiViewFrame`s in frame order, with the images attached for the
association's appearance descriptors. Frame rate and frame count come from the files.

Bad input never stops the other cameras: a video that ends early (shorter, or truncated) leaves
that camera's later views empty with a "missing" reason naming the camera; a frame the detector
fails on is an empty view with an "invalid" reason; both are counted in `VideoStats`. A video
that cannot be opened at all is a `VideoError` naming the camera and the file.
"""

from __future__ import annotations

import glob
import logging
import queue
import threading
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np

from streamcap.detect.detector import DetectorConfig, WholeBodyDetector
from streamcap.frames import Detection2D, MultiViewFrame
from streamcap.io.openpose import match_camera_folders, write_openpose_json

log = logging.getLogger(__name__)

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")
_QUEUE_FRAMES = 4  # frames a camera's worker may run ahead of the slowest camera


class VideoError(ValueError):
    """A video cannot be used; the message names the camera or file and what was expected."""


@dataclass(frozen=True)
class VideoInfo:
    path: Path
    fps: float
    frames: int
    size: tuple[int, int]


def probe_video(path: str | Path) -> VideoInfo:
    """Frame rate, frame count and size of a video (VideoError when it cannot be decoded)."""
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise VideoError(f"{path}: cannot open the video (missing, unreadable or not a video)")
        ok, image = cap.read()
        if not ok:
            raise VideoError(f"{path}: no frame could be decoded (empty or truncated video)")
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        return VideoInfo(Path(path), fps, frames, (image.shape[1], image.shape[0]))
    finally:
        cap.release()


def find_videos(spec: str | Path) -> list[Path]:
    """A folder's video files (by suffix), or the files a glob pattern matches, sorted."""
    p = Path(spec)
    if p.is_dir():
        found = sorted(f for f in p.iterdir() if f.suffix.lower() in VIDEO_SUFFIXES)
        if not found:
            raise VideoError(f"{spec}: no video files ({', '.join(VIDEO_SUFFIXES)}) in the folder")
        return found
    found = sorted(Path(f) for f in glob.glob(str(spec)) if Path(f).is_file())
    if not found:
        raise VideoError(f"{spec}: no folder and no file matches this pattern")
    return found


def match_videos(paths: Sequence[Path], camera_names: Sequence[str]) -> dict[str, Path]:
    """{camera: video} by file stem, with the OpenPose folders' tolerant name matching."""
    by_stem = {p.stem: p for p in paths}
    if len(by_stem) != len(paths):
        raise VideoError(f"videos with the same name in different folders: {sorted(map(str, paths))}")
    def for_videos(message: str) -> str:
        return message.replace("OpenPose folders", "videos").replace("folder", "video")

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            pairs = match_camera_folders(list(by_stem), camera_names)
    except ValueError as e:
        raise VideoError(for_videos(str(e))) from None
    for w in caught:
        warnings.warn(for_videos(str(w.message)), stacklevel=2)
    return {cam: by_stem[stem] for cam, stem in pairs.items()}


@dataclass
class VideoStats:
    """Counts of one pass: frames yielded, detections, and per camera views missing / rejected."""

    frames: int = 0
    detections: int = 0
    missing: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)

    def summary(self) -> str:
        return (f"{self.frames} frames, {self.detections} detections, missing views {self.missing or 'none'}, "
                f"rejected views {self.rejected or 'none'}")


_END = object()


def _put(q: queue.Queue, item, stop: threading.Event) -> bool:
    """Put, waiting while the consumer is behind; False once the consumer has stopped."""
    while not stop.is_set():
        try:
            q.put(item, timeout=0.2)
            return True
        except queue.Full:
            continue
    return False


def _get(q: queue.Queue, stop: threading.Event):
    """The next item, or _END once the pass is stopped (close() while waiting)."""
    while not stop.is_set():
        try:
            return q.get(timeout=0.2)
        except queue.Empty:
            continue
    return _END


class VideoDetections:
    """Iterable of MultiViewFrame over one video per camera (see the module docstring).

    videos: {camera: path} in rig order; detector: a `streamcap.detect.DetectorConfig`; fps: the
    frame rate for timestamps (0: the first video's); images: attach the decoded images to frames;
    frame_shifts: {camera: k}: frame n holds that camera's video frame n + k (time offsets between
    unsynchronised cameras, as the OpenPose source applies them; a frame before a video's start
    is a missing view).
    `total` (the longest video's frame count), `fps`, `infos` and `stats` describe it; during a pass
    `ended` maps each camera whose video has ended to its number of frames."""

    def __init__(self, videos: dict[str, Path], detector=None, fps: float = 0.0, images: bool = True,
                 frame_shifts: dict[str, int] | None = None) -> None:
        self.videos = {cam: Path(p) for cam, p in videos.items()}
        self.frame_shifts = {cam: int((frame_shifts or {}).get(cam, 0)) for cam in self.videos}
        self.infos: dict[str, VideoInfo] = {}
        for cam, p in self.videos.items():
            try:
                self.infos[cam] = probe_video(p)
            except VideoError as e:
                raise VideoError(f"camera {cam!r}: {e}") from None
        rates = {cam: i.fps for cam, i in self.infos.items()}
        self.fps = float(fps) or next(iter(rates.values())) or 30.0
        if len({round(r, 3) for r in rates.values()}) > 1:
            log.warning("videos differ in frame rate %s; frames are paired by index at %.3f frames/s", rates, self.fps)
        self.total = max(i.frames - self.frame_shifts[cam] for cam, i in self.infos.items())
        self.images = images
        self._config = detector or DetectorConfig()
        # built here so a missing model fails before any thread starts
        self._detectors = {cam: WholeBodyDetector(self._config) for cam in self.videos}
        self.stats = VideoStats()
        self.ended: dict[str, int] = {}
        self._stop = threading.Event()

    def __len__(self) -> int:
        return self.total

    def close(self) -> None:
        """Stop the decoding workers of a pass that was not read to its end."""
        self._stop.set()

    def _worker(self, cam: str, out: queue.Queue, stop: threading.Event) -> None:
        detector = self._detectors[cam]
        cap = cv2.VideoCapture(str(self.videos[cam]))
        index = 0
        for _ in range(max(self.frame_shifts[cam], 0)):  # this camera started earlier: skip ahead
            cap.grab()
        try:
            while not stop.is_set():
                ok, image = cap.read()
                if not ok:
                    break
                try:
                    item = (detector.detect(image), None)
                except Exception as e:  # one bad frame is an empty view, the video goes on
                    item = ([], f"{cam}: frame {index}: detector failed on {self.videos[cam]} ({e})")
                if not _put(out, (*item, image if self.images else None), stop):
                    break
                index += 1
        finally:
            cap.release()
            _put(out, _END, stop)

    def __iter__(self) -> Iterator[MultiViewFrame]:
        self.stats = VideoStats(missing=dict.fromkeys(self.videos, 0), rejected=dict.fromkeys(self.videos, 0))
        stop = self._stop = threading.Event()
        queues = {cam: queue.Queue(_QUEUE_FRAMES) for cam in self.videos}
        threads = [threading.Thread(target=self._worker, args=(cam, queues[cam], stop), daemon=True,
                                    name=f"streamcap-video-{cam}") for cam in self.videos]
        for t in threads:
            t.start()
        ended = self.ended = {}
        index = 0
        try:
            while len(ended) < len(self.videos):
                views: dict[str, list[Detection2D]] = {}
                images: dict[str, np.ndarray] = {}
                rejected: list[str] = []
                for cam, q in queues.items():
                    if index < -self.frame_shifts[cam]:  # this camera started later
                        views[cam] = []
                        rejected.append(f"{cam}: video missing frame {index}: {self.videos[cam]} starts "
                                        f"{-self.frame_shifts[cam]} frames later (time offset)")
                        self.stats.missing[cam] += 1
                        continue
                    item = _END if cam in ended else _get(q, stop)
                    if item is _END:
                        ended.setdefault(cam, index)
                        views[cam] = []
                        continue
                    views[cam], reason, image = item
                    if reason:
                        rejected.append(reason)
                        self.stats.rejected[cam] += 1
                        log.warning("rejected view: %s", reason)
                    if image is not None:
                        images[cam] = image
                if len(ended) == len(self.videos) or stop.is_set():
                    break
                for cam, at in ended.items():
                    rejected.append(f"{cam}: video missing frame {index}: {self.videos[cam]} ended after {at} frames")
                    self.stats.missing[cam] += 1
                self.stats.frames += 1
                self.stats.detections += sum(len(v) for v in views.values())
                yield MultiViewFrame(index=index, timestamp_ns=round(index * 1e9 / self.fps), views=views,
                                     images=images if self.images else None, rejected=rejected)
                index += 1
        finally:
            stop.set()
            for t in threads:
                t.join(timeout=5)
        short = {cam: at for cam, at in ended.items() if at < index}
        if short:
            log.warning("videos ended early (camera: frames): %s of %d frames", short, index)


def detect_to_openpose(videos: Sequence[Path], out: str | Path, detector: DetectorConfig | None = None,
                       layout: str = "body25", progress: bool = False) -> int:
    """Detect every frame of each video and write OpenPose 1.3 JSON: out/<stem>_json/<stem>_<frame,
    12 digits>_keypoints.json (OpenPose's own naming; `streamcap run --source openpose:out` reads it,
    pairing folders with calibration cameras by name). Returns the number of frames written per video
    (the longest video's)."""
    from tqdm import tqdm

    named = {Path(v).stem: Path(v) for v in videos}
    if len(named) != len(videos):
        raise VideoError(f"videos with the same name: {sorted(map(str, videos))}; their folders would collide")
    frames = VideoDetections(named, detector, images=False)
    folders = {stem: Path(out) / f"{stem}_json" for stem in named}
    for folder in folders.values():
        folder.mkdir(parents=True, exist_ok=True)
    count = 0
    with tqdm(total=frames.total, unit="frame", disable=not progress, leave=False) as bar:
        for frame in frames:
            for stem, people in frame.views.items():
                if stem not in frames.ended:
                    write_openpose_json(folders[stem] / f"{stem}_{frame.index:012d}_keypoints.json", people, layout)
            count += 1
            bar.update(1)
    if any(frames.stats.rejected.values()):
        log.warning("detect: %s", frames.stats.summary())
    return count
