"""Pictures of a recording without Foxglove: per camera, the 2D detections and the fitted bodies
reprojected through the camera, drawn over the camera's recorded images, or, when the recording
has none, over a neutral view of the world as that camera sees it (dark background, the floor's
1 m grid, the world's origin).

What is drawn: thin lines, the engine's input detections (coloured by the track the engine
assigned them to, grey when unassigned); thick lines, each person's output keypoints (fitted body,
or triangulated when the fit was off) projected with the camera's calibration, distortion
included, labelled with the track id and the body reprojection error. Where the two agree, the
fit explains what the camera saw.

`streamcap render` (streamcap/cli.py) writes one frame as PNG or the whole recording as MP4 (where
a camera's last recorded image stays up, labelled, until its next: images are often kept at a
lower rate than the frames).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from streamcap.cameras import Camera
from streamcap.io import recording as R
from streamcap.io.convert import associations_from_proto, body_frame_arrays, keypoints_with_evidence, rig_from_proto
from streamcap.io.foxglove_scene import BONES, track_color
from streamcap.keypoints.wholebody135 import NUM_KEYPOINTS

BACKGROUND_BGR = (38, 34, 32)
GRID_BGR = (88, 84, 80)
ORIGIN_BGR = (150, 150, 150)
UNASSIGNED_BGR = (150, 150, 150)
TEXT_BGR = (235, 235, 235)
GRID_HALF_EXTENT_M = 6
FOOTER_LINE_PX = 20


def track_bgr(track_id: int) -> tuple[int, int, int]:
    """The track's colour as 0-255 BGR: the same palette as the Foxglove scene."""
    c = track_color(track_id)
    return round(c.b * 255), round(c.g * 255), round(c.r * 255)


@dataclass
class PersonOutput:
    track_id: int
    keypoints3d: np.ndarray  # (135, 4) world metres + conf; NaN xyz where missing
    status: str
    reprojection_body_px: float


@dataclass
class RecordedFrame:
    """One capture instant of a recording, as the renderer needs it."""

    frame_index: int
    timestamp_ns: int
    detections: dict[str, list[np.ndarray]] = field(default_factory=dict)  # camera -> [(135, 3) px, conf]
    owner: dict[str, dict[int, int]] = field(default_factory=dict)  # camera -> {detection index: track id}
    people: list[PersonOutput] = field(default_factory=list)
    images: dict[str, bytes] = field(default_factory=dict)  # camera -> JPEG/PNG bytes


def recorded_frames(reader: R.RecordingReader, cameras: Iterable[str]) -> Iterator[RecordedFrame]:
    """The recording's frames in capture order, streamed (constant memory): every per-frame
    message is logged at its frame's capture time, so a frame is complete when the log time moves on."""
    cameras = list(cameras)
    image_topics = {R.camera_image_topic(c): c for c in cameras}
    topics = [R.TOPIC_INPUT_FRAMES, R.TOPIC_ASSOCIATIONS, R.TOPIC_BODY, *image_topics]
    current: RecordedFrame | None = None
    where = str(reader.path)
    for m in reader.messages(topics):
        if current is not None and m.log_time_ns != current.timestamp_ns:
            if current.frame_index >= 0:
                yield current
            current = None
        if current is None:
            current = RecordedFrame(frame_index=-1, timestamp_ns=m.log_time_ns)
        msg = m.message
        if m.topic == R.TOPIC_INPUT_FRAMES:
            current.frame_index = msg.frame_index
            for view in msg.views:
                current.detections[view.camera] = [
                    np.asarray(d.keypoints, dtype=np.float64).reshape(NUM_KEYPOINTS, 3) for d in view.detections
                    if len(d.keypoints) == NUM_KEYPOINTS * 3]
        elif m.topic == R.TOPIC_ASSOCIATIONS:
            people, _ = associations_from_proto(msg, where)
            for track_id, owned in people.items():
                for cam, det in owned.items():
                    current.owner.setdefault(cam, {})[det] = track_id
        elif m.topic == R.TOPIC_BODY:
            a = body_frame_arrays(msg, where)
            if "keypoints3d" not in a:
                continue
            kp, ev = keypoints_with_evidence(a["keypoints3d"], a.get("keypoint_evidence"), where)
            if ev is None:  # a producer without evidence: conf 0 means missing
                kp[~(kp[:, 3] > 0), :3] = np.nan
            current.people.append(PersonOutput(msg.track_id, kp, a["status"], msg.quality.reprojection_body_px))
        else:
            current.images[image_topics[m.topic]] = bytes(msg.data)
    if current is not None and current.frame_index >= 0:
        yield current


