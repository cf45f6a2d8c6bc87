"""Comparing two detectors' 2D keypoints on the same images (ours vs OpenPose's, for example).

People are paired per image by their BODY_25 keypoint boxes (greedy, best IoU first); distances
are taken on the BODY_25 points both detectors have, and scaled by the reference person's box
(its longer side) for PCK.
"""

from __future__ import annotations

import numpy as np

from streamcap.detect.blazepose import box_iou
from streamcap.frames import Detection2D
from streamcap.keypoints import wholebody135 as wb


def body_box(kp: np.ndarray) -> np.ndarray | None:
    """(4,) box of the confident BODY_25 points of a (135, 3) array, None when there are none."""
    body = kp[wb.BODY]
    ok = body[:, 2] > 0
    if not ok.any():
        return None
    return np.concatenate([body[ok, :2].min(0), body[ok, :2].max(0)])


def pair_people(ours: list[Detection2D], reference: list[Detection2D], min_iou: float = 0.3) -> list[tuple[int, int]]:
    """(our index, reference index) pairs by body-box IoU, greedy from the best, IoU >= min_iou."""
    boxes_a = [body_box(d.keypoints) for d in ours]
    boxes_b = [body_box(d.keypoints) for d in reference]
    candidates = []
    for i, a in enumerate(boxes_a):
        for j, b in enumerate(boxes_b):
            if a is not None and b is not None:
                iou = float(box_iou(a, b[None])[0])
                if iou >= min_iou:
                    candidates.append((iou, i, j))
    pairs, used_a, used_b = [], set(), set()
    for _, i, j in sorted(candidates, reverse=True):
        if i not in used_a and j not in used_b:
            pairs.append((i, j))
            used_a.add(i)
            used_b.add(j)
    return pairs


def body_distances(ours: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, float]:
    """(25,) pixel distances between two (135, 3) people's BODY_25 points (NaN where either lacks
    the point) and the reference's box size (longer side, pixels)."""
    a, b = ours[wb.BODY], reference[wb.BODY]
    both = (a[:, 2] > 0) & (b[:, 2] > 0)
    d = np.full(25, np.nan)
    d[both] = np.linalg.norm(a[both, :2] - b[both, :2], axis=1)
    box = body_box(reference)
    return d, float(max(box[2:] - box[:2])) if box is not None else float("nan")


def pck(distances: np.ndarray, box_sizes: np.ndarray, fraction: float) -> np.ndarray:
    """Per joint: the share of (person, image) samples within fraction x box size. distances
    (S, 25) with NaN for absent points, box_sizes (S,); NaN for a joint with no sample."""
    ok = ~np.isnan(distances)
    hit = (distances <= fraction * box_sizes[:, None]) & ok
    n = ok.sum(0)
    return np.where(n > 0, hit.sum(0) / np.maximum(n, 1), np.nan)
