"""The engine's fit stage: `EngineFitter` adapts `MultiPersonFitter` to streamcap.engine's `Fitter`
protocol (tracked people + frame -> `PersonFit`s). The rig comes from the session (`set_rig`)."""

from __future__ import annotations

import threading
from typing import Any, Sequence

import numpy as np
import torch

from streamcap.body import load_model
from streamcap.cameras.camera import Rig
from streamcap.engine.stages import TriangulatedPassThrough
from streamcap.fitting.fitter import FitterConfig, MultiPersonFitter, PersonObservation
from streamcap.frames import MultiViewFrame
from streamcap.keypoints.wholebody135 import NUM_KEYPOINTS
from streamcap.results import PersonFit


# A change of betas below this moves no rest joint by more than ~0.1 mm (default model): no new skeleton for it.
SKELETON_BETAS_TOLERANCE = 1e-3


class EngineFitter:
    """fit(people: TrackedPerson-like (track_id, detections {camera: index}, keypoints3d (135, 4),
    root_velocity (3,), optionally keypoints2d (V, 135, 3) the 2D keypoints its triangulation used, in
    place of its detections'), frame) -> list[PersonFit]; one fitter state per session, frames in order.
    num_betas / num_expression: the coefficients it fits (the published params' sizes). threads:
    torch intra-op threads of the thread that fits (0: torch's default, one per core)."""

    num_betas = 10
    num_expression = 10

    def __init__(self, solver: str = "streaming", body_model: str = "default", rig: Rig | None = None,
                 config: FitterConfig | None = None, threads: int = 1):
        self.config = config or FitterConfig(solver=solver)
        self.threads = threads
        self._threads_set_in: int | None = None  # the thread whose torch thread count is set
        self.config.solver = solver
        self.body_model = body_model
        self._model = None
        self._fitter: MultiPersonFitter | None = None
        self.rig = rig
        self._published_betas: dict[int, np.ndarray] = {}  # track id -> betas of its last published skeleton

    @property
    def model(self):
        """The body model the fitter loaded (None before set_rig)."""
        return self._model

    def set_rig(self, rig: Rig) -> None:
        """The session's camera rig (must be called before the first frame). Builds the fitter now
        (model load, kernel compilation or cache load) so that the first frame is not late."""
        self.rig = rig
        self._fitter = None
        self._get()

    def _get(self) -> MultiPersonFitter:
        if self._fitter is None:
            if self.rig is None:
                raise RuntimeError("EngineFitter: no camera rig; the session must call set_rig(rig) before fitting")
            if self._model is None:
                self._model = load_model(self.body_model, num_betas=self.num_betas, num_expression=self.num_expression)
            self._fitter = MultiPersonFitter(self._model, self.rig, self.config)
        return self._fitter

    def fit(self, people: Sequence[Any], frame: MultiViewFrame, max_births: int | None = None) -> list:
        """max_births: people new to the fitter it may fit this frame (None: all; `Fitter`). Who is
        not fitted goes out through `TriangulatedPassThrough`: a person seen by one view
        (`TrackedPerson.single_view`: one view leaves the body's depth and size to each other) with
        its placed keypoints (SINGLE_VIEW), a birth over `max_births` or one still running its
        stages (`FitterConfig.birth_stages_per_frame`) with its triangulation (TRIANGULATED,
        fitted in a later frame)."""
        if self.threads and self._threads_set_in != threading.get_ident():
            # OpenMP's thread count is per calling thread: set where the fit runs (the pipeline's fit worker)
            torch.set_num_threads(self.threads)
            self._threads_set_in = threading.get_ident()
        multi = [p for p in people if not getattr(p, "single_view", False)]
        fitted = dict(zip(map(id, multi), self._fit_multi_view(multi, frame, max_births))) if multi else {}
        passed = [p for p in people if fitted.get(id(p)) is None]
        through = iter(TriangulatedPassThrough().fit(passed, frame) if passed else ())
        out = []
        for p in people:  # in the tracker's order, fitted or not
            r = fitted.get(id(p))
            out.append(r if r is not None else next(through))
        return out

    def _fit_multi_view(self, people: Sequence[Any], frame: MultiViewFrame, max_births: int | None) -> list:
        """One PersonFit per person, None for a birth over max_births or not done with its stages."""
        fitter = self._get()
        names = fitter.rig_t.names
        obs = []
        for p in people:
            given = getattr(p, "keypoints2d", None)
            if given is not None and np.shape(given) == (len(names), NUM_KEYPOINTS, 3):
                kp2 = np.array(given, dtype=np.float64)  # what the triangulation used (re-chosen candidate peaks included)
            else:
                kp2 = np.zeros((len(names), NUM_KEYPOINTS, 3))
                for cam, idx in dict(getattr(p, "detections", {}) or {}).items():
                    dets = frame.views.get(cam, [])
                    if cam in names and 0 <= int(idx) < len(dets):
                        kp2[names.index(cam)] = dets[int(idx)].keypoints
            inliers = getattr(p, "inlier_views", None)
            views = None
            if inliers is not None and np.shape(inliers) == kp2.shape[:2]:
                # the fit uses the evidence the triangulation kept: a view it rejected for a joint
                # (another person's limb, a left/right swap) is not the person's there
                triangulated = inliers.any(0)
                kp2[~inliers & triangulated[None]] = 0.0
                views = inliers.sum(0)
            kp3 = getattr(p, "keypoints3d", None)
            vel = getattr(p, "root_velocity", None)
            obs.append(PersonObservation(int(p.track_id), kp2, None if kp3 is None else np.asarray(kp3, dtype=np.float64),
                                         None if vel is None else np.asarray(vel, dtype=np.float64), views,
                                         getattr(p, "keypoint_evidence", None)))
        results = fitter.fit_frame(obs, frame.timestamp_ns, max_births)
        out = []
        for p, r in zip(people, results):
            if r is None:
                out.append(None)
                continue
            out.append(PersonFit(track_id=r.track_id, keypoints3d=r.keypoints3d, status=r.status,
                                 params=r.params, local_rotations=r.local_rotations, joints3d=r.joints3d,
                                 detections={str(k): int(v) for k, v in dict(getattr(p, "detections", {}) or {}).items()},
                                 quality=_wire_quality(r.quality), keypoint_evidence=r.keypoint_evidence,
                                 rest_joints=self._new_rest_joints(fitter, r.track_id, r.params)))
        return out

    def _new_rest_joints(self, fitter: MultiPersonFitter, track_id: int, params: dict) -> np.ndarray | None:
        """The track's rest joints (55, 3) for its betas when they moved since its last published
        skeleton (the engine then publishes a per-track SkeletonDefinition, so a client's rest offsets
        are the fitted body's), else None. Expression is left at zero: a skeleton is the body's shape."""
        betas = params.get("betas")
        if betas is None:
            return None
        last = self._published_betas.get(track_id)
        if last is not None and np.abs(last - betas).max() <= SKELETON_BETAS_TOLERANCE:
            return None
        self._published_betas[track_id] = np.array(betas, dtype=np.float64)
        coeffs = torch.zeros(1, fitter.num_coeffs, dtype=torch.float64)
        coeffs[0, :len(betas)] = torch.as_tensor(betas, dtype=torch.float64)
        with torch.no_grad():
            return fitter.kin.rest_joints(coeffs)[0].numpy()


def _wire_quality(q: dict) -> dict:
    """PersonResult.quality -> the wire schema's FitQuality fields and types."""
    return {"reprojection_body_px": q["reprojection_body_px"], "reprojection_hands_px": q["reprojection_hands_px"],
            "reprojection_face_px": q["reprojection_face_px"], "views_used": int(q["views_used"]),
            "iterations": int(q["iterations"]), "converged": bool(q["converged"])}


def create_engine_fitter(solver: str = "streaming", body_model: str = "default", config: FitterConfig | None = None,
                         threads: int = 1) -> EngineFitter:
    """What streamcap.engine.stages.create_fitter calls (imported there, when a fit is asked for): a fitter for `solver` ("streaming" | "paper")
    and `body_model` ("default" | SMPL-X path); `config`: FitterConfig options (its solver is set to
    `solver`), default FitterConfig(solver=solver); threads: torch intra-op threads of the fit (0: torch's
    default). The model loads when the session sets the rig."""
    if solver not in ("streaming", "paper"):
        raise ValueError(f"fit.solver: expected 'streaming' or 'paper', got {solver!r}")
    return EngineFitter(solver, body_model, config=config, threads=threads)