def floor_basis(world_up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the floor plane (perpendicular to world_up)."""
    up = np.asarray(world_up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    helper = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = helper - (helper @ up) * up
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up, e1)


def _polyline(img: np.ndarray, uv: np.ndarray, color, thickness: int) -> None:
    """Draw consecutive finite points as segments (a NaN point, behind the camera, breaks the line)."""
    h, w = img.shape[:2]
    lim = 4 * max(h, w)  # keep far-off points in int range; cv2.line clips to the image
    ok = np.isfinite(uv).all(axis=1)
    for a, b in zip(range(len(uv) - 1), range(1, len(uv))):
        if ok[a] and ok[b]:
            p, q = np.clip(uv[a], -lim, lim), np.clip(uv[b], -lim, lim)
            cv2.line(img, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), color, thickness, cv2.LINE_AA)


@dataclass(frozen=True)
class ViewWindow:
    """The part of a camera's image a tile shows: source pixels `origin + tile_px / scale`."""

    origin: np.ndarray  # (2,) source pixels at the tile's top-left corner
    scale: float  # tile pixels per source pixel
    size: tuple[int, int]  # tile (width, height)

    @classmethod
    def whole(cls, camera: Camera, tile_width: int) -> ViewWindow:
        scale = tile_width / camera.size[0]
        return cls(np.zeros(2), scale, (tile_width, max(1, round(camera.size[1] * scale))))

    @classmethod
    def around(cls, camera: Camera, box: np.ndarray, tile_width: int, margin: float = 0.15) -> ViewWindow:
        """The window around box (x0, y0, x1, y1) source pixels, padded by margin, with the camera's aspect."""
        w, h = camera.size
        centre = (box[:2] + box[2:]) / 2
        half = (box[2:] - box[:2]) / 2 * (1 + 2 * margin)
        half_w = max(half[0], half[1] * w / h, 0.05 * w)
        half_w = min(half_w, w / 2)
        half = np.array([half_w, half_w * h / w])
        origin = np.clip(centre - half, 0, np.array([w, h]) - 2 * half)
        scale = tile_width / (2 * half_w)
        return cls(origin, scale, (tile_width, max(1, round(2 * half[1] * scale))))

    def to_tile(self, uv: np.ndarray) -> np.ndarray:
        return (uv - self.origin) * self.scale


def neutral_view(camera: Camera, window: ViewWindow, world_up: np.ndarray) -> np.ndarray:
    """The camera's view of an empty world: background, the floor's 1 m grid through the origin."""
    w, h = window.size
    img = np.full((h, w, 3), BACKGROUND_BGR, dtype=np.uint8)
    e1, e2 = floor_basis(world_up)
    s = np.linspace(-GRID_HALF_EXTENT_M, GRID_HALF_EXTENT_M, 121)  # dense: distortion bends the lines
    for k in range(-GRID_HALF_EXTENT_M, GRID_HALF_EXTENT_M + 1):
        for a, b in ((e1, e2), (e2, e1)):
            pts = k * a + s[:, None] * b
            _polyline(img, window.to_tile(camera.project(pts)), ORIGIN_BGR if k == 0 else GRID_BGR, 1)
    return img


def image_background(data: bytes, camera: Camera, window: ViewWindow) -> np.ndarray | None:
    """A recorded JPEG/PNG as the tile's background (None if it does not decode)."""
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        return None
    # the image may be stored at another size than the calibration's: scale it to the tile's pixels
    # per calibration pixel (area-averaged), then cut the window out
    s = window.scale
    full = cv2.resize(img, (max(1, round(camera.size[0] * s)), max(1, round(camera.size[1] * s))), interpolation=cv2.INTER_AREA)
    M = np.array([[1.0, 0, -window.origin[0] * s], [0, 1.0, -window.origin[1] * s]])
    return cv2.warpAffine(full, M, window.size, flags=cv2.INTER_LINEAR, borderValue=BACKGROUND_BGR)


def _draw_skeleton(img: np.ndarray, uv: np.ndarray, present: np.ndarray, color, thickness: int) -> None:
    h, w = img.shape[:2]
    lim = 4 * max(h, w)
    present = present & np.isfinite(uv).all(axis=1) & (np.abs(uv) < lim).all(axis=1)
    for a, b in BONES[present[BONES[:, 0]] & present[BONES[:, 1]]]:
        cv2.line(img, (int(uv[a, 0]), int(uv[a, 1])), (int(uv[b, 0]), int(uv[b, 1])), color, thickness, cv2.LINE_AA)


def _text(img: np.ndarray, text: str, org: tuple[int, int], color=TEXT_BGR, size: float = 0.45) -> None:
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, size, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, size, color, 1, cv2.LINE_AA)


