"""The value types the engine's stages hand each other and its sinks receive: `SourceItem` (source
-> pipeline), `FrameTiming` (per frame), `PersonFit` (fit stage -> publish stage), `ProcessedFrame`
(publish stage -> sinks); and the status vocabulary: a track's lifecycle (TENTATIVE, CONFIRMED, LOST) and a body's `FitStatus`.

They live here, beside `streamcap.frames`, so sources and sinks (streamcap.io), the fit stage and
the engine import them without importing each other.
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from streamcap.frames import MultiViewFrame


def now_ns() -> int:
    """Monotonic clock in int64 nanoseconds, the engine's one clock for latencies."""
    return time.monotonic_ns()


@dataclass
class FrameTiming:
    """received_ns: monotonic time the frame's last input arrived (live) or was read (offline).

    stage_ms: stage name -> compute time; queue_ms: stage name -> time spent waiting in the
    stage's input queue; queue_depth: stage name -> items waiting in that queue when this frame
    was put there; stage_busy: stage name -> whether the stage was still working on an earlier
    frame then; published_ns: monotonic time the publish stage finished (0 until then).
    """

    received_ns: int
    stage_ms: dict[str, float] = field(default_factory=dict)
    queue_ms: dict[str, float] = field(default_factory=dict)
    queue_depth: dict[str, int] = field(default_factory=dict)
    stage_busy: dict[str, bool] = field(default_factory=dict)
    published_ns: int = 0

    @property
    def end_to_end_ms(self) -> float:
        """Last input received -> body frames published, in milliseconds (NaN until published)."""
        if not self.published_ns:
            return float("nan")
        return (self.published_ns - self.received_ns) / 1e6


@dataclass
class SourceItem:
    """A frame from a source plus when it was complete (monotonic ns) and how long reading or
    synchronising it took (the "sync" stage)."""

    frame: MultiViewFrame
    received_ns: int
    sync_ms: float = 0.0


# A track's lifecycle (streamcap.tracking.Tracker): only CONFIRMED tracks are published as bodies.
TENTATIVE, CONFIRMED, LOST = "tentative", "confirmed", "lost"


class FitStatus(str, enum.Enum):
    """How a body frame was obtained (the wire schema's FitQuality.status, by name)."""

    FITTED = "fitted"  # body-model parameters solved this frame
    PREDICTED = "predicted"  # too few observations this frame: the track's prediction
    ROLLED_BACK = "rolled_back"  # the solve diverged; the previous good fit was kept
    TRIANGULATED = "triangulated"  # keypoints triangulated by the tracker, no body-model fit
    # fitted, but a fitted body joint disagrees with a joint triangulated from >= 3 views by more
    # than the fitter's stated bound even after a re-initialisation; the fit is published, flagged
    INCONSISTENT = "inconsistent"
    # seen by one view only (snapshot mode): keypoints placed on their rays at a depth taken from the
    # floor or the body's size (streamcap.tracking.single_view), no body-model fit
    SINGLE_VIEW = "single_view"


@dataclass
class PersonFit:
    """One tracked person's body in one frame.

    track_id: the tracker's id. keypoints3d: (135, 4) `(x, y, z, conf)` metres, wholebody135,
    conf 0 = missing. params: SMPL-X parameter name -> (D,) float array (axis-angle, metres), empty
    when not fitted. local_rotations: (55, 4) unit quaternions (x, y, z, w) per SMPL-X joint
    relative to its parent, or None. joints3d: (55, 3) posed joint positions or None.
    detections: camera name -> index into `frame.views[camera]` used for this person.
    quality: fields of the wire schema's FitQuality (reprojection_body_px, reprojection_hands_px,
    reprojection_face_px, views_used, iterations, converged); status is set from `status`.
    rest_joints: (55, 3) the track's rest joint positions (model frame) for its current betas —
    set it on the frames where the track's shape changed: the engine then publishes a new
    per-track SkeletonDefinition (revision + 1) and stamps later body frames with that revision.
    keypoint_evidence: (135,) uint8, per keypoint what it rests on (`streamcap.keypoints.evidence`:
    MISSING 0, MODEL 1, PREDICTED 2, MEASURED 3), or None when the producer does not say (older
    fitters, recordings); every sink carries it (BodyFrame.keypoint_evidence, JSON Lines "evidence",
    npz keypoint_evidence). With it, keypoints3d's confidence follows docs/CONVENTIONS.md
    ("Keypoint evidence and confidence"): MODEL keypoints have their xyz and confidence 0.
    """

    track_id: int
    keypoints3d: np.ndarray
    status: FitStatus
    params: dict[str, np.ndarray] = field(default_factory=dict)
    local_rotations: np.ndarray | None = None
    joints3d: np.ndarray | None = None
    detections: dict[str, int] = field(default_factory=dict)
    quality: dict[str, float] = field(default_factory=dict)
    rest_joints: np.ndarray | None = None
    keypoint_evidence: np.ndarray | None = None


@dataclass
class ProcessedFrame:
    """Everything the engine produced for one input frame; what the publish stage hands to sinks.

    tracked: the tracker's raw output for this frame (its own TrackedPerson objects, including
    tentative and lost tracks); people: the published bodies (confirmed tracks, fitted or passed
    through).
    """

    frame: MultiViewFrame
    timing: FrameTiming
    sequence: int = 0
    tracked: list[Any] = field(default_factory=list)
    people: list[PersonFit] = field(default_factory=list)


def track_status_name(person: Any) -> str:
    """Lower-case lifecycle name of a tracked person ("confirmed", "tentative", "lost", ...)."""
    status = getattr(person, "status", CONFIRMED)
    return str(getattr(status, "name", status)).lower()


def is_published(person: Any) -> bool:
    """Only confirmed tracks become body frames: tentative ones may be false positives, lost ones
    have no observation this frame."""
    return track_status_name(person) == CONFIRMED
