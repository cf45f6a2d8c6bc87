"""Pure decode kernels of the MediaPipe TFLite models (BlazePose person detector and landmarks,
hand landmarks, face mesh).

Geometry is in image pixels (x right, y down). A region of interest (`Roi`) is a rotated
rectangle: centre, width, height and a rotation in radians; its crop axes in the image are
u = width (cos r, sin r) and v = height (-sin r, cos r), so a crop's normalised point (a, b) in
[0, 1]^2 lies at centre + (a - 0.5) u + (b - 0.5) v. The models see crops made with `roi_affine`;
their outputs come back to pixels with `roi_to_image`. Constants follow MediaPipe's graphs
(pose_detection_cpu, pose_landmark_by_roi_cpu, holistic's hand placement).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from streamcap.keypoints.wholebody135 import BODY_25_NAMES


@dataclass(frozen=True)
class Roi:
    """A rotated rectangle in image pixels (see the module docstring)."""

    cx: float
    cy: float
    width: float
    height: float
    rotation: float = 0.0

    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        return np.array([c, s]) * self.width, np.array([-s, c]) * self.height


@dataclass(frozen=True)
class AnchorSpec:
    """SSD anchor options (MediaPipe SsdAnchorsCalculator, fixed_anchor_size = true)."""

    input_size: int
    strides: tuple[int, ...]
    anchors_per_layer: int = 2  # aspect ratio 1.0 plus the interpolated scale


POSE_DETECTOR_ANCHORS = AnchorSpec(224, (8, 16, 32, 32, 32))


def ssd_anchors(spec: AnchorSpec) -> np.ndarray:
    """(N, 2) anchor centres in [0, 1] (x, y); consecutive layers of one stride share a grid
    (their anchors interleave per cell), as MediaPipe generates them."""
    out = []
    i = 0
    while i < len(spec.strides):
        stride = spec.strides[i]
        j = i
        while j < len(spec.strides) and spec.strides[j] == stride:
            j += 1
        per_cell = spec.anchors_per_layer * (j - i)
        n = math.ceil(spec.input_size / stride)
        ys, xs = np.meshgrid((np.arange(n) + 0.5) / n, (np.arange(n) + 0.5) / n, indexing="ij")
        cells = np.stack([xs.ravel(), ys.ravel()], axis=1)
        out.append(np.repeat(cells, per_cell, axis=0))
        i = j
    return np.concatenate(out).astype(np.float64)


def sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(x, -100.0, 100.0)))


def decode_detections(raw_boxes: np.ndarray, raw_scores: np.ndarray, anchors: np.ndarray, input_size: int,
                      min_score: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """SSD regressors -> (boxes (M, 4) x0 y0 x1 y1, keypoints (M, K, 2), scores (M,)), in the
    detector input's normalised [0, 1] coordinates, keeping scores >= min_score.

    raw_boxes (N, 4 + 2K): centre offset, size, then K keypoint offsets, in input pixels
    relative to the anchor centre; raw_scores (N,) or (N, 1) logits."""
    raw_boxes = np.asarray(raw_boxes, dtype=np.float64).reshape(len(anchors), -1)
    scores = sigmoid(np.asarray(raw_scores, dtype=np.float64).reshape(-1))
    keep = scores >= min_score
    raw, anc, scores = raw_boxes[keep] / input_size, anchors[keep], scores[keep]
    centre = raw[:, 0:2] + anc
    half = raw[:, 2:4] / 2
    boxes = np.concatenate([centre - half, centre + half], axis=1)
    keypoints = raw[:, 4:].reshape(len(raw), (raw_boxes.shape[1] - 4) // 2, 2) + anc[:, None, :]
    return boxes, keypoints, scores


def box_iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one (4,) box with (M, 4) boxes (x0 y0 x1 y1)."""
    lo = np.maximum(box[:2], boxes[:, :2])
    hi = np.minimum(box[2:], boxes[:, 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=1)
    area = lambda b: np.prod(np.clip(b[..., 2:] - b[..., :2], 0, None), axis=-1)  # noqa: E731
    union = area(box) + area(boxes) - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def weighted_nms(boxes: np.ndarray, keypoints: np.ndarray, scores: np.ndarray, iou_threshold: float,
                 max_detections: int) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """MediaPipe's weighted non-maximum suppression: each kept detection is the score-weighted
    mean of the candidates overlapping the best remaining one by more than iou_threshold.
    Returns up to max_detections (box, keypoints, score), best first."""
    order = np.argsort(-scores, kind="stable")
    remaining = order
    out = []
    while len(remaining) and len(out) < max_detections:
        best = remaining[0]
        overlap = box_iou(boxes[best], boxes[remaining]) > iou_threshold
        group = remaining[overlap]
        w = scores[group][:, None]
        box = (boxes[group] * w).sum(0) / w.sum()
        kps = (keypoints[group] * w[:, :, None]).sum(0) / w.sum()
        out.append((box, kps, float(scores[best])))
        remaining = remaining[~overlap]
    return out


def normalise_angle(a: float) -> float:
    return a - 2 * math.pi * math.floor((a + math.pi) / (2 * math.pi))


def aligned_roi(start: np.ndarray, end: np.ndarray, size: float, scale: float, target_angle: float = math.pi / 2,
                centre: np.ndarray | None = None) -> Roi:
    """A square ROI of side size x scale, rotated so that start -> end points along target_angle
    (90 degrees: up in the crop), centred on `centre` (default: start). Pixels."""
    rotation = normalise_angle(target_angle - math.atan2(-(end[1] - start[1]), end[0] - start[0]))
    c = start if centre is None else centre
    side = size * scale
    return Roi(float(c[0]), float(c[1]), side, side, rotation)


def pose_roi(keypoints_px: np.ndarray, scale: float = 1.25) -> Roi:
    """The body-landmark ROI of a pose detection: centred on keypoint 0 (hip centre), side twice
    the distance to keypoint 1 (the full-body circle) x scale, rotated so the body is upright."""
    hip, top = keypoints_px[0], keypoints_px[1]
    return aligned_roi(hip, top, 2 * float(np.linalg.norm(top - hip)), scale)


def image_roi(width: int, height: int) -> Roi:
    """The square ROI around a whole image (letterboxing it into a square detector input)."""
    side = float(max(width, height))
    return Roi(width / 2, height / 2, side, side)


def roi_affine(roi: Roi, size: int) -> np.ndarray:
    """(2, 3) affine mapping image pixels to the size x size crop of `roi` (for cv2.warpAffine)."""
    u, v = roi.axes()
    c = np.array([roi.cx, roi.cy])
    src = np.stack([c - u / 2 - v / 2, c + u / 2 - v / 2, c - u / 2 + v / 2])
    dst = np.array([[0, 0], [size, 0], [0, size]], dtype=np.float64)
    a = np.linalg.solve(np.c_[src, np.ones(3)], dst)  # exact for three points
    return a.T


def roi_to_image(points: np.ndarray, roi: Roi) -> np.ndarray:
    """(..., 2) normalised crop coordinates in [0, 1] -> image pixels."""
    u, v = roi.axes()
    p = np.asarray(points, dtype=np.float64)
    return np.array([roi.cx, roi.cy]) + (p[..., :1] - 0.5) * u + (p[..., 1:2] - 0.5) * v


def image_to_roi(points: np.ndarray, roi: Roi) -> np.ndarray:
    """(..., 2) image pixels -> normalised crop coordinates of `roi` (the inverse of roi_to_image)."""
    u, v = roi.axes()
    d = np.asarray(points, dtype=np.float64) - np.array([roi.cx, roi.cy])
    return np.stack([d @ u / (u @ u), d @ v / (v @ v)], axis=-1) + 0.5


def on_mask(points: np.ndarray, roi: Roi, logits: np.ndarray) -> np.ndarray:
    """(N,) bool: which (N, 2) image points fall on the person of a segmentation (logits > 0, the
    body model's (S, S) output for the crop of `roi`); points outside the crop are off it."""
    size = logits.shape[0]
    ij = np.floor(image_to_roi(points, roi) * size).astype(int)
    inside = ((ij >= 0) & (ij < size)).all(axis=1)
    out = np.zeros(len(ij), dtype=bool)
    out[inside] = logits[ij[inside, 1], ij[inside, 0]] > 0
    return out


def segment_distances(points: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """(N, M) distances from (N, 2) points to the M segments starts[m] -> ends[m] ((M, 2) each)."""
    d = ends - starts
    t = np.einsum("nmk,mk->nm", points[:, None, :] - starts[None], d) / np.maximum((d * d).sum(1), 1e-12)
    nearest = starts[None] + np.clip(t, 0.0, 1.0)[..., None] * d[None]
    return np.linalg.norm(points[:, None, :] - nearest, axis=2)


def mask_in_roi(logits: np.ndarray, source: Roi, target: Roi, size: int) -> np.ndarray:
    """(size, size) bool: the person of a segmentation made in the crop of `source` (logits > 0),
    as seen in the size x size crop of `target`."""
    s = logits.shape[0]
    to_source = np.vstack([roi_affine(source, s), [0.0, 0.0, 1.0]])
    to_target = np.vstack([roi_affine(target, size), [0.0, 0.0, 1.0]])
    source_to_target = (to_target @ np.linalg.inv(to_source))[:2]
    warped = cv2.warpAffine(logits.astype(np.float32), source_to_target, (size, size), flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    return warped > 0


def roi_shift(a: Roi, b: Roi) -> float:
    """How far ROI b is from ROI a: the largest displacement of a corner, as a fraction of a's width
    (covers moving, scaling and turning)."""
    corners = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    return float(np.linalg.norm(roi_to_image(corners, a) - roi_to_image(corners, b), axis=1).max()) / a.width


# BlazePose's 33 landmarks -> BODY_25 slots (the subject's own left/right; no small toes).
BLAZEPOSE_TO_BODY25 = {
    "nose": 0, "right_shoulder": 12, "right_elbow": 14, "right_wrist": 16, "left_shoulder": 11,
    "left_elbow": 13, "left_wrist": 15, "right_hip": 24, "right_knee": 26, "right_ankle": 28,
    "left_hip": 23, "left_knee": 25, "left_ankle": 27, "right_eye": 5, "left_eye": 2, "right_ear": 8,
    "left_ear": 7, "left_big_toe": 31, "left_heel": 29, "right_big_toe": 32, "right_heel": 30,
}
# BODY_25 points that are midpoints of two BlazePose landmarks
BLAZEPOSE_MIDPOINTS = {"neck": (11, 12), "mid_hip": (23, 24)}
# BlazePose landmarks of the arms and legs below the shoulders and hips (elbows, wrists, hand
# points, knees, ankles, heels, foot index): the ones that can stray onto another person's limb
BLAZEPOSE_LIMB_POINTS = (13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 25, 26, 27, 28, 29, 30, 31, 32)
# BlazePose limb bones (upper arms, forearms, thighs, shanks, heel-ankle-foot index), as landmark pairs
BLAZEPOSE_LIMB_BONES = ((11, 13), (13, 15), (12, 14), (14, 16), (23, 25), (25, 27), (24, 26), (26, 28),
                        (27, 29), (29, 31), (27, 31), (28, 30), (30, 32), (28, 32))
# per side: (wrist, pinky, index) BlazePose landmarks, for the hand ROI
BLAZEPOSE_HAND_POINTS = {"left": (15, 17, 19), "right": (16, 18, 20)}


def blazepose_to_body25(points_px: np.ndarray, confidence: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """(33, 2) BlazePose landmarks (pixels) and (33,) confidences -> (25, 3) BODY_25 keypoints.

    Small toes (no BlazePose landmark) and points outside the image are missing (0, 0, 0)."""
    w, h = image_size
    out = np.zeros((25, 3))
    for i, name in enumerate(BODY_25_NAMES):
        if name in BLAZEPOSE_TO_BODY25:
            j = BLAZEPOSE_TO_BODY25[name]
            out[i] = (*points_px[j], confidence[j])
        elif name in BLAZEPOSE_MIDPOINTS:
            a, b = BLAZEPOSE_MIDPOINTS[name]
            out[i] = (*(points_px[a] + points_px[b]) / 2, min(confidence[a], confidence[b]))
    inside = (out[:, 0] >= 0) & (out[:, 0] < w) & (out[:, 1] >= 0) & (out[:, 1] < h)
    out[~inside | (out[:, 2] <= 0)] = 0.0
    return out


def hand_roi_from_pose(wrist: np.ndarray, pinky: np.ndarray, index: np.ndarray, scale: float) -> Roi:
    """The hand-landmark ROI from BlazePose's wrist, pinky and index landmarks (MediaPipe
    Holistic's pose-to-hand step): the middle finger is estimated as (2 index + pinky) / 3, the crop
    is centred there, oriented wrist -> middle and scale x the wrist-middle distance wide."""
    middle = (2 * index + pinky) / 3
    size = float(np.linalg.norm(middle - wrist))
    return aligned_roi(wrist, middle, size, scale, centre=middle)


def face_roi_from_pose(points_px: np.ndarray, scale: float) -> Roi:
    """The face-landmark ROI from BlazePose's 11 face landmarks (nose, eyes, ears, mouth): centred on
    their mean, upright along the eyes (right eye -> left eye horizontal), scale x the ear-to-ear width."""
    face = points_px[:11]
    right_eye, left_eye = points_px[5], points_px[2]
    width = float(np.linalg.norm(points_px[7] - points_px[8]))
    return aligned_roi(right_eye, left_eye, width, scale, target_angle=0.0, centre=face.mean(0))


def tiles(width: int, height: int, size: int, overlap: float = 0.25) -> list[Roi]:
    """Square size x size ROIs covering the image with at least `overlap` between neighbours
    ([] when size is 0 or not smaller than the image's long side)."""
    if size <= 0 or size >= max(width, height):
        return []

    def starts(length: int) -> list[float]:
        if size >= length:
            return [(length - size) / 2]
        n = math.ceil((length - size) / (size * (1 - overlap))) + 1
        return list(np.linspace(0, length - size, n))

    return [Roi(x + size / 2, y + size / 2, size, size) for y in starts(height) for x in starts(width)]
