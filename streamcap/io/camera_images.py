"""Camera images and their overlays in a recording, for Foxglove's Image panel (and `streamcap render`).

When the source has video (or a camera node sends images: `streamcap camera --send-images FPS`,
streamcap.io.zenoh_images) and `[sinks.mcap] images = true` (`--mcap-images`), the recording
keeps, per camera:

- `/streamcap/camera/<name>/image`: foxglove.CompressedImage, JPEG, `image_width` pixels wide
  (aspect kept), at most `image_fps` frames per second (0 = every frame);
- `/streamcap/camera/<name>/calibration`: foxglove.CameraCalibration of that stored size, once;
- `/streamcap/camera/<name>/annotations`: foxglove.ImageAnnotations on the same frames: the 2D
  detections (thin; the colour of the track the engine gave them, grey when unassigned) and every
  person's output reprojected through the camera (thick, the track's colour, its id at the head).

All three are logged at the frame's capture time. A camera node's JPEG is stored as sent when
its size is the stored size (node `--image-width` = `image_width`), else decoded and resized. Resizing, JPEG encoding, projection and writing
run on one worker thread fed through a bounded queue, off the pipeline's critical path: when the
worker falls behind, the frame's images are dropped and counted (`dropped`), never waited for.
"""

from __future__ import annotations

import logging
import queue
import threading
from dataclasses import dataclass

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.TextAnnotation_pb2 import TextAnnotation
from google.protobuf.timestamp_pb2 import Timestamp

from streamcap.cameras import Camera, Rig
from streamcap.io.foxglove_scene import BONES, track_color

log = logging.getLogger(__name__)

UNASSIGNED = Color(r=0.6, g=0.6, b=0.6, a=1.0)
WHITE = Color(r=1.0, g=1.0, b=1.0, a=1.0)
SHADOW = Color(r=0.0, g=0.0, b=0.0, a=0.6)


def calibration_topic(camera: str) -> str:
    return f"/streamcap/camera/{camera}/calibration"


def annotations_topic(camera: str) -> str:
    return f"/streamcap/camera/{camera}/annotations"


@dataclass(frozen=True)
class ImageOptions:
    """fps: at most this many image frames per second of capture time (0 = every frame); width:
    stored width in pixels (the calibration's width if larger); quality: JPEG 1-100; queue: frames
    waiting for the encoder before new ones are dropped."""

    fps: float = 5.0
    width: int = 640
    quality: int = 80
    queue: int = 8


@dataclass
class ImageFrame:
    """What the worker needs of one frame: images (camera -> BGR uint8, or JPEG bytes from a
    camera node), detections (camera ->
    [(135, 3) px, conf]), owner (camera -> {detection index: track id}), people [(track id,
    (135, 3) world metres, NaN where missing)]."""

    timestamp_ns: int
    images: dict[str, np.ndarray]
    detections: dict[str, list[np.ndarray]]
    owner: dict[str, dict[int, int]]
    people: list[tuple[int, np.ndarray]]


def _timestamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def stored_scale(camera: Camera, width: int) -> float:
    """Stored pixels per calibration pixel (images are never enlarged)."""
    return min(1.0, width / camera.size[0])


def camera_calibration(camera: Camera, scale: float, timestamp_ns: int) -> CameraCalibration:
    """foxglove.CameraCalibration of `camera` for images stored at `scale` (OpenCV plumb_bob)."""
    K = camera.K.copy()
    K[:2] *= scale
    w, h = round(camera.size[0] * scale), round(camera.size[1] * scale)
    P = np.hstack([K, np.zeros((3, 1))])
    return CameraCalibration(timestamp=_timestamp(timestamp_ns), frame_id=camera.name, width=w, height=h,
                             distortion_model="plumb_bob", D=camera.dist.tolist(), K=K.ravel().tolist(),
                             R=np.eye(3).ravel().tolist(), P=P.ravel().tolist())


def _bone_lines(uv: np.ndarray, present: np.ndarray, color: Color, thickness: float, ts) -> PointsAnnotation | None:
    present = present & np.isfinite(uv).all(axis=1)
    bones = BONES[present[BONES[:, 0]] & present[BONES[:, 1]]]
    if not len(bones):
        return None
    return PointsAnnotation(timestamp=ts, type=PointsAnnotation.LINE_LIST, outline_color=color, thickness=thickness,
                            points=[Point2(x=float(x), y=float(y)) for x, y in uv[bones.ravel()]])


