"""Appearance descriptors of detected people from image crops, and their similarity.

The default descriptor is a set of HSV colour histograms of body-part regions defined by the
keypoints (torso, upper/lower arms, thighs, shins): clothing colour is what tells people apart in
close contact when their skeletons overlap. Anything with the `DescriptorExtractor` call
signature (e.g. a learned re-identification embedding) can replace it; descriptors are compared
by `appearance_similarity`, which maps a distance to (0, 1) with a sigmoid as in the paper.
"""

from __future__ import annotations

from typing import Protocol

import cv2
import numpy as np

# BODY_25 indices: (a, b) segments; the torso is the quad (right shoulder, left shoulder, left hip, right hip).
TORSO = (2, 5, 12, 9)
LIMB_SEGMENTS = ((2, 3), (3, 4), (5, 6), (6, 7), (9, 10), (10, 11), (12, 13), (13, 14))
PART_NAMES = ("torso", "r_upper_arm", "r_forearm", "l_upper_arm", "l_forearm", "r_thigh", "r_shin", "l_thigh", "l_shin")


class DescriptorExtractor(Protocol):
    """image (H, W, 3) BGR uint8, keypoints (N, 135, 3) px -> (N, D) float32 descriptors; NaN row = none."""

    def __call__(self, image: np.ndarray, keypoints: np.ndarray) -> np.ndarray: ...


class PartColorHistogram:
    """Per-part HSV histograms (hue_bins x sat_bins each, L1-normalised, square-rooted), concatenated.

    A part whose end joints are below min_confidence, or whose region is under min_pixels pixels,
    has an all-zero histogram and is skipped when comparing. Crops are resized so the person box
    is at most max_height px tall (speed; colour statistics do not need more). Limb regions are
    rectangles along the bone, width_ratio x bone length wide (at least min_width px).
    """

    def __init__(
        self,
        hue_bins: int = 12,
        sat_bins: int = 4,
        min_confidence: float = 0.1,
        width_ratio: float = 0.35,
        min_width: float = 4.0,
        min_pixels: int = 12,
        max_height: int = 160,
    ):
        self.hue_bins = hue_bins
        self.sat_bins = sat_bins
        self.min_confidence = min_confidence
        self.width_ratio = width_ratio
        self.min_width = min_width
        self.min_pixels = min_pixels
        self.max_height = max_height

    @property
    def part_size(self) -> int:
        return self.hue_bins * self.sat_bins

    @property
    def size(self) -> int:
        return len(PART_NAMES) * self.part_size

    def part_polygons(self, keypoints: np.ndarray) -> list[np.ndarray | None]:
        """keypoints (135, 3) px -> per part a (4, 2) polygon in px, or None when its joints are missing."""
        kp = keypoints
        ok = kp[:, 2] > self.min_confidence
        polys: list[np.ndarray | None] = []
        polys.append(kp[list(TORSO), :2].copy() if ok[list(TORSO)].all() else None)
        for a, b in LIMB_SEGMENTS:
            if not (ok[a] and ok[b]):
                polys.append(None)
                continue
            pa, pb = kp[a, :2], kp[b, :2]
            axis = pb - pa
            length = float(np.hypot(*axis))
            if length < 1e-6:
                polys.append(None)
                continue
            normal = np.array([-axis[1], axis[0]]) / length * max(self.width_ratio * length, self.min_width) / 2
            polys.append(np.stack([pa + normal, pb + normal, pb - normal, pa - normal]))
        return polys

    def __call__(self, image: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
        kps = np.asarray(keypoints, dtype=np.float64)
        if kps.ndim == 2:
            kps = kps[None]
        out = np.zeros((len(kps), self.size), dtype=np.float32)
        H, W = image.shape[:2]
        for n, kp in enumerate(kps):
            polys = self.part_polygons(kp)
            valid = [p for p in polys if p is not None]
            if not valid:
                out[n] = np.nan
                continue
            pts = np.concatenate(valid)
            x0, y0 = np.floor(np.maximum(pts.min(0), 0)).astype(int)
            x1, y1 = np.ceil(np.minimum(pts.max(0), [W - 1, H - 1])).astype(int)
            if x1 <= x0 or y1 <= y0:
                out[n] = np.nan
                continue
            f = min(1.0, self.max_height / (y1 - y0 + 1))
            crop = image[y0 : y1 + 1, x0 : x1 + 1]
            if f < 1.0:
                crop = cv2.resize(crop, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
            hsv = cv2.cvtColor(crop, cv2.COLOR_BGR2HSV)
            mask = np.zeros(hsv.shape[:2], dtype=np.uint8)
            for p, poly in enumerate(polys):
                if poly is None:
                    continue
                mask[:] = 0
                cv2.fillConvexPoly(mask, np.round((poly - [x0, y0]) * f).astype(np.int32), 1)
                if int(mask.sum()) < self.min_pixels:
                    continue
                hist = cv2.calcHist([hsv], [0, 1], mask, [self.hue_bins, self.sat_bins], [0, 180, 0, 256]).ravel()
                out[n, p * self.part_size : (p + 1) * self.part_size] = np.sqrt(hist / hist.sum())
        return out


def part_distance(desc_a: np.ndarray, desc_b: np.ndarray, part_size: int) -> np.ndarray:
    """Descriptors (A, P*part_size), (B, P*part_size) of square-rooted histograms -> (A, B) distance in [0, 1].

    Mean over parts present in both of the Hellinger distance ||sqrt(h_a) - sqrt(h_b)|| / sqrt(2);
    NaN where no part is shared (or a descriptor is NaN). Descriptors of other extractors are
    compared with part_size = D (one "part").
    """
    A = desc_a.reshape(len(desc_a), -1, part_size).astype(np.float64)
    B = desc_b.reshape(len(desc_b), -1, part_size).astype(np.float64)
    has_a = np.nan_to_num(A).sum(-1) > 0
    has_b = np.nan_to_num(B).sum(-1) > 0
    d = np.linalg.norm(A[:, None] - B[None, :], axis=-1) / np.sqrt(2.0)  # (A, B, P)
    both = has_a[:, None] & has_b[None, :]
    with np.errstate(invalid="ignore"):
        return np.where(both.any(-1), np.where(both, np.nan_to_num(d), 0.0).sum(-1) / both.sum(-1), np.nan)


def cosine_distance(desc_a: np.ndarray, desc_b: np.ndarray) -> np.ndarray:
    """Embeddings (A, D), (B, D) -> (A, B) (1 - cosine similarity) / 2 in [0, 1]; NaN for NaN or zero rows."""
    a = desc_a.astype(np.float64)
    b = desc_b.astype(np.float64)
    na = np.linalg.norm(a, axis=1, keepdims=True)
    nb = np.linalg.norm(b, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = (a / na) @ (b / nb).T
    return np.where(np.isfinite(cos), (1.0 - cos) / 2.0, np.nan)


def appearance_similarity(distance: np.ndarray, midpoint: float, steepness: float) -> np.ndarray:
    """distance (...) -> (...) similarity in (0, 1): sigmoid((midpoint - distance) / steepness); NaN stays NaN."""
    with np.errstate(over="ignore"):
        return 1.0 / (1.0 + np.exp(-(midpoint - distance) / steepness))
