"""The built-in multi-person whole-body 2D detector (MediaPipe TFLite models on the CPU).

Per image: the BlazePose person detector finds every person (weighted NMS, up to max_people);
for each, the pose-landmark model gives 33 body landmarks in a crop aligned with the body, mapped
to BODY_25; hand crops placed from the body's wrist/index/pinky landmarks give 21 points per hand
(MediaPipe hand landmark model), and a face crop from the body's face landmarks gives the 468-point
face mesh, reduced to the 68 iBUG points. Output: `Detection2D` in wholebody135 order with the
person's box, so the association can take appearance descriptors from the image.

State (interpreters, people followed between frames) lives in `WholeBodyDetector`; the geometry
is in the pure functions of `streamcap.detect.blazepose`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from ai_edge_litert.interpreter import Interpreter

from streamcap.detect import blazepose as bp
from streamcap.detect.face import FACE68_FROM_MESH
from streamcap.detect.models import model_path
from streamcap.frames import Detection2D
from streamcap.keypoints import wholebody135 as wb

STAGES = ("person", "body", "hands", "face")


@dataclass
class DetectorConfig:
    """Options of WholeBodyDetector.

    redetect_every: 1 = run the person detector on every image; N > 1 = run it every N-th image
    and follow the people in between from their own landmarks (MediaPipe's tracking ROI), which
    saves the detector's time on video. hands / face: run those models (whole body) or not.
    tile_size: the person detector sees the whole image at 224 x 224; people smaller than about a
    quarter of the image's long side are found only in tiles (measured on the Pose2Sim demo)."""

    max_people: int = 6
    min_person_score: float = 0.5
    nms_iou: float = 0.3
    min_pose_presence: float = 0.5
    min_body_confidence: float = 0.5  # mean over the 33 landmarks: drops look-alikes (measured: 0.34 vs >= 0.56)
    min_hand_presence: float = 0.5
    min_face_presence: float = 0.5
    hands: bool = True
    hand_model: str = "full"  # "lite": MediaPipe's smaller hand model (faster, less accurate)
    face: bool = True
    redetect_every: int = 1
    tile_size: int = 0  # > 0: also detect people in overlapping square tiles this many pixels wide (small people)
    threads: int = 1  # TFLite interpreter threads per model (more than 1: faster per camera, more cores)
    hand_scale: float = 3.0
    face_scale: float = 2.0


class TfliteModel:
    """One TFLite model (ai-edge-litert interpreter): call with a float32 (1, S, S, 3) input."""

    def __init__(self, name: str, threads: int = 1) -> None:
        self.name = name
        self._it = Interpreter(model_path=str(model_path(name)), num_threads=threads)
        self._it.allocate_tensors()
        inp = self._it.get_input_details()[0]
        self._input = inp["index"]
        self.size = int(inp["shape"][1])
        self._outputs = {d["name"]: d["index"] for d in self._it.get_output_details()}

    def __call__(self, x: np.ndarray) -> dict[str, np.ndarray]:
        self._it.set_tensor(self._input, x[None].astype(np.float32, copy=False))
        self._it.invoke()
        return {name: self._it.get_tensor(i)[0] for name, i in self._outputs.items()}


def crop(image_bgr: np.ndarray, roi: bp.Roi, size: int, value_range: tuple[float, float]) -> np.ndarray:
    """The size x size float32 RGB crop of `roi` in a BGR image, scaled to value_range (zeros
    outside the image). Channels are swapped on the crop, not on the whole image."""
    patch = cv2.warpAffine(image_bgr, bp.roi_affine(roi, size), (size, size), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)[..., ::-1]
    lo, hi = value_range
    return patch.astype(np.float32) * ((hi - lo) / 255.0) + lo


@dataclass
class Person:
    """One detected person: wholebody135 keypoints, box, and the landmarks that follow them."""

    keypoints: np.ndarray
    bbox: np.ndarray
    score: float
    landmarks: np.ndarray = field(repr=False)  # (39, 2) BlazePose landmarks, pixels (33, 34: hip centre, body circle)


class WholeBodyDetector:
    """Multi-person whole-body 2D keypoints from BGR images (see the module docstring).

    detect(image) -> list[Detection2D]; `timings` holds the last call's milliseconds per stage
    (STAGES) and `frames` counts calls. One instance per camera (it follows that camera's people)."""

    def __init__(self, config: DetectorConfig | None = None) -> None:
        self.config = config or DetectorConfig()
        t = self.config.threads
        self._person = TfliteModel("pose_detection", t)
        self._body = TfliteModel("pose_landmark_full", t)
        if self.config.hand_model not in ("full", "lite"):
            raise ValueError(f"DetectorConfig.hand_model: expected 'full' or 'lite', got {self.config.hand_model!r}")
        self._hand = TfliteModel(f"hand_landmark_{self.config.hand_model}", t) if self.config.hands else None
        self._face = TfliteModel("face_landmark", t) if self.config.face else None
        self._anchors = bp.ssd_anchors(bp.POSE_DETECTOR_ANCHORS)
        self._followed: list[bp.Roi] = []
        self.frames = 0
        self.timings = dict.fromkeys(STAGES, 0.0)

    def warm_up(self) -> None:
        """Run every model once on a blank input (the first inference sets up the interpreters),
        so that a paced capture's first frame is not late; the detector's state is untouched."""
        for model in (self._person, self._body, self._hand, self._face):
            if model is not None:
                model(np.zeros((model.size, model.size, 3), np.float32))

    def detect(self, image_bgr: np.ndarray) -> list[Detection2D]:
        people = self.detect_people(image_bgr)
        return [Detection2D(p.keypoints, bbox=p.bbox, source_index=i) for i, p in enumerate(people)]

    def detect_people(self, image_bgr: np.ndarray) -> list[Person]:
        if image_bgr is None or image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or image_bgr.dtype != np.uint8:
            raise ValueError(f"detector input: expected a BGR uint8 (H, W, 3) image, got "
                             f"{getattr(image_bgr, 'shape', None)} {getattr(image_bgr, 'dtype', None)}")
        cfg = self.config
        self.timings = dict.fromkeys(STAGES, 0.0)
        t0 = time.perf_counter()
        if self.frames % cfg.redetect_every == 0 or not self._followed:
            rois = self.person_rois(image_bgr)
        else:
            rois = self._followed
        t1 = time.perf_counter()
        self.timings["person"] = (t1 - t0) * 1e3
        people: list[Person] = []
        for roi in rois:
            person = self._body_landmarks(image_bgr, roi)
            if person is not None and not any(_same_person(person, q) for q in people):
                people.append(person)
        self.timings["body"] = (time.perf_counter() - t1) * 1e3
        for person in people:
            if self._hand is not None:
                t = time.perf_counter()
                self._add_hands(image_bgr, person)
                self.timings["hands"] += (time.perf_counter() - t) * 1e3
            if self._face is not None:
                t = time.perf_counter()
                self._add_face(image_bgr, person)
                self.timings["face"] += (time.perf_counter() - t) * 1e3
        self._followed = [bp.pose_roi(p.landmarks[33:35]) for p in people]
        self.frames += 1
        return people

    def person_rois(self, image: np.ndarray) -> list[bp.Roi]:
        """Body-landmark ROIs of the people the person detector finds in the whole image (and in
        tiles of it, when tile_size is set), merged by weighted NMS in pixels."""
        cfg = self.config
        h, w = image.shape[:2]
        boxes, keypoints, scores = [], [], []
        for region in [bp.image_roi(w, h), *bp.tiles(w, h, cfg.tile_size)]:
            out = self._person(crop(image, region, self._person.size, (-1.0, 1.0)))
            b, k, s = bp.decode_detections(out["Identity"], out["Identity_1"], self._anchors,
                                           self._person.size, cfg.min_person_score)
            boxes.append(bp.roi_to_image(b.reshape(-1, 2, 2), region).reshape(-1, 4))
            keypoints.append(bp.roi_to_image(k, region))
            scores.append(s)
        found = bp.weighted_nms(np.concatenate(boxes), np.concatenate(keypoints), np.concatenate(scores),
                                cfg.nms_iou, cfg.max_people)
        return [bp.pose_roi(k) for _, k, _ in found]

    def _body_landmarks(self, image: np.ndarray, roi: bp.Roi) -> Person | None:
        out = self._body(crop(image, roi, self._body.size, (0.0, 1.0)))
        presence = float(out["Identity_1"].reshape(-1)[0])
        if presence < self.config.min_pose_presence:
            return None
        raw = out["Identity"].reshape(39, 5)
        points = bp.roi_to_image(raw[:, :2] / self._body.size, roi)
        confidence = bp.sigmoid(raw[:, 3]) * presence
        if confidence[:33].mean() < self.config.min_body_confidence:
            return None
        h, w = image.shape[:2]
        kp = np.zeros((wb.NUM_KEYPOINTS, 3))
        kp[wb.BODY] = bp.blazepose_to_body25(points, confidence, (w, h))
        seen = kp[wb.BODY][kp[wb.BODY][:, 2] > 0, :2]
        if len(seen) == 0:
            return None
        box = np.concatenate([seen.min(0), seen.max(0)])
        return Person(kp, box, presence, points)

    def _add_hands(self, image: np.ndarray, person: Person) -> None:
        h, w = image.shape[:2]
        for side, part in (("left", wb.LEFT_HAND), ("right", wb.RIGHT_HAND)):
            wrist, pinky, index = (person.landmarks[i] for i in bp.BLAZEPOSE_HAND_POINTS[side])
            roi = bp.hand_roi_from_pose(wrist, pinky, index, self.config.hand_scale)
            if roi.width < 8:
                continue
            out = self._hand(crop(image, roi, self._hand.size, (0.0, 1.0)))
            presence = float(out["Identity_1"].reshape(-1)[0])
            if presence < self.config.min_hand_presence:
                continue
            pts = bp.roi_to_image(out["Identity"].reshape(21, 3)[:, :2] / self._hand.size, roi)
            person.keypoints[part] = _inside(pts, presence, w, h)

    def _add_face(self, image: np.ndarray, person: Person) -> None:
        h, w = image.shape[:2]
        roi = bp.face_roi_from_pose(person.landmarks, self.config.face_scale)
        if roi.width < 8:
            return
        out = self._face(crop(image, roi, self._face.size, (0.0, 1.0)))
        presence = float(bp.sigmoid(out["conv2d_31"].reshape(-1)[0]))
        if presence < self.config.min_face_presence:
            return
        mesh = out["conv2d_21"].reshape(468, 3)[:, :2] / self._face.size
        pts = bp.roi_to_image(mesh[FACE68_FROM_MESH], roi)
        person.keypoints[wb.FACE] = _inside(pts, presence, w, h)


def _inside(points: np.ndarray, confidence: float, w: int, h: int) -> np.ndarray:
    """(N, 2) pixels -> (N, 3) with `confidence`, points outside the image missing."""
    out = np.c_[points, np.full(len(points), confidence)]
    inside = (points[:, 0] >= 0) & (points[:, 0] < w) & (points[:, 1] >= 0) & (points[:, 1] < h)
    out[~inside] = 0.0
    return out


def _same_person(a: Person, b: Person, fraction: float = 0.15, iou: float = 0.8) -> bool:
    """Two landmark results of one person (two detections, or a followed ROI that drifted onto
    someone): their body points lie within `fraction` of the smaller box of each other (median),
    or their boxes overlap by more than `iou` (the same person with left and right swapped).
    Mainly keypoints, not boxes: people in close contact have overlapping boxes."""
    if float(bp.box_iou(a.bbox, b.bbox[None])[0]) > iou:
        return True
    ka, kb = a.keypoints[wb.BODY], b.keypoints[wb.BODY]
    both = (ka[:, 2] > 0) & (kb[:, 2] > 0)
    if both.sum() < 3:
        return False
    size = min(float(max(a.bbox[2:] - a.bbox[:2])), float(max(b.bbox[2:] - b.bbox[:2])))
    return float(np.median(np.linalg.norm(ka[both, :2] - kb[both, :2], axis=1))) < fraction * size
