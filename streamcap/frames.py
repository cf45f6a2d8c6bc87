"""In-memory value types that flow between pipeline stages.

Units and conventions are those of docs/CONVENTIONS.md: pixels for 2D keypoints, metres for 3D,
int64 nanoseconds for timestamps, keypoints in the canonical `wholebody135` layout.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from streamcap.keypoints.wholebody135 import NUM_KEYPOINTS


@dataclass(frozen=True)
class Detection2D:
    """One person detected in one view (no identity).

    keypoints: (135, 3) float64 `(x_px, y_px, confidence)` in `wholebody135` order, finite, confidence
    >= 0 (0 means missing: a missing point is (0, 0, 0), never NaN). bbox: optional (4,) `(x0, y0, x1, y1)` pixels. descriptor: optional appearance
    descriptor (D,) float32. source_index: the detection's position in its source (file order).
    """

    keypoints: np.ndarray
    bbox: np.ndarray | None = None
    descriptor: np.ndarray | None = None
    source_index: int = -1

    def __post_init__(self) -> None:
        kp = np.asarray(self.keypoints, dtype=np.float64)
        if kp.shape != (NUM_KEYPOINTS, 3):
            raise ValueError(f"Detection2D.keypoints: expected shape ({NUM_KEYPOINTS}, 3), got {kp.shape}")
        # checked here, once for every source: NaN/inf would poison association downstream
        if not np.isfinite(kp).all():
            raise ValueError("Detection2D.keypoints: expected finite values, found NaN/inf")
        if (kp[:, 2] < 0).any():
            raise ValueError(f"Detection2D.keypoints: expected confidences >= 0, got {kp[:, 2].min()}")
        object.__setattr__(self, "keypoints", kp)

    def bounding_box(self, min_confidence: float = 0.05) -> np.ndarray | None:
        """(4,) box around confident keypoints, or the stored bbox; None if nothing is confident."""
        if self.bbox is not None:
            return np.asarray(self.bbox, dtype=np.float64)
        ok = self.keypoints[:, 2] > min_confidence
        if not ok.any():
            return None
        xy = self.keypoints[ok, :2]
        return np.concatenate([xy.min(axis=0), xy.max(axis=0)])


@dataclass(frozen=True, eq=False)
class KeypointCandidates:
    """One view's candidate peaks from a bottom-up detector: every peak it found, not only those
    its per-view assembly gave a person (the tracker re-chooses among them across views).

    keypoint: (N,) int64 wholebody135 index of each peak, ascending. xy_score: (N, 3) float64
    `(x_px, y_px, score)`, finite, score >= 0. detection: (N,) int64 index into the view's Detection2D
    list of the person whose keypoint the peak is, -1 for a peak no person uses.
    """

    keypoint: np.ndarray
    xy_score: np.ndarray
    detection: np.ndarray

    def __post_init__(self) -> None:
        k = np.asarray(self.keypoint, dtype=np.int64).reshape(-1)
        xy = np.asarray(self.xy_score, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(self.detection, dtype=np.int64).reshape(-1)
        if not (len(k) == len(xy) == len(d)):
            raise ValueError(f"KeypointCandidates: keypoint, xy_score and detection must have one row per peak, got "
                             f"{len(k)}, {len(xy)}, {len(d)}")
        if len(k) and (k.min() < 0 or k.max() >= NUM_KEYPOINTS or np.any(np.diff(k) < 0)):
            raise ValueError(f"KeypointCandidates.keypoint: expected ascending indices in 0..{NUM_KEYPOINTS - 1}")
        if not np.isfinite(xy).all() or (xy[:, 2] < 0).any():
            raise ValueError("KeypointCandidates.xy_score: expected finite values and scores >= 0")
        object.__setattr__(self, "keypoint", k)
        object.__setattr__(self, "xy_score", xy)
        object.__setattr__(self, "detection", d)


@dataclass
class MultiViewFrame:
    """All 2D detections of one capture instant, keyed by camera name (rig order).

    images: optional per-camera BGR uint8 images (H, W, 3) for appearance descriptors.
    rejected: human-readable reasons for detections or views dropped while reading this frame.
    candidates: optional per-camera KeypointCandidates (bottom-up sources: 4D Association files);
    None when the source has only per-person detections.
    """

    index: int
    timestamp_ns: int
    views: dict[str, list[Detection2D]]
    images: dict[str, np.ndarray] | None = None
    rejected: list[str] = field(default_factory=list)
    candidates: dict[str, KeypointCandidates] | None = None

    @property
    def num_detections(self) -> int:
        return sum(len(d) for d in self.views.values())
