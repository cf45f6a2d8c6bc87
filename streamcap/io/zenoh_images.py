"""Camera images over Zenoh: what a camera node sends for the engine's recording (`--mcap-images`).

A camera node started with `--send-images FPS` publishes, besides its keypoints, at most FPS
JPEG frames per second on `streamcap/<s>/image/<camera>` as a foxglove.CompressedImage (timestamp
= the capture time of the keypoint message of the same frame, frame_id = the camera, format
"jpeg", `--image-width` pixels wide, aspect kept, never enlarged).

Why a key of its own rather than a field of the camera message: Zenoh routes a key only to where
it is subscribed, and the engine subscribes to `image/*` only when it records images, so neither
the link nor the node pays for images nobody records (the node does not even encode them while no
subscriber matches); the keypoint messages stay a few kilobytes, far under engine.max_input_bytes,
and are synchronised without waiting for the larger images; images are sent with congestion
control DROP, so a saturated link loses images, never keypoints.

The engine side (`ZenohImageFeed`) keeps the last few images per camera and the recording takes,
for a frame it writes, the image of each camera with a view in it whose timestamp lies within the
synchroniser's window after the frame's timestamp (a frame's members lie within 2 x tolerance of its earliest one, less
than a frame period, so a camera's image matches at most one frame). An image arriving after its
frame was written, or whose frame the live policy dropped, is never recorded. Invalid images are
counted, per camera, with the source's other drops (dropped_by_reason "sync_image_<reason>:<camera>"):
``image_oversize`` (over engine.max_input_bytes, not decoded), ``image_garbage`` (not a
CompressedImage of the key's camera holding a JPEG), ``image_bad_timestamp`` (not positive or
further than source.max_clock_offset_s from this host's clock).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque

import cv2
import numpy as np
import zenoh
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf.message import DecodeError
from google.protobuf.timestamp_pb2 import Timestamp

from streamcap.engine.limits import InputLimits
from streamcap.io.camera_images import jpeg_size
from streamcap.io.zenoh_transport import Keys

log = logging.getLogger(__name__)
JPEG_QUALITY = 80  # the recording's default image_quality: a node's JPEG is stored as sent


def encode_jpeg(image: np.ndarray, width: int, quality: int = JPEG_QUALITY) -> bytes:
    """The BGR image `width` pixels wide (aspect kept, never enlarged) as JPEG."""
    h, w = image.shape[:2]
    if width < w:
        image = cv2.resize(image, (width, round(h * width / w)), interpolation=cv2.INTER_AREA)
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"OpenCV could not JPEG-encode a {image.shape} image")
    return data.tobytes()


class CameraImagePublisher:
    """A camera node's image stream: `offer()` each captured frame; at most `fps` of them per
    second (of capture time) are encoded and sent, and only while a subscriber matches. Resizing
    and encoding run on a worker thread (measured: 60-110 ms for a 1088 x 1920 frame to 320-640 px
    on this project's loaded 2-core machine), so the node's capture and detection never wait for
    them; a frame offered while the worker is busy is skipped (`busy`)."""

    def __init__(self, session: zenoh.Session, session_id: str, camera: str, fps: float, width: int) -> None:
        if fps <= 0 or width < 16:
            raise ValueError(f"camera {camera!r}: images: expected fps > 0 and width >= 16 px, got fps={fps}, width={width}")
        self.camera = camera
        self.key = Keys(session_id).image(camera)
        self._period_ns = round(0.98e9 / fps)  # 2 % early still counts: capture clocks round frame times
        self._width = int(width)
        self._next_ns: int | None = None
        self._pub = session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.DROP)
        self._queue: queue.Queue[tuple[int, np.ndarray] | None] = queue.Queue(maxsize=1)
        self.sent = 0  # images published
        self.busy = 0  # due frames skipped because the worker was still encoding
        self.failed = 0  # images that did not encode
        self._worker = threading.Thread(target=self._run, name=f"streamcap-images-{camera}", daemon=True)
        self._worker.start()

    def offer(self, timestamp_ns: int, image: np.ndarray) -> None:
        """Hand the image to the worker when the rate allows and someone subscribes; returns at once."""
        if self._next_ns is not None and timestamp_ns < self._next_ns:
            return
        if not self._pub.matching_status.matching:
            return
        try:
            self._queue.put_nowait((timestamp_ns, image))
        except queue.Full:
            self.busy += 1
            return
        self._next_ns = timestamp_ns + self._period_ns

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            timestamp_ns, image = item
            try:
                data = encode_jpeg(image, self._width)
            except (ValueError, cv2.error) as e:  # one bad frame costs its image
                self.failed += 1
                log.warning("camera %s: image not sent: %s", self.camera, e)
                continue
            msg = CompressedImage(timestamp=Timestamp(seconds=timestamp_ns // 1_000_000_000, nanos=timestamp_ns % 1_000_000_000),
                                  frame_id=self.camera, data=data, format="jpeg")
            self._pub.put(msg.SerializeToString())
            self.sent += 1

    def close(self) -> None:
        """Send what is queued, then undeclare."""
        self._queue.put(None)
        self._worker.join()
        self._pub.undeclare()


class ZenohImageFeed:
    """The engine's subscriber on `streamcap/<s>/image/*`: validates and keeps the last `keep`
    images per rig camera; `take(frame)` hands the recording a frame's images (camera -> JPEG).

    window_ns: how far after the frame's timestamp a camera's capture time may lie (2 x the
    synchroniser's tolerance); count(reason, camera): where drops are counted (the source's
    SyncStats.count)."""

    def __init__(self, session: zenoh.Session, session_id: str, cameras, *, window_ns: int, count,
                 limits: InputLimits | None = None, max_clock_offset_s: float = 10.0, keep: int = 16) -> None:
        self._cameras = set(cameras)
        self._window_ns = int(window_ns)
        self._count = count
        self._limits = limits or InputLimits()
        self._max_clock_offset_ns = int(max_clock_offset_s * 1e9)
        self._pending: dict[str, deque[tuple[int, bytes]]] = {c: deque(maxlen=keep) for c in self._cameras}
        self._lock = threading.Lock()
        self.received = 0  # valid images
        self.taken = 0  # images handed to the recording
        self._sub = session.declare_subscriber(Keys(session_id).image(), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:  # zenoh thread
        camera = str(sample.key_expr).rsplit("/", 1)[-1]
        checked = self._check(camera, sample.payload)
        if isinstance(checked, str):
            self._count(checked, camera)
            return
        with self._lock:
            self._pending[camera].append(checked)
        self.received += 1

    def _check(self, camera: str, payload: zenoh.ZBytes):
        """(timestamp_ns, JPEG) of a valid image, else the reason it is dropped."""
        if camera not in self._cameras:
            return "image_unknown_camera"
        if len(payload) > self._limits.max_input_bytes:
            return "image_oversize"
        try:
            msg = CompressedImage.FromString(payload.to_bytes())
        except DecodeError:
            return "image_garbage"
        data = bytes(msg.data)
        if msg.frame_id != camera or msg.format != "jpeg" or jpeg_size(data) is None:
            return "image_garbage"
        ts = msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos
        if ts <= 0 or abs(ts - time.time_ns()) > self._max_clock_offset_ns:
            return "image_bad_timestamp"
        return ts, data

    def take(self, frame) -> dict[str, bytes]:
        """The image of each camera with a view in `frame` (a MultiViewFrame), removed with every older one."""
        t0, t1 = frame.timestamp_ns, frame.timestamp_ns + self._window_ns  # a frame's timestamp is its earliest member's
        out = {}
        with self._lock:
            for camera in frame.views:
                pending = self._pending.get(camera)
                if not pending:
                    continue
                match = [(ts, data) for ts, data in pending if t0 <= ts <= t1]
                if match:
                    ts, data = match[0]
                    out[camera] = data
                    while pending and pending[0][0] <= ts:
                        pending.popleft()
        self.taken += len(out)
        return out

    def close(self) -> None:
        self._sub.undeclare()
