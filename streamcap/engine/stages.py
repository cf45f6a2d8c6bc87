"""The engine's stage interfaces: what flows between stages and what a fitter must provide.

A frame moves through  sync -> associate -> track -> fit -> publish.  The tracker (association +
tracking, `streamcap.tracking.Tracker`) turns a `MultiViewFrame` into tracked people; a `Fitter`
turns those into `PersonFit`s (one body per tracked person). Until a real fitter is configured,
`TriangulatedPassThrough` publishes the tracker's triangulated keypoints with status
TRIANGULATED, so every sink and client already works end to end.

Plugging a fitter in: implement `Fitter.fit(people, frame, max_births=None) -> list[PersonFit]` (keep per-track
warm-start state inside the fitter; it is called from one worker thread, frames in order),
optionally `set_rig(rig)` (called once with the session's rig), and expose
`streamcap.engine.fit_stage.create_engine_fitter(solver: str, body_model: str) -> Fitter`;
`create_fitter` below calls it. Set `PersonFit.rest_joints` when a track's shape changes to publish its skeleton.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from typing import TYPE_CHECKING, Any, Protocol, Sequence

import numpy as np

from streamcap.frames import MultiViewFrame
from streamcap.keypoints import wholebody135 as wb
from streamcap.results import FitStatus, PersonFit

if TYPE_CHECKING:  # engine.config imports streamcap.fitting, which imports this module
    from streamcap.engine.config import FitConfig
    from streamcap.tracking import TrackerConfig

log = logging.getLogger(__name__)


class Tracker(Protocol):
    """Association + tracking (`streamcap.tracking.Tracker` satisfies it). A tracker may also offer
    the two halves of `step`, `associate(frame) -> association` and `update(frame, association) ->
    people`; the pipeline then reports them as the "associate" and "track" stages."""

    def step(self, frame: MultiViewFrame) -> list[Any]: ...


class Fitter(Protocol):
    """Turns this frame's tracked people into bodies; called in frame order from one thread.
    max_births: how many people new to the fitter it may fit this frame (None: all) — a live
    engine's budget (streamcap.engine.pipeline); the others go out triangulated (status
    TRIANGULATED) and are fitted in a later frame. A fitter without births ignores it."""

    def fit(self, people: Sequence[Any], frame: MultiViewFrame, max_births: int | None = None) -> list[PersonFit]: ...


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


class TriangulatedPassThrough:
    """The fit stage when no fitter is configured: confirmed tracks' triangulated keypoints (a
    person seen by one view: its placed keypoints, status SINGLE_VIEW); also who a fitter leaves
    unfitted (single-view people, births over the live budget). It has no births: max_births is ignored."""

    def fit(self, people: Sequence[Any], frame: MultiViewFrame, max_births: int | None = None) -> list[PersonFit]:
        out = []
        for p in people:
            kp = np.asarray(p.keypoints3d, dtype=np.float64)
            out.append(
                PersonFit(
                    track_id=int(p.track_id),
                    keypoints3d=kp,
                    status=FitStatus.SINGLE_VIEW if getattr(p, "single_view", False) else FitStatus.TRIANGULATED,
                    detections={str(k): int(v) for k, v in dict(getattr(p, "detections", {}) or {}).items()},
                    quality={"views_used": len(getattr(p, "detections", {}) or {})},
                    keypoint_evidence=getattr(p, "keypoint_evidence", None),
                )
            )
        return out


def create_fitter(config: FitConfig, rig=None, independent_frames: bool = False,
                  birth_stages_per_frame: int = 0) -> tuple[Fitter, str]:
    """The fitter the pipeline's `[fit]` table (streamcap.engine.config.FitConfig) asks for, and a
    one-line description of it.

    `enabled=False` (CLI `--no-fit`) selects the pass-through explicitly. Otherwise the fitter
    comes from `streamcap.engine.fit_stage.create_engine_fitter(solver, body_model, config)` with the table's
    FitterConfig options and its torch thread count (`threads`), and gets the session's rig through
    its `set_rig(rig)`.
    `independent_frames` (engine.independent_frames, CLI --independent-frames): every person is
    fitted from scratch in every frame. `birth_stages_per_frame` (engine.live_birth_stages_per_frame,
    a live session's only; 0: all): a birth's annealing stages per frame. Imported here, not at module level, so a `--no-fit` session
    never builds the fitter.
    """
    if not config.enabled:
        return TriangulatedPassThrough(), "no fit (triangulated keypoints)"
    from streamcap.engine.fit_stage import create_engine_fitter  # lazy: torch and the body model only when fitting

    options = replace(config, independent_frames=independent_frames, birth_stages_per_frame=birth_stages_per_frame)
    fitter = create_engine_fitter(config.solver, config.body_model, config=options, threads=config.threads)
    if rig is not None:
        fitter.set_rig(rig)
    return fitter, f"{config.solver} solver, body model {config.body_model}" + (", independent frames" if independent_frames else "")


def create_tracker(rig, config: TrackerConfig | None = None, independent_frames: bool = False) -> Tracker:
    """`streamcap.tracking.Tracker(rig, config)` with the pipeline's `[tracking]` options;
    `independent_frames` (engine.independent_frames) is set in them."""
    from streamcap.tracking import Tracker as _Tracker, TrackerConfig as _TrackerConfig  # lazy: numba kernels and filterpy only when tracking

    config = replace(config or _TrackerConfig(), independent_frames=independent_frames)
    return _Tracker(rig, config)
