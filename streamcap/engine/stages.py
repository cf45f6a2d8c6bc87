"""The engine's stage interfaces: what flows between stages and what a fitter must provide.

A frame moves through  sync -> associate -> track -> fit -> publish.  The tracker (association +
tracking, `streamcap.tracking.Tracker`) turns a `MultiViewFrame` into tracked people; a `Fitter`
turns those into `PersonFit`s (one body per tracked person). Until a real fitter is configured,
`TriangulatedPassThrough` publishes the tracker's triangulated keypoints with status
TRIANGULATED, so every sink and client already works end to end.

Plugging a fitter in: implement `Fitter.fit(people, frame) -> list[PersonFit]` (keep per-track
warm-start state inside the fitter; it is called from one worker thread, frames in order),
optionally `set_rig(rig)` (called once with the session's rig), and expose
`streamcap.fitting.create_fitter(solver: str, body_model: str) -> Fitter`; `create_fitter` below
finds it. Set `PersonFit.rest_joints` when a track's shape changes to publish its skeleton.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Protocol, Sequence

import numpy as np

from streamcap.engine.metrics import FrameTiming
from streamcap.frames import MultiViewFrame
from streamcap.keypoints import wholebody135 as wb

if TYPE_CHECKING:  # engine.config imports streamcap.fitting, which imports this module
    from streamcap.engine.config import FitConfig
    from streamcap.tracking import TrackerConfig

log = logging.getLogger(__name__)


class FitStatus(str, enum.Enum):
    """How a body frame was obtained (the wire schema's FitQuality.status, by name)."""

    FITTED = "fitted"  # body-model parameters solved this frame
    PREDICTED = "predicted"  # too few observations this frame: the track's prediction
    ROLLED_BACK = "rolled_back"  # the solve diverged; the previous good fit was kept
    TRIANGULATED = "triangulated"  # keypoints triangulated by the tracker, no body-model fit
    # fitted, but a fitted body joint disagrees with a joint triangulated from >= 3 views by more
    # than the fitter's stated bound even after a re-initialisation; the fit is published, flagged
    INCONSISTENT = "inconsistent"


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
class FrameResult:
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


class Tracker(Protocol):
    """Association + tracking (`streamcap.tracking.Tracker` satisfies it). A tracker may also offer
    the two halves of `step`, `associate(frame) -> association` and `update(frame, association) ->
    people`; the pipeline then reports them as the "associate" and "track" stages."""

    def step(self, frame: MultiViewFrame) -> list[Any]: ...


class Fitter(Protocol):
    """Turns this frame's tracked people into bodies; called in frame order from one thread."""

    def fit(self, people: Sequence[Any], frame: MultiViewFrame) -> list[PersonFit]: ...


_SHINS = tuple((wb.index(f"{side}_knee"), wb.index(f"{side}_ankle")) for side in ("left", "right"))


def shin_lengths(keypoints3d: np.ndarray) -> list[float]:
    """(135, 4) wholebody135 keypoints -> the knee-to-ankle lengths (m) of the legs whose two
    keypoints have a position and confidence > 0."""
    out = []
    for knee, ankle in _SHINS:
        a, b = keypoints3d[knee], keypoints3d[ankle]
        if a[3] > 0 and b[3] > 0 and np.all(np.isfinite(a[:3])) and np.all(np.isfinite(b[:3])):
            out.append(float(np.linalg.norm(a[:3] - b[:3])))
    return out


def track_status_name(person: Any) -> str:
    """Lower-case lifecycle name of a tracked person ("confirmed", "tentative", "lost", ...)."""
    status = getattr(person, "status", "confirmed")
    return str(getattr(status, "name", status)).lower()


def is_published(person: Any) -> bool:
    """Only confirmed tracks become body frames: tentative ones may be false positives, lost ones
    have no observation this frame."""
    return track_status_name(person) == "confirmed"


class TriangulatedPassThrough:
    """The fit stage when no fitter is configured: confirmed tracks' triangulated keypoints."""

    def fit(self, people: Sequence[Any], frame: MultiViewFrame) -> list[PersonFit]:
        out = []
        for p in people:
            kp = np.asarray(p.keypoints3d, dtype=np.float64)
            out.append(
                PersonFit(
                    track_id=int(p.track_id),
                    keypoints3d=kp,
                    status=FitStatus.TRIANGULATED,
                    detections={str(k): int(v) for k, v in dict(getattr(p, "detections", {}) or {}).items()},
                    quality={"views_used": len(getattr(p, "detections", {}) or {})},
                    keypoint_evidence=getattr(p, "keypoint_evidence", None),
                )
            )
        return out


def create_fitter(config: FitConfig, rig=None, independent_frames: bool = False) -> tuple[Fitter, str]:
    """The fitter the pipeline's `[fit]` table (streamcap.engine.config.FitConfig) asks for, and a
    one-line description of it.

    `enabled=False` (CLI `--no-fit`) selects the pass-through explicitly. Otherwise the fitter
    comes from `streamcap.fitting.create_fitter(solver, body_model, config)` with the table's
    FitterConfig options and gets the session's rig through its `set_rig(rig)`.
    `independent_frames` (engine.independent_frames, CLI --independent-frames): every person is
    fitted from scratch in every frame. Imported here, not at module level, so a `--no-fit` session
    never builds the fitter.
    """
    if not config.enabled:
        return TriangulatedPassThrough(), "no fit (triangulated keypoints)"
    from streamcap.fitting import create_fitter as create_body_fitter

    options = replace(config, independent_frames=independent_frames)
    fitter = create_body_fitter(config.solver, config.body_model, config=options)
    if rig is not None:
        fitter.set_rig(rig)
    return fitter, f"{config.solver} solver, body model {config.body_model}" + (", independent frames" if independent_frames else "")


def create_tracker(rig, config: TrackerConfig | None = None, independent_frames: bool = False) -> Tracker:
    """`streamcap.tracking.Tracker(rig, config)` with the pipeline's `[tracking]` options;
    `independent_frames` (engine.independent_frames) is set in them."""
    from streamcap.tracking import Tracker as _Tracker, TrackerConfig as _TrackerConfig

    config = replace(config or _TrackerConfig(), independent_frames=independent_frames)
    return _Tracker(rig, config)