def image_annotations(camera: Camera, scale: float, frame: ImageFrame) -> ImageAnnotations:
    """The frame's detections (thin) and reprojected people (thick, with ids) in stored pixels."""
    ts = _timestamp(frame.timestamp_ns)
    out = ImageAnnotations(timestamp=ts)
    owner = frame.owner.get(camera.name, {})
    for i, kp in enumerate(frame.detections.get(camera.name, [])):
        color = track_color(owner[i]) if i in owner else UNASSIGNED
        line = _bone_lines(kp[:, :2] * scale, kp[:, 2] > 0, color, 1.0, ts)
        if line is not None:
            out.points.append(line)
    w, h = camera.size[0] * scale, camera.size[1] * scale
    for track_id, X in frame.people:
        uv = camera.project(X) * scale
        line = _bone_lines(uv, np.isfinite(X).all(axis=1), track_color(track_id), 3.0, ts)
        if line is not None:
            out.points.append(line)
        if np.isfinite(uv[0]).all() and 0 <= uv[0, 0] < w and 0 <= uv[0, 1] < h:
            out.texts.append(TextAnnotation(timestamp=ts, position=Point2(x=float(uv[0, 0]), y=float(uv[0, 1]) - 12),
                                            text=str(track_id), font_size=14, text_color=WHITE,
                                            background_color=track_color(track_id)))
    return out


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's frame header, None when `data` is not a JPEG."""
    if data[:2] != b"\xff\xd8":
        return None
    i, n = 2, len(data)
    while i + 9 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
            continue
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # start of frame
            h, w = int.from_bytes(data[i + 5:i + 7], "big"), int.from_bytes(data[i + 7:i + 9], "big")
            return (w, h) if w and h else None
        i += 2 + length
    return None


def compressed_image(image: np.ndarray | bytes, camera: Camera, scale: float, quality: int, timestamp_ns: int) -> CompressedImage:
    """The image resized to the stored size (the calibration's size x scale) as JPEG; a JPEG
    (bytes) already of that size is kept as it is."""
    w, h = round(camera.size[0] * scale), round(camera.size[1] * scale)
    if isinstance(image, bytes):
        if jpeg_size(image) == (w, h):
            return CompressedImage(timestamp=_timestamp(timestamp_ns), frame_id=camera.name, data=image, format="jpeg")
        decoded = cv2.imdecode(np.frombuffer(image, np.uint8), cv2.IMREAD_COLOR)
        if decoded is None:
            raise ValueError(f"camera {camera.name}: a {len(image)}-byte JPEG from the camera node does not decode")
        image = decoded
    if image.shape[1] != w or image.shape[0] != h:
        image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"camera {camera.name}: OpenCV could not JPEG-encode a {image.shape} image")
    return CompressedImage(timestamp=_timestamp(timestamp_ns), frame_id=camera.name, data=data.tobytes(), format="jpeg")


class CameraImageRecorder:
    """Writes camera images, calibrations and overlays to a RecordingWriter from its own thread.

    submit() is what the pipeline calls: it keeps a frame when the rate allows and the queue has
    room (else counts it in `dropped`) and returns at once. close() writes what is queued."""

    def __init__(self, writer, rig: Rig, options: ImageOptions, start_ns: int):
        from streamcap.io.recording import camera_image_topic  # lazy: mcap only when images are recorded

        self._image_topic = camera_image_topic
        self._writer = writer
        self.options = options
        self._cameras = {c.name: c for c in rig}
        self._scale = {c.name: stored_scale(c, options.width) for c in rig}
        self._rig = rig
        self.write_calibrations(writer, start_ns)
        self._queue: queue.Queue[ImageFrame | None] = queue.Queue(maxsize=max(1, options.queue))
        self._next_ns: int | None = None
        self.written = 0  # frames whose images are in the recording
        self.dropped = 0  # frames with images the worker could not take
        self.failed = 0  # camera images that did not encode
        self._thread = threading.Thread(target=self._run, name="streamcap-images", daemon=True)
        self._thread.start()

    def write_calibrations(self, writer, timestamp_ns: int) -> None:
        """Each camera's CameraCalibration (scaled to the stored images): once per recording file."""
        for c in self._rig:
            writer.write(calibration_topic(c.name), camera_calibration(c, self._scale[c.name], timestamp_ns), timestamp_ns)

    def due(self, timestamp_ns: int) -> bool:
        """Whether a frame at this capture time is kept by the rate (checked before building its ImageFrame)."""
        return self._next_ns is None or timestamp_ns >= self._next_ns

    def submit(self, frame: ImageFrame) -> None:
        if not frame.images or not self.due(frame.timestamp_ns):
            return
        try:
            self._queue.put_nowait(frame)
        except queue.Full:
            self.dropped += 1
            return
        if self.options.fps > 0:  # 2 % early still counts: capture clocks round frame times
            self._next_ns = frame.timestamp_ns + round(0.98e9 / self.options.fps)

    def _run(self) -> None:
        while True:
            frame = self._queue.get()
            if frame is None:
                return
            kept = 0
            for name, image in frame.images.items():
                camera = self._cameras.get(name)
                if camera is None:
                    continue
                scale = self._scale[name]
                try:
                    msg = compressed_image(image, camera, scale, self.options.quality, frame.timestamp_ns)
                except (ValueError, cv2.error) as e:  # a bad image costs that image, not the recording
                    self.failed += 1
                    log.warning("camera images: %s", e)
                    continue
                self._writer.write(self._image_topic(name), msg, frame.timestamp_ns)
                self._writer.write(annotations_topic(name), image_annotations(camera, scale, frame), frame.timestamp_ns)
                kept += 1
            self.written += kept > 0

    def close(self) -> None:
        """Write every queued frame, then stop the worker."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
        if self.dropped or self.failed:
            log.warning("camera images: %d frames dropped (encoder behind), %d images not encoded; %d frames written",
                        self.dropped, self.failed, self.written)
        elif not self.written:
            log.warning("camera images: none recorded: the source sent no images (a source with video, e.g. "
                        "the OpenPose source's [source.videos], has them; camera nodes send them with --send-images)")
