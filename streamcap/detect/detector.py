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
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from ai_edge_litert.interpreter import Interpreter

from streamcap.detect import blazepose as bp
from streamcap.detect import flow
from streamcap.detect.face import FACE68_FROM_MESH
from streamcap.detect.models import model_path
from streamcap.frames import Detection2D
from streamcap.keypoints import wholebody135 as wb

STAGES = ("person", "body", "hands", "face")
FLOW_MARGIN = 0.15  # the flow patch: the landmarks' box grown by this fraction of its longer side
UNTRUSTED_CONFIDENCE = 0.5  # a carried point that failed the flow's forward-backward check: its confidence times this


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
    # hands and face: run their models on a person's part at least every N-th frame (1: every
    # frame); in between, the last result is carried forward (mapped through the part's current
    # ROI, so it moves with the body) and the part is listed in Person.carried. A part whose ROI
    # moved by more than refresh_motion of its width since its model last ran is refreshed early.
    hands_face_every: int = 1
    refresh_motion: float = 0.25
    # people in contact (WholeBodyDetector._separate_contacts, docs/DETECTOR.md): limb points that
    # lie on another person's limb (on their segmentation, within contact_radius of their box from
    # one of their bones) are re-estimated with the other blanked out of the crop, or get
    # contact_confidence (under the tracker's 0.2); contact_margin: of mean landmark confidence,
    # under which a pair whose limbs lie on each other is too close to call
    separate_contacts: bool = True
    contact_radius: float = 0.05
    contact_margin: float = 0.05  # mean landmark confidence
    contact_confidence: float = 0.1
    # body: run the body landmark model on each followed person at least every N-th frame (1: every
    # frame), staggered across people (a person of phase k on the frames where (frame + k) % N == 0)
    # so that each frame costs about the same; in between, the person's last landmarks are carried
    # by optical flow (streamcap.detect.flow) and "body" is listed in Person.carried. A person whose
    # flow lost more than half of the points is refreshed at once.
    body_every: int = 1
    flow_size: int = 256  # the flow runs on a grey patch around the person at most this many pixels long
    flow_fb_error: float = 1.0  # forward-backward error (patch pixels) above which a point is not trusted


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
    outside the image). Channels are swapped on the crop, not on the whole image; scaled in place
    (a reversed-channel view and float temporaries cost 3.2 ms for 256 x 256; now 0.8-2 ms)."""
    patch = cv2.warpAffine(image_bgr, bp.roi_affine(roi, size), (size, size), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    out = cv2.cvtColor(patch, cv2.COLOR_BGR2RGB).astype(np.float32)
    lo, hi = value_range
    out *= (hi - lo) / 255.0
    if lo:
        out += lo
    return out


@dataclass(frozen=True)
class PartResult:
    """The last hand or face model result of one person's part, kept to be carried forward.

    roi: where the model ran; points: (N, 2) in that crop's normalised coordinates, None when the
    part was not found (presence under the threshold); age: frames since the model ran."""

    roi: bp.Roi
    points: np.ndarray | None
    presence: float
    age: int = 0


# hand / face parts: name -> wholebody135 slice
PARTS = {"left_hand": wb.LEFT_HAND, "right_hand": wb.RIGHT_HAND, "face": wb.FACE}


@dataclass
class Person:
    """One detected person: wholebody135 keypoints, box, and the landmarks that follow them.

    parts: the hand / face results behind the keypoints; carried: the parts whose keypoints are a
    previous frame's result carried forward ("body": DetectorConfig.body_every, the hands and face:
    hands_face_every)."""

    keypoints: np.ndarray
    bbox: np.ndarray
    score: float
    landmarks: np.ndarray = field(repr=False)  # (39, 2) BlazePose landmarks, pixels (33, 34: hip centre, body circle)
    confidence: np.ndarray = field(repr=False)  # (33,) the landmarks' confidences
    # the crop the body model last saw (carried: moved with the body) and its segmentation logits there
    roi: bp.Roi = field(repr=False)
    segmentation: np.ndarray = field(repr=False)  # (S, S)
    parts: dict[str, PartResult] = field(default_factory=dict, repr=False)
    carried: list[str] = field(default_factory=list)


@dataclass
class _Followed:
    """A person followed to the next image: the last result, the phase of the body schedule
    (body_every), and the grey patch of this image around the person when the next image carries
    the body by flow."""

    person: Person
    phase: int
    region: flow.Region | None = None
    patch: np.ndarray | None = None


class WholeBodyDetector:
    """Multi-person whole-body 2D keypoints from BGR images (see the module docstring).

    detect(image) -> list[Detection2D]; `timings` holds the last call's milliseconds per stage
    (STAGES) and `frames` counts calls. One instance per camera (it follows that camera's people)."""

    def __init__(self, config: DetectorConfig | None = None) -> None:
        self.config = config or DetectorConfig()
        t = self.config.threads
        self._person = TfliteModel("pose_detection", t)
        self._body = TfliteModel("pose_landmark_full", t)
        for name in ("hands_face_every", "body_every", "flow_size"):
            if getattr(self.config, name) < 1:
                raise ValueError(f"DetectorConfig.{name}: expected >= 1, got {getattr(self.config, name)}")
        if self.config.hand_model not in ("full", "lite"):
            raise ValueError(f"DetectorConfig.hand_model: expected 'full' or 'lite', got {self.config.hand_model!r}")
        self._hand = TfliteModel(f"hand_landmark_{self.config.hand_model}", t) if self.config.hands else None
        self._face = TfliteModel("face_landmark", t) if self.config.face else None
        self._anchors = bp.ssd_anchors(bp.POSE_DETECTOR_ANCHORS)
        self._followed: list[_Followed] = []  # the last image's people: followed, their body and parts carried forward
        self.frames = 0
        self.timings = dict.fromkeys(STAGES, 0.0)
        self.contact_reruns = 0  # body model re-runs for people in contact (separate_contacts), all calls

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
            followed = _match_rois(rois, self._followed)
        else:
            followed = list(self._followed)
            rois = [bp.pose_roi(f.person.landmarks[33:35]) for f in followed]
        t1 = time.perf_counter()
        self.timings["person"] = (t1 - t0) * 1e3
        people: list[Person] = []
        phases: list[int] = []  # the body schedule's phase of each of `people`
        taken = [f.phase for f in followed if f is not None]
        for roi, last in zip(rois, followed):
            person = None
            if last is not None and (self.frames + last.phase) % cfg.body_every != 0:
                person = self._carry_body(image_bgr, last)
            if person is None:
                person = self._body_landmarks(image_bgr, roi)
            if person is not None and not any(_same_person(person, q) for q in people):
                people.append(person)
                if last is None:  # a new person: the least used phase, so that each frame costs the same
                    taken.append(min(range(cfg.body_every), key=taken.count))
                phases.append(last.phase if last is not None else taken[-1])
        if cfg.separate_contacts and len(people) > 1:
            people = self._separate_contacts(image_bgr, people)
        self.timings["body"] = (time.perf_counter() - t1) * 1e3
        h, w = image_bgr.shape[:2]
        for person, last in zip(people, _match_previous(people, [f.person for f in self._followed])):
            for name, slot in PARTS.items():
                stage = "face" if name == "face" else "hands"
                if (self._face if stage == "face" else self._hand) is None:
                    continue
                t = time.perf_counter()
                roi = self.part_roi(person, name)
                if roi.width >= 8:  # smaller: nothing to look at
                    result = self._part(image_bgr, person, name, roi, last.parts.get(name) if last else None)
                    person.parts[name] = result
                    if result.points is not None:
                        person.keypoints[slot] = _inside(bp.roi_to_image(result.points, roi), result.presence, w, h)
                self.timings[stage] += (time.perf_counter() - t) * 1e3
        t2 = time.perf_counter()
        self._followed = [self._follow(image_bgr, p, phase) for p, phase in zip(people, phases)]
        self.timings["body"] += (time.perf_counter() - t2) * 1e3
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

    def _body_landmarks(self, image: np.ndarray, roi: bp.Roi, blank: np.ndarray | None = None) -> Person | None:
        """The body model's person in `roi`, None when it finds none; `blank`: (S, S) bool crop
        pixels replaced by the crop's mean colour first (other people, see _separate_contacts)."""
        x = crop(image, roi, self._body.size, (0.0, 1.0))
        if blank is not None:
            x[blank] = x.reshape(-1, 3).mean(0)
        out = self._body(x)
        presence = float(out["Identity_1"].reshape(-1)[0])
        if presence < self.config.min_pose_presence:
            return None
        raw = out["Identity"].reshape(39, 5)
        points = bp.roi_to_image(raw[:, :2] / self._body.size, roi)
        confidence = bp.sigmoid(raw[:33, 3]) * presence
        if confidence.mean() < self.config.min_body_confidence:
            return None
        return _person(points, confidence, presence, roi, out["Identity_2"][..., 0], image.shape)

    def _carry_body(self, image: np.ndarray, last: _Followed) -> Person | None:
        """The last body landmarks carried into this image by optical flow (listed in
        person.carried), or None when the flow lost more than half of them or the image changed
        size (then the model runs)."""
        if last.patch is None:
            return None
        current = flow.grey_patch(image, last.region)
        if current.shape != last.patch.shape:
            return None
        # the 33 landmarks are tracked; the ROI points (33-38) are not image features: they move with the body
        carried = flow.carry_landmarks(last.patch, current, last.person.landmarks, 33, last.region, self.config.flow_fb_error)
        if carried is None:
            return None
        moved, trusted = carried
        confidence = np.where(trusted, last.person.confidence, UNTRUSTED_CONFIDENCE * last.person.confidence)
        # the crop and segmentation of the last model run, moved with the body (the contact test reads them)
        shift = np.median(moved[:33] - last.person.landmarks[:33], axis=0)
        roi = replace(last.person.roi, cx=last.person.roi.cx + shift[0], cy=last.person.roi.cy + shift[1])
        person = _person(moved, confidence, last.person.score, roi, last.person.segmentation, image.shape)
        if person is not None:
            person.carried.append("body")
        return person

    def _follow(self, image: np.ndarray, person: Person, phase: int) -> _Followed:
        """The person followed to the next image, with this image's grey patch around them when the
        body schedule carries them there."""
        cfg = self.config
        if cfg.body_every == 1 or (self.frames + 1 + phase) % cfg.body_every == 0:
            return _Followed(person, phase)
        h, w = image.shape[:2]
        region = flow.flow_region(person.landmarks[:33], (w, h), FLOW_MARGIN, cfg.flow_size)
        return _Followed(person, phase, region, None if region is None else flow.grey_patch(image, region))

    def _separate_contacts(self, image: np.ndarray, people: list[Person]) -> list[Person]:
        """People in contact: the landmark model can follow another person's limb (measured on the
        composited two-person demo: the rendered woman gets the subject's shank as hers). Where a
        person's limb landmarks lie on another person's limb (`_on_other_limbs`), the less sure
        of the two yields: the one whose mean landmark confidence is under the other's by more
        than contact_margin (on the demo, of the 31 pairs whose limbs lie on each other, the woman
        yields in 19, the subject in 2, 10 are too close to call; nothing else measured in one
        view tells whose limb it is, see docs/DETECTOR.md); too close to call, the flagged person
        yields when the other's points are not on theirs, and when they are (one of them took the
        other's limb) both get contact_confidence there. A person who yields is re-estimated:
        the body model runs again on their crop with those others' segmentation blanked out (the
        crop's mean colour), and the re-run is kept when the flagged points came off their limbs,
        else the flagged points get contact_confidence (under the tracker's 0.2, so that the
        other views decide)."""
        cfg = self.config
        size = self._body.size
        n = len(people)
        on = [[_on_other_limbs(a, [b], cfg.contact_radius) if b is not a else None for b in people] for a in people]
        mean = [float(p.confidence[:33].mean()) for p in people]
        out = []
        for i, a in enumerate(people):
            undecided = np.zeros(len(a.confidence), dtype=bool)
            yields_to = []
            for j in range(n):
                if j == i or not on[i][j].any():
                    continue
                if mean[i] + cfg.contact_margin < mean[j] or (not on[j][i].any() and mean[j] + cfg.contact_margin >= mean[i]):
                    yields_to.append(j)
                elif mean[j] + cfg.contact_margin >= mean[i]:
                    undecided |= on[i][j]
            flagged = np.any([on[i][j] for j in yields_to], axis=0) if yields_to else np.zeros_like(undecided)
            if yields_to and not undecided.any():
                self.contact_reruns += 1
                front = [people[j] for j in yields_to]
                blank = np.zeros((size, size), dtype=bool)
                for b in front:
                    blank |= bp.mask_in_roi(b.segmentation, b.roi, a.roi, size)
                again = self._body_landmarks(image, a.roi, blank)
                if again is not None and not _on_other_limbs(again, front, cfg.contact_radius)[flagged].any():
                    out.append(again)
                    continue
            lowered = undecided | flagged
            if lowered.any():
                confidence = a.confidence.copy()
                confidence[lowered] = np.minimum(confidence[lowered], cfg.contact_confidence)
                a = replace(_person(a.landmarks, confidence, a.score, a.roi, a.segmentation, image.shape), carried=a.carried)
            out.append(a)
        return out

    def part_roi(self, person: Person, name: str) -> bp.Roi:
        """The crop where the hand (left_hand, right_hand) or face model looks, from the body landmarks."""
        if name == "face":
            return bp.face_roi_from_pose(person.landmarks, self.config.face_scale)
        wrist, pinky, index = (person.landmarks[i] for i in bp.BLAZEPOSE_HAND_POINTS[name.split("_")[0]])
        return bp.hand_roi_from_pose(wrist, pinky, index, self.config.hand_scale)

    def _part(self, image: np.ndarray, person: Person, name: str, roi: bp.Roi, last: PartResult | None) -> PartResult:
        """This frame's result for one hand or the face in `roi`: the last one carried forward
        (listed in person.carried) while it is young and its ROI has hardly moved, else the model's."""
        cfg = self.config
        if last is not None and last.age + 1 < cfg.hands_face_every and bp.roi_shift(last.roi, roi) <= cfg.refresh_motion:
            person.carried.append(name)
            return replace(last, age=last.age + 1)
        if name == "face":
            out = self._face(crop(image, roi, self._face.size, (0.0, 1.0)))
            presence = float(bp.sigmoid(out["conv2d_31"].reshape(-1)[0]))
            points = out["conv2d_21"].reshape(468, 3)[FACE68_FROM_MESH, :2] / self._face.size
            found = presence >= cfg.min_face_presence
        else:
            out = self._hand(crop(image, roi, self._hand.size, (0.0, 1.0)))
            presence = float(out["Identity_1"].reshape(-1)[0])
            points = out["Identity"].reshape(21, 3)[:, :2] / self._hand.size
            found = presence >= cfg.min_hand_presence
        return PartResult(roi, points if found else None, presence)


def _person(points: np.ndarray, confidence: np.ndarray, score: float, roi: bp.Roi, segmentation: np.ndarray,
            image_shape: tuple) -> Person | None:
    """A Person from (39, 2) BlazePose landmarks (pixels), their (33,) confidences, the crop and
    its segmentation; None when no body point lies in the image."""
    h, w = image_shape[:2]
    kp = np.zeros((wb.NUM_KEYPOINTS, 3))
    kp[wb.BODY] = bp.blazepose_to_body25(points, confidence, (w, h))
    seen = kp[wb.BODY][kp[wb.BODY][:, 2] > 0, :2]
    if len(seen) == 0:
        return None
    return Person(kp, np.concatenate([seen.min(0), seen.max(0)]), score, points, confidence, roi, segmentation)


_BONES = np.array(bp.BLAZEPOSE_LIMB_BONES)


def _on_other_limbs(person: Person, others: list[Person], radius: float) -> np.ndarray:
    """(33,) bool: the person's limb landmarks (BLAZEPOSE_LIMB_POINTS) that lie on another
    person's limb: on that person's segmentation and within `radius` of their box size from one
    of their limb bones."""
    limbs = np.array(bp.BLAZEPOSE_LIMB_POINTS)
    points = person.landmarks[limbs]
    on_limb = np.zeros(len(limbs), dtype=bool)
    for b in others:
        near = bp.segment_distances(points, b.landmarks[_BONES[:, 0]], b.landmarks[_BONES[:, 1]]).min(1)
        on_limb |= (near < radius * _box_size(b)) & bp.on_mask(points, b.roi, b.segmentation)
    out = np.zeros(len(person.confidence), dtype=bool)
    out[limbs] = on_limb
    return out


def _match_rois(rois: list[bp.Roi], followed: list[_Followed], fraction: float = 0.25) -> list[_Followed | None]:
    """For each ROI of the person detector, the followed person it finds again (the nearest
    whose landmarks' ROI centre lies within `fraction` of the ROI's width, each used once), or None."""
    candidates = []
    for i, roi in enumerate(rois):
        for j, f in enumerate(followed):
            own = bp.pose_roi(f.person.landmarks[33:35])
            d = float(np.hypot(own.cx - roi.cx, own.cy - roi.cy))
            if d < fraction * roi.width:
                candidates.append((d, i, j))
    return _closest_first(candidates, len(rois), followed)


def _inside(points: np.ndarray, confidence: float, w: int, h: int) -> np.ndarray:
    """(N, 2) pixels -> (N, 3) with `confidence`, points outside the image missing."""
    out = np.c_[points, np.full(len(points), confidence)]
    inside = (points[:, 0] >= 0) & (points[:, 0] < w) & (points[:, 1] >= 0) & (points[:, 1] < h)
    out[~inside] = 0.0
    return out


def _match_previous(people: list[Person], previous: list[Person], fraction: float = 0.15) -> list[Person | None]:
    """For each person, the previous image's person with the same body (median body-point
    distance under `fraction` of the smaller box, closest first, each used once), or None."""
    candidates = []
    for i, a in enumerate(people):
        for j, b in enumerate(previous):
            d = _body_distance(a, b)
            if d is not None and d < fraction * min(_box_size(a), _box_size(b)):
                candidates.append((d, i, j))
    return _closest_first(candidates, len(people), previous)


def _closest_first(candidates: list[tuple[float, int, int]], n: int, items: list) -> list:
    """Greedy matching: for each of n slots, the item of the closest (distance, slot, item)
    candidate whose slot and item are both still free, or None."""
    out: list = [None] * n
    used: set[int] = set()
    for _, i, j in sorted(candidates):
        if out[i] is None and j not in used:
            out[i] = items[j]
            used.add(j)
    return out


def _box_size(p: Person) -> float:
    return float(max(p.bbox[2:] - p.bbox[:2]))


def _body_distance(a: Person, b: Person) -> float | None:
    """Median pixel distance between the body points both people have (None under 3 such points)."""
    ka, kb = a.keypoints[wb.BODY], b.keypoints[wb.BODY]
    both = (ka[:, 2] > 0) & (kb[:, 2] > 0)
    if both.sum() < 3:
        return None
    return float(np.median(np.linalg.norm(ka[both, :2] - kb[both, :2], axis=1)))


def _same_person(a: Person, b: Person, fraction: float = 0.15, iou: float = 0.8) -> bool:
    """Two landmark results of one person (two detections, or a followed ROI that drifted onto
    someone): their body points lie within `fraction` of the smaller box of each other (median),
    or their boxes overlap by more than `iou` (the same person with left and right swapped).
    Mainly keypoints, not boxes: people in close contact have overlapping boxes."""
    if float(bp.box_iou(a.bbox, b.bbox[None])[0]) > iou:
        return True
    d = _body_distance(a, b)
    return d is not None and d < fraction * min(_box_size(a), _box_size(b))
