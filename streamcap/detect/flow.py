"""Pure kernels that carry a person's body landmarks from one frame to the next by sparse
pyramidal Lucas-Kanade optical flow (OpenCV), for the frames on which the body model does not run
(DetectorConfig.body_every).

The flow runs on a grey patch around the person (the landmarks' box plus a margin), halved until
its longer side is at most `max_side` pixels (halving by pixel averaging is OpenCV's fast path:
0.1 ms where an arbitrary scale costs 2.4 ms for a 1 Mpx patch): the cost per person is bounded
whatever the image's resolution, and the flow's error stays about a fixed fraction of the
person's size. Each point is tracked forward (previous -> current) and back; a point that does not
come back to within `max_fb_error` patch pixels of where it started is not trusted, and moves with
the rest of the body instead (the similarity transform of the trusted points).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

WINDOW = 21  # LK window, patch pixels
LEVELS = 3  # pyramid levels above the patch: motions up to about WINDOW * 2**LEVELS / 2 patch pixels
_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)


@dataclass(frozen=True)
class Region:
    """An axis-aligned image region (integer pixels, clipped to the image) and how many times its
    grey patch is halved (patch pixels per image pixel: scale = 2 ** -halvings)."""

    x0: int
    y0: int
    x1: int
    y1: int
    halvings: int

    @property
    def scale(self) -> float:
        return 0.5 ** self.halvings


def flow_region(points: np.ndarray, image_size: tuple[int, int], margin: float, max_side: int) -> Region | None:
    """The region around (N, 2) pixel points: their box grown by `margin` of its longer side on
    each side, clipped to the image (w, h); None when nothing of it is inside the image."""
    w, h = image_size
    lo, hi = points.min(0), points.max(0)
    pad = margin * float(max(hi - lo))
    x0, y0 = (int(max(0, np.floor(v - pad))) for v in lo)
    x1, y1 = int(min(w, np.ceil(hi[0] + pad))), int(min(h, np.ceil(hi[1] + pad)))
    if x1 - x0 < WINDOW or y1 - y0 < WINDOW:
        return None
    halvings = max(0, int(np.ceil(np.log2(max(x1 - x0, y1 - y0) / max_side))))
    return Region(x0, y0, x1, y1, halvings)


def grey_patch(image_bgr: np.ndarray, region: Region) -> np.ndarray:
    """The region of a BGR image as a grey uint8 patch, halved region.halvings times (2 x 2 means;
    an odd last row or column is dropped)."""
    patch = cv2.cvtColor(image_bgr[region.y0:region.y1, region.x0:region.x1], cv2.COLOR_BGR2GRAY)
    for _ in range(region.halvings):
        h, w = patch.shape[0] // 2, patch.shape[1] // 2
        patch = cv2.resize(patch[:2 * h, :2 * w], (w, h), interpolation=cv2.INTER_AREA)
    return patch


def track_points(previous: np.ndarray, current: np.ndarray, points_px: np.ndarray, region: Region,
                 max_fb_error: float) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) image pixels in the previous patch -> (their image pixels in the current patch (N, 2),
    trusted (N,) bool: tracked both ways, inside the patch, back within max_fb_error patch pixels).
    Both patches are of `region`."""
    offset = np.array([region.x0, region.y0], np.float64)
    p0 = ((points_px - offset) * region.scale).astype(np.float32).reshape(-1, 1, 2)
    lk = dict(winSize=(WINDOW, WINDOW), maxLevel=LEVELS, criteria=_CRITERIA)
    p1, forward, _ = cv2.calcOpticalFlowPyrLK(previous, current, p0, None, **lk)
    back, backward, _ = cv2.calcOpticalFlowPyrLK(current, previous, p1, None, **lk)
    fb = np.linalg.norm((back - p0).reshape(-1, 2), axis=1)
    size = np.array([current.shape[1], current.shape[0]])
    inside = ((p1.reshape(-1, 2) >= 0) & (p1.reshape(-1, 2) < size)).all(1)
    trusted = (forward.reshape(-1) == 1) & (backward.reshape(-1) == 1) & inside & (fb <= max_fb_error)
    return p1.reshape(-1, 2).astype(np.float64) / region.scale + offset, trusted


def move_with_body(previous_px: np.ndarray, tracked_px: np.ndarray, trusted: np.ndarray) -> np.ndarray | None:
    """Every point's new position: the tracked one where trusted, else the previous one moved by
    the similarity transform (shift, turn, scale) that best maps the trusted points (RANSAC).
    None under 3 trusted points."""
    if trusted.sum() < 3:
        return None
    transform, _ = cv2.estimateAffinePartial2D(previous_px[trusted], tracked_px[trusted], method=cv2.RANSAC,
                                               ransacReprojThreshold=3.0)
    if transform is None:
        return None
    out = previous_px @ transform[:, :2].T + transform[:, 2]
    out[trusted] = tracked_px[trusted]
    return out


def carry_landmarks(previous: np.ndarray, current: np.ndarray, landmarks_px: np.ndarray, features: int, region: Region,
                    max_fb_error: float, min_trusted: float = 0.5) -> tuple[np.ndarray, np.ndarray] | None:
    """(M, 2) landmarks of the previous patch -> (their positions in the current one (M, 2),
    trusted (features,) bool). The first `features` landmarks are tracked; the rest (points that
    are not image features, e.g. BlazePose's ROI points) move with the body. None when under
    `min_trusted` of the tracked ones are trusted (the flow lost the person)."""
    tracked, trusted = track_points(previous, current, landmarks_px[:features], region, max_fb_error)
    if trusted.mean() < min_trusted:
        return None
    rest = len(landmarks_px) - features
    moved = move_with_body(landmarks_px, np.vstack([tracked, landmarks_px[features:]]), np.r_[trusted, np.zeros(rest, bool)])
    return None if moved is None else (moved, trusted)