def draw_view(background: np.ndarray, camera: Camera, window: ViewWindow, frame: RecordedFrame) -> np.ndarray:
    """One camera's picture of one frame: detections (thin), reprojected output (thick), track ids."""
    img = background.copy()
    owner = frame.owner.get(camera.name, {})
    for i, kp in enumerate(frame.detections.get(camera.name, [])):
        color = track_bgr(owner[i]) if i in owner else UNASSIGNED_BGR
        _draw_skeleton(img, window.to_tile(kp[:, :2]), kp[:, 2] > 0, color, 1)
    for person in frame.people:
        uv = window.to_tile(camera.project(person.keypoints3d[:, :3]))
        present = np.isfinite(person.keypoints3d[:, :3]).all(axis=1)
        color = track_bgr(person.track_id)
        _draw_skeleton(img, uv, present, color, 2)
        if present[0] and np.isfinite(uv[0]).all() and 0 <= uv[0, 0] < img.shape[1] and 0 <= uv[0, 1] < img.shape[0]:
            _text(img, str(person.track_id), (int(uv[0, 0]) - 4, max(12, int(uv[0, 1]) - 14)), color)
    _text(img, camera.name, (6, 16))
    return img


def grid_shape(n: int) -> tuple[int, int]:
    """(rows, cols) for n tiles of a 16:9 camera in a roughly 2:1 picture (8 -> 2 x 4)."""
    rows = max(1, round(math.sqrt(n / 1.5)))
    return rows, math.ceil(n / rows)


def tile(images: list[np.ndarray], cols: int) -> np.ndarray:
    """Images side by side, `cols` per row, each row/column as big as its largest image."""
    rows = math.ceil(len(images) / cols)
    th = max(i.shape[0] for i in images)
    tw = max(i.shape[1] for i in images)
    out = np.full((rows * th, cols * tw, 3), BACKGROUND_BGR, dtype=np.uint8)
    for k, img in enumerate(images):
        r, c = divmod(k, cols)
        out[r * th: r * th + img.shape[0], c * tw: c * tw + img.shape[1]] = img
    # 1 px separators
    for c in range(1, cols):
        out[:, c * tw] = 0
    for r in range(1, rows):
        out[r * th] = 0
    return out


class Renderer:
    """Draws frames of one recording for a set of its cameras, one window (ViewWindow) per camera."""

    def __init__(self, cameras: list[Camera], windows: list[ViewWindow], world_up: np.ndarray, caption: str,
                 hold_images: bool = False):
        self.cameras = cameras
        self.windows = windows
        self.backgrounds = [neutral_view(c, w, world_up) for c, w in zip(cameras, windows)]
        self.cols = grid_shape(len(cameras))[1]
        self.caption = caption
        # video: a camera's last image stays up until its next (images are often recorded at a lower rate)
        self.hold_images = hold_images
        self._held: dict[str, tuple[int, np.ndarray]] = {}

    def draw(self, frame: RecordedFrame) -> np.ndarray:
        views = []
        for cam, window, neutral in zip(self.cameras, self.windows, self.backgrounds):
            data = frame.images.get(cam.name)
            background = None if data is None else image_background(data, cam, window)
            if background is not None and self.hold_images:
                self._held[cam.name] = (frame.frame_index, background)
            held = self._held.get(cam.name) if background is None else None
            view = draw_view(neutral if background is None and held is None else background if held is None else held[1],
                             cam, window, frame)
            if held is not None:
                _text(view, f"image of frame {held[0]}", (6, 34))
            views.append(view)
        grid = tile(views, self.cols)
        footer = np.full((2 * FOOTER_LINE_PX + 4, grid.shape[1], 3), BACKGROUND_BGR, dtype=np.uint8)
        people = ", ".join(f"{p.track_id} {p.status}" + (f" {p.reprojection_body_px:.1f} px" if math.isfinite(p.reprojection_body_px) else "")
                           for p in frame.people) or "nobody"
        _text(footer, f"{self.caption}  frame {frame.frame_index}  t {frame.timestamp_ns / 1e9:.2f} s  people: {people}", (6, FOOTER_LINE_PX - 4))
        _text(footer, "thin: 2D detections (grey: unassigned)   thick: output reprojected", (6, 2 * FOOTER_LINE_PX - 2))
        return np.vstack([grid, footer])


