"""A camera node: one camera's frames -> the built-in detector -> the engine's live input.

`streamcap camera --input <device index | file | rtsp/http URL> --name <camera> --session <id>
--zenoh-connect <endpoint>` runs one of these per camera, on any host that reaches the engine's
Zenoh endpoint. Each frame is stamped with the wall clock (Unix epoch ns) when it is captured
(the engine's `zenoh` source groups cameras by these stamps, so hosts need synchronised clocks,
e.g. NTP/PTP) and published as a one-view `MultiViewFrame` on `streamcap/<session>/input/<camera>`,
the key the engine already subscribes to.

With `--send-images FPS` (off by default) the node also sends at most FPS JPEG images per
second, `--image-width` pixels wide, on `streamcap/<session>/image/<camera>` for an engine that
records them (`--mcap-images`; streamcap.io.zenoh_images says why a key of its own), encoding
them only while such an engine subscribes.

A file input is paced at its own frame rate by default and can loop (`--loop`), for tests and
demos; a node that falls behind real time skips frames rather than lag, and counts them. The
engine sees a skipped or late frame as that camera's view missing from a frame (counted in its
stats per camera); a node that stops leaves the session running, and a restarted node rejoins it
(the engine subscribes to every camera's key, and nodes keep no session state).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import zenoh

from streamcap.detect.detector import DetectorConfig, WholeBodyDetector
from streamcap.io.zenoh_images import CameraImagePublisher
from streamcap.io.zenoh_transport import CameraPublisher, camera_message, zenoh_config

log = logging.getLogger(__name__)


class CameraInputError(RuntimeError):
    """The camera input cannot be opened or read; the message names the camera and the input."""


@dataclass
class NodeStats:
    captured: int = 0
    published: int = 0
    skipped: int = 0  # frames dropped to keep up with real time
    failed: int = 0  # frames the detector failed on (not published: the engine counts the view missing)
    loops: int = 0
    images: int = 0  # images sent (--send-images)
    images_busy: int = 0  # images skipped while the encoder was busy with the previous one

    def summary(self) -> str:
        return (f"{self.captured} frames captured, {self.published} published, {self.skipped} skipped to keep real time, "
                f"{self.failed} failed detections, {self.loops} loops, {self.images} images sent "
                f"({self.images_busy} skipped: encoder busy)")


def open_input(spec: str, camera: str) -> tuple[cv2.VideoCapture, bool]:
    """(capture, is_file) for a device index ("0"), a file path or a stream URL."""
    is_file = not spec.isdigit() and "://" not in spec
    if is_file and not Path(spec).is_file():
        raise CameraInputError(f"camera {camera!r}: input file {spec} not found")
    cap = cv2.VideoCapture(int(spec) if spec.isdigit() else spec)
    if not cap.isOpened():
        raise CameraInputError(f"camera {camera!r}: cannot open input {spec!r} "
                               f"({'device' if spec.isdigit() else 'file' if is_file else 'stream'} not available)")
    return cap, is_file


def run_camera_node(spec: str, camera: str, session_id: str, *, connect=(), listen=(), detector: DetectorConfig | None = None,
                    realtime: bool | None = None, loop: bool = False, max_frames: int = 0, wait_s: float = 10.0,
                    stop=None, send_images_fps: float = 0.0, image_width: int = 640) -> NodeStats:
    """Capture, detect, publish until the input ends (or max_frames / stop() is set). realtime:
    pace a file at its frame rate (default: yes for files; devices and streams are real time).
    send_images_fps: also send at most this many JPEG images per second, image_width pixels wide
    (0: none)."""
    if send_images_fps < 0 or (send_images_fps and image_width < 16):
        raise ValueError(f"camera {camera!r}: --send-images {send_images_fps:g} --image-width {image_width}: expected "
                         "images per second >= 0 and a width >= 16 px")
    cap, is_file = open_input(spec, camera)
    pace = is_file if realtime is None else realtime
    period = 1.0 / (cap.get(cv2.CAP_PROP_FPS) or 30.0)
    det = WholeBodyDetector(detector or DetectorConfig())
    det.warm_up()
    stats = NodeStats()
    try:
        with zenoh.open(zenoh_config(listen=listen, connect=connect)) as session:
            pub = CameraPublisher(session, session_id, [camera])
            images = CameraImagePublisher(session, session_id, camera, send_images_fps, image_width) if send_images_fps > 0 else None
            if not pub.wait_for_subscriber(wait_s):
                log.warning("camera %s: no engine subscribed to streamcap/%s/input/%s after %.0f s; publishing anyway",
                            camera, session_id, camera, wait_s)
            start = time.monotonic()
            position = 0  # frames of the file's timeline so far (pacing)
            while not (stop and stop()) and not (max_frames and stats.published + stats.failed >= max_frames):
                if pace:
                    due = start + position * period
                    behind = int((time.monotonic() - due) / period)
                    if behind > 0:  # skip what real time has passed
                        for _ in range(behind):
                            if not cap.grab():
                                break
                        stats.skipped += behind
                        position += behind
                    delay = start + position * period - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                ok, image = cap.read()
                timestamp_ns = time.time_ns()
                position += 1
                if not ok:
                    if is_file and loop and stats.captured:
                        cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                        stats.loops += 1
                        continue
                    if not stats.captured:
                        raise CameraInputError(f"camera {camera!r}: input {spec!r} opened but gave no frame")
                    break
                stats.captured += 1
                try:
                    detections = det.detect(image)
                except Exception as e:  # one bad frame: counted, the node goes on
                    stats.failed += 1
                    log.warning("camera %s: frame %d: detector failed (%s)", camera, stats.captured - 1, e)
                    continue
                pub.publish(camera, camera_message(camera, stats.captured - 1, timestamp_ns, detections))
                stats.published += 1
                if images is not None:  # encoded on its own thread: the next capture does not wait for it
                    images.offer(timestamp_ns, image)
            pub.close()
            if images is not None:
                images.close()
                stats.images, stats.images_busy = images.sent, images.busy
    finally:
        cap.release()
    return stats