def people_boxes(frames: Iterable[RecordedFrame], cameras: list[Camera]) -> list[np.ndarray | None]:
    """Per camera, the (x0, y0, x1, y1) source-pixel box around every person's reprojected output
    inside the image over the frames (None: nobody in view)."""
    boxes: list[np.ndarray | None] = [None] * len(cameras)
    for frame in frames:
        for k, cam in enumerate(cameras):
            for person in frame.people:
                uv = cam.project(person.keypoints3d[:, :3])
                w, h = cam.size
                uv = uv[np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)]
                if len(uv):
                    b = np.concatenate([uv.min(axis=0), uv.max(axis=0)])
                    boxes[k] = b if boxes[k] is None else np.concatenate([np.minimum(boxes[k][:2], b[:2]), np.maximum(boxes[k][2:], b[2:])])
    return boxes


def render_recording(path: str | Path, out: str | Path, cameras: list[str] | None = None, frame_index: int | None = None,
                     tile_width: int = 480, zoom: bool = False, max_frames: int | None = None) -> dict:
    """Draw a recording: out *.png -> one frame (`frame_index`, default the middle one; the middle one
    with images when the recording has the cameras' images), *.mp4 -> every
    frame (at most max_frames) at the recording's frame rate. cameras: the rig's names to draw (None:
    all, tiled); zoom: each view shows only the part of the image where the people are (over the
    frames drawn), else the whole image. Returns {"path", "frames", "first_frame" (its frame index),
    "size": (w, h), "cameras", "fps"}."""
    out = Path(out)
    kind = out.suffix.lower()
    if kind not in (".png", ".mp4"):
        raise ValueError(f"render --out {out}: expected a .png (one frame) or .mp4 (the recording) path")
    if tile_width < 16:
        raise ValueError(f"render --width {tile_width}: expected at least 16 pixels")
    with R.RecordingReader(path) as reader:
        info = reader.session_info()
        rig = rig_from_proto(info.rig, str(path))
        names = rig.names if cameras is None else cameras
        unknown = [c for c in names if c not in rig.names]
        if unknown:
            raise ValueError(f"{path}: no camera {', '.join(map(repr, unknown))} in the recording; cameras are {', '.join(rig.names)}")
        cams = [rig[c] for c in names]
        up = np.asarray(info.world_up, dtype=np.float64) if len(info.world_up) == 3 else np.array([0.0, 0.0, 1.0])
        summary = reader.summary()
        count = summary.message_counts.get(R.TOPIC_INPUT_FRAMES, 0)
        if count == 0:
            raise ValueError(f"{path}: no {R.TOPIC_INPUT_FRAMES} messages: nothing to render")
        span = (summary.end_ns - summary.start_ns) / 1e9
        fps = (count - 1) / span if count > 1 and span > 0 else 30.0

        # PNG by default: the middle frame, or when the cameras' images are recorded (often at a
        # lower rate), the middle frame that has the first camera's image
        image_topic = R.camera_image_topic(names[0])
        images = summary.message_counts.get(image_topic, 0)
        middle_ns = None
        if kind == ".png" and frame_index is None and images:
            middle_ns = next(m.log_time_ns for k, m in enumerate(reader.messages(image_topic)) if k == images // 2)

        def selected() -> Iterator[RecordedFrame]:
            for k, frame in enumerate(recorded_frames(reader, names)):
                if kind == ".mp4":
                    if max_frames is not None and k >= max_frames:
                        return
                    yield frame
                elif (frame_index is None and (frame.timestamp_ns == middle_ns if middle_ns is not None else k == count // 2)) \
                        or frame.frame_index == frame_index:
                    yield frame
                    return

        boxes = people_boxes(selected(), cams) if zoom else [None] * len(cams)
        windows = [ViewWindow.whole(c, tile_width) if b is None else ViewWindow.around(c, b, tile_width) for c, b in zip(cams, boxes)]
        renderer = Renderer(cams, windows, up, f"{Path(path).name} ({info.session_id})", hold_images=kind == ".mp4")
        out.parent.mkdir(parents=True, exist_ok=True)
        writer = None
        n, img, first = 0, None, None
        try:
            for frame in selected():
                img = renderer.draw(frame)
                n += 1
                first = frame.frame_index if first is None else first
                if kind == ".png":
                    if not cv2.imwrite(str(out), img, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
                        raise OSError(f"render: could not write {out}")
                    break
                if writer is None:
                    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), fps, (img.shape[1], img.shape[0]))
                    if not writer.isOpened():
                        raise OSError(f"render: OpenCV cannot write MP4 video to {out}")
                writer.write(img)
        finally:
            if writer is not None:
                writer.release()
        if img is None:
            raise ValueError(f"{path}: no frame {frame_index} in the recording ({count} frames)")
        return {"path": str(out), "frames": n, "first_frame": first, "size": (img.shape[1], img.shape[0]), "cameras": names,
                "fps": fps}
