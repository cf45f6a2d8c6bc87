"""Per-frame multi-person body fitting with per-track state (warm start, consensus shape, status).

`MultiPersonFitter(model, rig, config)` keeps, per track id, the last good fit, the root velocity
and the track's consensus shape. `fit_frame(observations, timestamp_ns)` solves every observed
person of the frame in one batch and returns a `PersonResult` per person:

- a new track (or one lost for longer than `config.reinit_after_s`) is initialised from its
  triangulated skeleton (Procrustes for the root, then LM on the 3D keypoints with free shape),
  then refined on the 2D detections through the paper's three annealing stages;
- a known track is warm-started from its last fit moved by the root velocity (streaming: and by
  `pose_velocity` of its per-joint pose rate) and refined by a few LM iterations (streaming) or by
  the three L-BFGS stages (paper);
- a person with too few observations (fewer than `min_views` views with `min_view_keypoints`
  confident body keypoints each) is PREDICTED, not fitted; a solve that diverges (non-finite,
  a body reprojection error over `rollback_px`, or a root jump over `rollback_jump_m`) is
  ROLLED_BACK to the prediction. No NaN or inf leaves the fitter.

The shape: betas are free for the first `shape_frames` fits of a track, each pulled towards the
consensus (the running mean of the track's fitted betas) by the temporal term mu |b - b_ref|
(Eq. 13; the paper uses the previous frame's betas: `config.solver == "paper"` does that); after
that the consensus is frozen and betas are held fixed (fewer unknowns per frame).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from streamcap.body.collision import Capsules, build_capsules
from streamcap.body.model import BodyModel
from streamcap.body.priors import load_pose_prior
from streamcap.body.rotations import axis_angle_to_quaternion
from streamcap.body.skeleton import NUM_JOINTS
from streamcap.cameras.camera import Rig
from streamcap.fitting.energy import PriorWeights, part_weights
from streamcap.fitting.energy_kernels import reprojection_error
from streamcap.fitting.initialise import pose_from_skeleton
from streamcap.fitting.kinematics import KeypointKinematics
from streamcap.fitting.kinematics_kernels import as_array
from streamcap.fitting.projection import RigTensors
from streamcap.fitting.solver import (FitParams, FitProblem, core_columns, damped_step, gauss_newton_system, solve_lbfgs,
                                      solve_lm, with_stage)
from streamcap.keypoints import wholebody135 as wb
from streamcap.keypoints import evidence as ev
from streamcap.results import FitStatus

# the SMPL-X joint whose frame carries each BODY_25 keypoint's landmark offset (head, spine3 for the
# neck, the limb joints, pelvis for the mid hip, feet for the toes, ankles for the heels)
_LANDMARK_JOINT = np.array([15, 9, 17, 19, 21, 16, 18, 20, 0, 2, 5, 8, 1, 4, 7, 15, 15, 15, 15, 10, 10, 7, 11, 11, 8])
_PREDICTED_CONFIDENCE = 0.5  # a keypoint carried by the track: its last measured confidence times this
_MAX_POSE_STEP = 0.5  # rad per frame and axis-angle component
_MAX_POSE_EXTRAPOLATION_S = 0.1


@dataclass
class FitterConfig:
    """Fitting options (weights are relative to the data term, <= 1 per keypoint and view).

    solver: "streaming" (LM, warm start) or "paper" (L-BFGS, three stages every frame).
    stages: (body, hands, face) gamma, prior scale, collision weight of the three annealing stages.
    """

    solver: Literal["streaming", "paper"] = "streaming"
    sigma: float | None = None  # Geman-McClure sigma, px; None: 100 (the paper's) for "paper", 30 for "streaming"
    stages: tuple = (((1.0, 0.0, 0.0), 10.0, 10.0), ((1.0, 0.1, 0.0), 3.0, 30.0), ((1.0, 2.0, 2.0), 1.0, 100.0))
    priors: PriorWeights = field(default_factory=lambda: PriorWeights().scaled(0.1))
    shape_mu: float = 50.0
    collision_weight: float = 100.0
    self_collision: bool = False
    smooth_pose: float = 1.0  # streaming only (the paper has no pose smoothness term)
    smooth_transl: float = 20.0
    # the smoothness weights hold for a person seen in up to this many views and grow in proportion
    # beyond: the data term sums over views, and the balance between the two should not depend on
    # how many cameras the studio has
    smooth_views: int = 6
    pose_velocity: float = 0.5  # streaming: fraction of the track's pose rate carried into the prediction
    iterations: int = 2  # streaming: LM iterations per frame
    stage_iterations: int = 6  # streaming: LM iterations per annealing stage at a track's birth
    init3d_iterations: int = 8
    lbfgs_iterations: int = 30  # paper: L-BFGS iterations per stage
    shape_frames: int = 30
    min_views: int = 2
    min_view_keypoints: int = 4
    min_confidence: float = 0.1
    rollback_px: float = 60.0
    rollback_jump_m: float = 0.5
    reinit_after_s: float = 1.0
    # a fitted body keypoint farther than disagreement_m from its triangulation by >= disagreement_views
    # views is refitted from the skeleton (warm tracks) and, if it still is, published INCONSISTENT
    disagreement_m: float = 0.12
    disagreement_views: int = 3
    # a warm start whose predicted body keypoints lie (median) farther than this from the frame's
    # skeleton is replaced by the skeleton's pose (fitted like a new track, keeping its shape)
    restart_distance_m: float = 0.06
    predicted_keypoint_s: float = 0.25  # a keypoint the track measured this recently is PREDICTED when unseen
    # per-track landmark offsets: where this person's detected BODY_25 keypoints sit relative to the
    # model's (detector and model define a shoulder or an ear differently; a person's clothes, hair),
    # learnt from joints triangulated by >= disagreement_views views, in the frame of the keypoint's
    # joint: mean over n frames x n / (n + landmark_prior_frames), at most landmark_max_m long
    landmark_offsets: bool = True
    landmark_prior_frames: float = 10.0
    landmark_max_m: float = 0.05
    # snapshot data: every person is fitted from scratch (the birth procedure) and forgotten after the frame
    independent_frames: bool = False
    # streaming: annealing stages a birth runs per frame (0 or >= len(stages): all, in the birth's
    # first frame). A live engine's frame budget (`[engine] live_birth_stages_per_frame`): with 1 the
    # first frame runs the 3D alignment, the next ones a stage each on their own detections,
    # warm-started from the previous one, the next the joint solve; the person is fitted from it.
    birth_stages_per_frame: int = 0


@dataclass
class PersonObservation:
    """One person's input for a frame: track_id; keypoints2d (V, 135, 3) per rig view (zeros where
    unseen); keypoints3d (135, 4) triangulated (NaN/conf 0 missing) or None; root_velocity (3,) m/s or None;
    keypoint_views (135,) the views supporting each triangulated keypoint (for the disagreement test) or None;
    keypoint_evidence (135,) the triangulation's evidence codes, published when nothing is fitted, or None."""

    track_id: int
    keypoints2d: np.ndarray
    keypoints3d: np.ndarray | None = None
    root_velocity: np.ndarray | None = None
    keypoint_views: np.ndarray | None = None
    keypoint_evidence: np.ndarray | None = None


@dataclass
class PersonResult:
    """One person's fit: status FITTED / INCONSISTENT (fitted, but a body keypoint stays farther than
    `disagreement_m` from a triangulation of >= `disagreement_views` views) / PREDICTED / ROLLED_BACK;
    params SMPL-X-named (D,) arrays (empty if never fitted); keypoints3d (135, 4) with the confidence
    its evidence gives (`streamcap.keypoints.evidence`: measured = mean detection confidence of its
    >= 2 views, predicted = the track's last one x 0.5, model = 0); keypoint_evidence (135,) uint8;
    joints3d (55, 3) or None; local_rotations (55, 4) xyzw or None (all finite); quality:
    reprojection_{body,hands,face}_px (NaN: part not observed or not fitted), views_used,
    iterations, converged (0/1), solve_ms (this person's share), disagreement_m (fitted only)."""

    track_id: int
    status: FitStatus
    params: dict[str, np.ndarray]
    keypoints3d: np.ndarray
    joints3d: np.ndarray | None
    local_rotations: np.ndarray | None
    quality: dict[str, float]
    keypoint_evidence: np.ndarray


@dataclass
class _Track:
    params: FitParams  # batch of 1
    consensus: np.ndarray
    shape_count: int
    capsules: Capsules
    time_s: float
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    pose_rate: np.ndarray | None = None  # (1, 55, 3) axis-angle change per second, smoothed
    # per keypoint: when it was last measured (s) and its confidence then
    measured_s: np.ndarray = field(default_factory=lambda: np.full(wb.NUM_KEYPOINTS, -np.inf))
    measured_conf: np.ndarray = field(default_factory=lambda: np.zeros(wb.NUM_KEYPOINTS))
    # landmark offsets (FitterConfig.landmark_offsets): sums and counts of the per-frame estimates
    offset_sum: np.ndarray = field(default_factory=lambda: np.zeros((25, 3)))
    offset_count: np.ndarray = field(default_factory=lambda: np.zeros(25))


@dataclass
class _Birth:
    """A birth split over frames (FitterConfig.birth_stages_per_frame): the params after the 3D
    alignment and its first stages_done annealing stages (batch of 1), the LM iterations they
    took, and when its person was last seen (s)."""

    params: FitParams
    stages_done: int
    time_s: float
    iterations: int = 0


@dataclass
class _Entry:
    """A person to solve this frame: observation, sanitised 2D (V, 135, 3), views used, its track
    (None: new), init: the skeleton's pose when it is fitted from scratch (a birth or a restart),
    None when it is warm-started from the track."""

    person: PersonObservation
    obs: np.ndarray
    views: int
    track: _Track | None
    init: FitParams | None
    prediction: FitParams | None = None  # the track's prediction for this frame, once made
    predicted_rotations: np.ndarray | None = None  # (55, 3, 3) world rotations of the prediction
    correction: np.ndarray | None = None  # (25, 3) world offsets of the landmarks from the model's keypoints
    # a split birth's last frame: init already went through the alignment and the stages, which took
    # this many LM iterations this frame (None: _solve runs the birth procedure on init)
    staged_iterations: int | None = None


@dataclass
class _Solved:
    """One person's solve: ok (finite, within the rollback bounds), params (batch of 1), quality,
    posed (keypoints (135, 3), joints (55, 3), local quaternions (55, 4)), capsules, iterations,
    converged, disagreement (m, see FitterConfig.disagreement_m); refitted: from the skeleton anew."""

    ok: bool
    params: FitParams
    quality: dict
    posed: tuple
    capsules: Capsules
    iterations: int
    converged: bool
    disagreement: float
    refitted: bool = False


class MultiPersonFitter:
    """See the module docstring. model: a BodyModel (any dtype; the fitter works in float64)."""

    def __init__(self, model: BodyModel, rig: Rig, config: FitterConfig | None = None):
        if (config or FitterConfig()).solver not in ("streaming", "paper"):
            raise ValueError(f"fitter solver: expected 'streaming' or 'paper', got {config.solver!r}")
        self.model = model
        self.config = config or FitterConfig()
        self.kin = KeypointKinematics(model, dtype=torch.float64)
        self.rig = rig
        self.rig_t = RigTensors.from_rig(rig)
        self._cameras = tuple(as_array(x) for x in (self.rig_t.R, self.rig_t.t, self.rig_t.K, self.rig_t.dist))
        self.pose_prior = load_pose_prior().to(torch.float64)
        self.tracks: dict[int, _Track] = {}
        self.births: dict[int, _Birth] = {}  # track id -> a birth still running its stages
        self.num_betas = self.kin.num_betas
        self.num_coeffs = self.kin.num_coeffs
        with torch.no_grad():
            zero = torch.zeros(1, NUM_JOINTS, 3, dtype=torch.float64)
            st = self.kin.forward(zero, torch.zeros(1, 3, dtype=torch.float64), torch.zeros(1, self.num_coeffs, dtype=torch.float64))
        self.rest_keypoints = st.keypoints[0].numpy()
        self._keypoint_valid = self.kin.keypoint_valid.numpy()
        self.rest_joints = st.joints[0].numpy()
        self.rest_pelvis = self.rest_joints[0]
        self._compile_kernels()

    def _compile_kernels(self) -> None:
        """One tiny Gauss-Newton system (two overlapping people at rest, so the collision kernels run
        too), its damped step and a reprojection error compile the fitter's numba kernels (seconds,
        once per machine: cached on disk after) or load them from the cache here, so that a live
        session's first frame is not late."""
        d = torch.float64
        rest = FitParams(torch.zeros(2, NUM_JOINTS, 3, dtype=d), torch.zeros(2, 3, dtype=d), torch.zeros(2, self.num_coeffs, dtype=d))
        caps = build_capsules(self.model.data)
        prob = self._problem(observed=torch.zeros(2, len(self.rig_t), wb.NUM_KEYPOINTS, 3, dtype=d),
                             keypoint_weight=part_weights(1.0, 1.0, 1.0), capsules=[caps, caps], collision_weight=1.0)
        with torch.inference_mode():
            _, A, g = gauss_newton_system(prob, rest)
            gauss_newton_system(prob, rest, energy_only=True)
            damped_step(A[0].numpy(), g[0].numpy(), 1e-3, core_columns(prob, 2, A.shape[1])[0], np.zeros(A.shape[1]))
            self._reprojection(self.rest_keypoints[None], np.zeros((1, len(self.rig_t), wb.NUM_KEYPOINTS, 3)))

    def reset(self) -> None:
        self.tracks = {}
        self.births = {}

    # ------------------------------------------------------------------ public
    def fit_frame(self, people: list[PersonObservation], timestamp_ns: int, max_births: int | None = None) -> list[PersonResult | None]:
        """One result per person, in order. max_births: how many births (people new to the fitter)
        may run this frame (None: all; a live engine's frame budget, a birth being ~40 ms of CPU),
        those split over frames (`birth_stages_per_frame`) and in progress first; the others are
        not fitted and get None (the engine passes their triangulation through), and are born in
        a later frame. A birth split over frames gets None until its last stage."""
        c = self.config
        t_s = timestamp_ns * 1e-9
        if c.independent_frames:
            self.tracks = {}
        for tid in [k for k, tr in self.tracks.items() if t_s - tr.time_s > 30.0]:
            del self.tracks[tid]  # long gone: forget its state
        for tid in [k for k, b in self.births.items() if t_s - b.time_s > c.reinit_after_s]:
            del self.births[tid]  # a birth whose person went away: starts afresh
        results: dict[int, PersonResult | None] = {}
        births, warm = [], []
        for p in people:
            obs = _sanitize(p.keypoints2d)
            views = self._views_used(obs)
            tr = self.tracks.get(p.track_id)
            if tr is not None and t_s - tr.time_s > c.reinit_after_s:
                tr = None
            if views < c.min_views:
                results[p.track_id] = self._predicted(p, tr, t_s, FitStatus.PREDICTED, views)
                continue
            if tr is None:
                births.append(_Entry(p, obs, views, None, None))  # its start: below, if the budget allows
            else:
                warm.append(_Entry(p, obs, views, tr, None))
        continuing = [e for e in births if e.person.track_id in self.births]
        for e in continuing:
            self.births[e.person.track_id].time_s = t_s  # seen: its birth goes on when the budget allows
        births = continuing + [e for e in births if e.person.track_id not in self.births]
        budget = len(births) if max_births is None or c.independent_frames else max_births
        started = []
        for e in births:
            tid = e.person.track_id
            if len(started) >= budget:  # not fitted this frame: no skeleton pose for it either (~2-3 ms each)
                results[tid] = None
                continue
            pending = self.births.get(tid)
            e.init = pending.params if pending is not None else self._init_from_3d(e.person.keypoints3d)
            if e.init is None:
                results[tid] = self._predicted(e.person, None, t_s, FitStatus.PREDICTED, e.views)
                continue
            started.append(e)
        births = started
        t0 = time.perf_counter()
        if births and self._splits_births():
            births = self._advance_births(births, t_s, results)
        if not births and not warm:
            return [results[p.track_id] for p in people]

        if warm and c.solver != "paper":
            self._prepare_warm_starts(warm, t_s)
        entries = births + warm
        solved = self._solve(entries, t_s)
        if c.solver != "paper":
            # a warm start that diverged or settled away from a joint triangulated from >= 3 views (a
            # fast move, a wrong local minimum, snapshot data fed as video) is fitted again from the skeleton
            again = [e for e, sv in zip(entries, solved)
                     if e.init is None and (not sv.ok or sv.disagreement > c.disagreement_m)]
            # a refit starts afresh: the detections as they came, not moved to the track's landmarks
            again = [_Entry(e.person, e.obs if e.correction is None else _sanitize(e.person.keypoints2d), e.views, e.track, init)
                     for e in again if (init := self._init_from_3d(e.person.keypoints3d)) is not None]
            if again:
                index = {id(e.person): i for i, e in enumerate(entries)}
                for e, sv in zip(again, self._solve(again, t_s)):
                    i = index[id(e.person)]
                    if sv.ok and (not solved[i].ok or sv.disagreement < solved[i].disagreement):
                        sv.refitted = True
                        solved[i] = sv
        share = (time.perf_counter() - t0) * 1000.0 / len(entries)

        for e, sv in zip(entries, solved):
            p = e.person
            if not sv.ok:
                res = self._predicted(p, e.track, t_s, FitStatus.ROLLED_BACK, e.views)
                res.quality["solve_ms"] = share
                results[p.track_id] = res
                continue
            evidence, confidence = _fit_evidence(e.obs, self._keypoint_valid, c.min_confidence)
            if e.track is not None:  # what the track measured lately and this frame misses is carried by it
                recent = (evidence == ev.MODEL) & (t_s - e.track.measured_s <= c.predicted_keypoint_s + 1e-9)
                evidence[recent] = ev.PREDICTED
                confidence[recent] = e.track.measured_conf[recent] * _PREDICTED_CONFIDENCE
            restarted = sv.refitted or e.init is not None
            self._update_track(p.track_id, None if restarted else e.track, sv.params, t_s, sv.capsules, evidence, confidence)
            if not restarted and c.landmark_offsets:
                self._learn_landmarks(e.track, e, sv.posed[0])
            sv.quality.update(views_used=float(e.views), iterations=float(sv.iterations), converged=float(sv.converged),
                              solve_ms=share, disagreement_m=sv.disagreement)
            status = FitStatus.INCONSISTENT if sv.disagreement > c.disagreement_m else FitStatus.FITTED
            results[p.track_id] = self._result(p.track_id, status, sv.params, sv.quality, sv.posed, evidence, confidence)
        return [results[p.track_id] for p in people]

    def _splits_births(self) -> bool:
        c = self.config
        return (c.solver == "streaming" and not c.independent_frames
                and 0 < c.birth_stages_per_frame < len(c.stages))

    def _advance_births(self, births: list[_Entry], t_s: float, results: dict) -> list[_Entry]:
        """Run this frame's share of each birth and return the births whose stages are done (init:
        their result, staged_iterations set), to be solved with the others this frame; the rest
        get None in results and wait in self.births. The shares, a frame each: the 3D alignment;
        `birth_stages_per_frame` annealing stages on that frame's detections, warm-started from
        the last share, until all are done; then the joint solve with the others (each share is
        about a third of a one-frame birth, so no frame carries much more than a warm fit)."""
        c = self.config
        k = c.birth_stages_per_frame
        new = [e for e in births if e.person.track_id not in self.births]
        if new:
            aligned = self._align(new)
            for i, e in enumerate(new):
                self.births[e.person.track_id] = _Birth(aligned.index(slice(i, i + 1)), 0, t_s)
                results[e.person.track_id] = None
        going = [e for e in births if e.person.track_id in self.births and e not in new]
        finished = []
        for e in going:
            b = self.births[e.person.track_id]
            if b.stages_done >= len(c.stages):
                del self.births[e.person.track_id]
                e.init, e.staged_iterations = b.params, b.iterations
                finished.append(e)
        for d in sorted({self.births[e.person.track_id].stages_done for e in going if e not in finished}):
            group = [e for e in going if e not in finished and self.births[e.person.track_id].stages_done == d]
            obs = torch.as_tensor(np.stack([e.obs for e in group]))
            params, n_it = self._stages(obs, _cat([self.births[e.person.track_id].params for e in group]), betas_ref=None,
                                        capsules=None, stages=c.stages[d:d + k])
            finite = torch.isfinite(params.vector()).all(1).tolist()
            for i, e in enumerate(group):
                tid = e.person.track_id
                results[tid] = None
                if not finite[i]:  # diverged: the next frame starts this birth afresh
                    del self.births[tid]
                else:
                    b = self.births[tid]
                    b.params, b.stages_done, b.iterations = params.index(slice(i, i + 1)), min(d + k, len(c.stages)), b.iterations + n_it
                    b.time_s = t_s
        return finished

    def _prepare_warm_starts(self, warm: list[_Entry], t_s: float) -> None:
        """Predict each warm entry (one forward pass for all). One whose prediction is far from this
        frame's skeleton (median distance over its body keypoints triangulated from >= 2 views beyond
        `restart_distance_m`: a motion no warm start follows, or frames that are not a video) gets
        the skeleton's pose as start instead; the others get their detections moved to the track's
        landmark offsets (`_shift_to_landmarks`)."""
        c = self.config
        for e in warm:
            e.prediction = self._predict(e.track, e.person.root_velocity, t_s)
        pred = _cat([e.prediction for e in warm])
        with torch.inference_mode():
            st = self.kin.forward(pred.pose, pred.transl, pred.coeffs)
        kp, rot = as_array(st.keypoints), as_array(st.rot_world)
        for e, k, r in zip(warm, kp, rot):
            e.predicted_rotations = r
            tri = e.person.keypoints3d
            if tri is not None:
                ok = (tri[:25, 3] > 0) & np.isfinite(tri[:25, :3]).all(1)
                if ok.sum() >= 4 and np.median(np.linalg.norm(k[:25][ok] - tri[:25][ok, :3], axis=1)) > c.restart_distance_m:
                    e.init = self._init_from_3d(tri)
            if e.init is None and c.landmark_offsets and e.track.offset_count.any():
                self._shift_to_landmarks(e, k)

    def _shift_to_landmarks(self, e: _Entry, predicted_keypoints: np.ndarray) -> None:
        """Move e's BODY_25 detections by what the track's landmark offsets change in their projection
        at the predicted pose (first order in the pose change of one frame), so that the solve fits
        the model's keypoints to detections of the model's definition; e.correction (25, 3) is what
        the published keypoints add back."""
        e.correction = np.einsum("kij,kj->ki", e.predicted_rotations[_LANDMARK_JOINT], self._offsets(e.track))
        uv = self.rig.project(np.concatenate([predicted_keypoints[:25], predicted_keypoints[:25] + e.correction]))
        seen = e.obs[:, :25, 2] > 0
        e.obs[:, :25, :2] -= np.where(seen[..., None], uv[:, 25:] - uv[:, :25], 0.0)

    def _offsets(self, tr: _Track) -> np.ndarray:
        """(25, 3) the track's landmark offsets in their joints' frames (shrunk, capped)."""
        c = self.config
        d = tr.offset_sum / (tr.offset_count + c.landmark_prior_frames)[:, None]
        n = np.linalg.norm(d, axis=1, keepdims=True)
        return d * np.minimum(1.0, c.landmark_max_m / np.maximum(n, 1e-12))

    def _learn_landmarks(self, tr: _Track, e: _Entry, keypoints: np.ndarray) -> None:
        """Add this frame's estimate of the offsets: the triangulated keypoint (>= disagreement_views
        views) minus the model's fitted one (keypoints (135, 3) published, correction removed), in the
        keypoint joint's frame."""
        p = e.person
        if p.keypoints3d is None or p.keypoint_views is None or e.predicted_rotations is None:
            return
        tri = p.keypoints3d[:25]
        strong = (np.asarray(p.keypoint_views[:25]) >= self.config.disagreement_views) & (tri[:, 3] > 0) & np.isfinite(tri[:, :3]).all(1)
        model = keypoints[:25] - (e.correction if e.correction is not None else 0.0)
        local = np.einsum("kji,kj->ki", e.predicted_rotations[_LANDMARK_JOINT], tri[:, :3] - model)
        tr.offset_sum[strong] += local[strong]
        tr.offset_count[strong] += 1

    def _solve(self, entries: list["_Entry"], t_s: float) -> list["_Solved"]:
        """One batch: births (entries without a track) through the 3D alignment and the annealing
        stages, then every entry's joint solve (collision between them) -> a _Solved per entry."""
        c = self.config
        births = [e for e in entries if e.init is not None and e.staged_iterations is None]
        start: dict[int, FitParams] = {id(e): e.init for e in entries if e.staged_iterations is not None}
        iters: dict[int, int] = {id(e): e.staged_iterations for e in entries if e.staged_iterations is not None}
        if births:
            bp = self._align(births)
            n_it = 0
            if c.solver != "paper":  # paper mode: its L-BFGS stages below do the 2D fit of every person
                obs_b = torch.as_tensor(np.stack([e.obs for e in births]))
                bp, n_it = self._stages(obs_b, bp, betas_ref=None, capsules=None)
            for i, e in enumerate(births):
                start[id(e)] = bp.index(slice(i, i + 1))
                iters[id(e)] = n_it
        predicted = {id(e): e.prediction if e.prediction is not None else self._predict(e.track, e.person.root_velocity, t_s)
                     for e in entries if e.init is None}
        start.update(predicted)
        x0 = _cat([start[id(e)] for e in entries])
        obs_all = torch.as_tensor(np.stack([e.obs for e in entries]))
        capsules = [e.track.capsules if e.init is None else
                    build_capsules(self.model.data, start[id(e)].coeffs[0, :self.num_betas].numpy()) for e in entries]
        refs, free, mu = [], [], []
        for e in entries:
            tr = e.track if e.init is None else None
            # paper mode: a new track has no previous frame, so no temporal shape term
            mu.append(0.0 if tr is None and c.solver == "paper" else c.shape_mu)
            if tr is None:
                refs.append(start[id(e)].coeffs[0, :self.num_betas])
                free.append(True)
            elif c.solver == "paper":
                refs.append(tr.params.coeffs[0, :self.num_betas])
                free.append(True)
            else:
                refs.append(torch.as_tensor(tr.consensus))
                free.append(tr.shape_count < c.shape_frames)
        betas_ref = torch.stack(refs)
        shape_free = torch.tensor(free)
        if c.solver == "paper":
            out, n_it = self._stages(obs_all, x0, betas_ref, capsules, paper=True, shape_mu=torch.tensor(mu))
            conv = [True] * len(entries)
            it_all = [n_it] * len(entries)
            with torch.no_grad():
                st = self.kin.forward(out.pose, out.transl, out.coeffs)
            posed = (st.keypoints, st.joints, st.rot_local)
        else:
            gam, _, _ = c.stages[-1]
            pose_ref = x0.pose.clone() if (c.smooth_pose or c.smooth_transl) else None
            prob = self._problem(observed=obs_all, keypoint_weight=part_weights(*gam), betas_ref=betas_ref,
                                 capsules=capsules, collision_weight=c.collision_weight, shape_free=shape_free,
                                 pose_ref=pose_ref, transl_ref=x0.transl.clone() if pose_ref is not None else None)
            view_scale = torch.tensor([max(1.0, e.views / c.smooth_views) for e in entries], dtype=torch.float64)
            prob.smooth_pose, prob.smooth_transl = c.smooth_pose * view_scale, c.smooth_transl * view_scale
            out, info = solve_lm(prob, x0, iterations=c.iterations)
            conv = info.converged.tolist()
            it_all = [iters.get(id(e), 0) + int(n) for e, n in zip(entries, info.iterations.tolist())]
            posed = info.posed

        keypoints, joints, _ = posed
        keypoints_np, joints_np = np.array(as_array(keypoints)), joints.numpy()
        quats = _local_quaternions(out.pose).numpy()
        finite_all = (torch.isfinite(out.vector()).all(1).numpy() & np.isfinite(keypoints_np).all((1, 2)))
        qualities = self._reprojection(keypoints_np, obs_all.numpy())  # model keypoints vs the shifted detections
        for b, e in enumerate(entries):
            if e.init is None and e.correction is not None:
                keypoints_np[b, :25] += e.correction  # the landmarks, where the detections put them
        solved = []
        for b, e in enumerate(entries):
            params_b = out.index(slice(b, b + 1))
            quality = qualities[b]
            pred = predicted.get(id(e))
            jump = 0.0 if pred is None else float((params_b.transl - pred.transl).norm())
            ok = bool(finite_all[b]) and quality["reprojection_body_px"] <= c.rollback_px and jump <= c.rollback_jump_m
            solved.append(_Solved(ok, params_b, quality, (keypoints_np[b], joints_np[b], quats[b]), capsules[b], it_all[b],
                                  bool(conv[b]), _disagreement(keypoints_np[b], e.person, c.disagreement_views) if ok else 0.0))
        return solved

    # ------------------------------------------------------------------ pieces
    def _align(self, births: list[_Entry]) -> FitParams:
        """The births' skeleton poses (init) fitted to their triangulated keypoints (LM, free shape)."""
        target = torch.as_tensor(np.stack([_sanitize3d(e.person.keypoints3d) for e in births]))
        prob3 = self._problem(target3d=target, keypoint_weight=part_weights(1.0, 1.0, 1.0))
        params, _ = solve_lm(prob3, _cat([e.init for e in births]), iterations=self.config.init3d_iterations, damping=1e-2)
        return params

    def _problem(self, observed=None, target3d=None, keypoint_weight=None, betas_ref=None, capsules=None,
                 collision_weight=0.0, shape_free=None, pose_ref=None, transl_ref=None, priors=None) -> FitProblem:
        c = self.config
        paper = c.solver == "paper"
        sigma = c.sigma if c.sigma is not None else (100.0 if paper else 30.0)
        return FitProblem(self.kin, self.rig_t, observed, keypoint_weight, priors or c.priors, self.pose_prior,
                          sigma=sigma, target3d=target3d, betas_ref=betas_ref, shape_mu=c.shape_mu,
                          pose_ref=pose_ref, transl_ref=transl_ref, smooth_pose=0.0 if paper else c.smooth_pose,
                          smooth_transl=0.0 if paper else c.smooth_transl, capsules=capsules, collision_weight=collision_weight,
                          self_collision=c.self_collision, shape_free=shape_free)

    def _stages(self, observed: torch.Tensor, params: FitParams, betas_ref, capsules, paper: bool = False,
                shape_mu=None, stages: tuple | None = None):
        """The annealing stages (part weights up, priors down, collision up; stages: a run of
        config.stages, default all three) -> (params, iterations)."""
        c = self.config
        base = self._problem(observed=observed, keypoint_weight=part_weights(1, 0, 0), betas_ref=betas_ref,
                             capsules=capsules)
        if shape_mu is not None:
            base.shape_mu = shape_mu
        total = 0
        for gam, prior_scale, coll in c.stages if stages is None else stages:
            prob = with_stage(base, part_weights(*gam), prior_scale, coll * c.collision_weight / c.stages[-1][2]
                              if capsules is not None else 0.0)
            if paper:
                params, info = solve_lbfgs(prob, params, max_iter=c.lbfgs_iterations)
            else:
                params, info = solve_lm(prob, params, iterations=c.stage_iterations, damping=1e-2)
            total += int(info.iterations.max())
        return params, total

    def _reprojection(self, keypoints: np.ndarray, obs: np.ndarray) -> list[dict[str, float]]:
        """keypoints (B, 135, 3) m, obs (B, V, 135, 3) -> per person the mean reprojection error px
        per part over the detections with confidence over min_confidence (NaN if none)."""
        B = keypoints.shape[0]
        total, count = np.zeros((B, len(_PARTS))), np.zeros((B, len(_PARTS)), dtype=np.int64)
        reprojection_error(keypoints, *self._cameras, obs, float(self.config.min_confidence), _KEYPOINT_PART, total, count)
        return [{f"reprojection_{name}_px": t / c if c else float("nan") for name, t, c in zip(_PARTS, tb, cb)}
                for tb, cb in zip(total.tolist(), count.tolist())]

    def _views_used(self, obs: np.ndarray) -> int:
        conf = obs[:, wb.BODY, 2] > self.config.min_confidence
        return int((conf.sum(1) >= self.config.min_view_keypoints).sum())

    def _init_from_3d(self, kp3d: np.ndarray | None) -> FitParams | None:
        """The pose of the triangulated skeleton in closed form (`pose_from_skeleton`: pelvis, spine
        twist, limbs by their planes, head, hands and feet when measured), mean shape; None when
        the skeleton has too little torso."""
        if kp3d is None:
            return None
        kp = _sanitize3d(kp3d)
        if int((kp[:25, 3] > 0).sum()) < 6:
            return None
        posed = pose_from_skeleton(self.rest_joints, self.rest_keypoints, kp)
        if posed is None:
            return None
        pose, pelvis = posed
        transl = pelvis - self.rest_pelvis  # the model rotates about its pelvis: X = R (x - j0) + j0 + transl
        d = torch.float64
        return FitParams(torch.as_tensor(pose[None], dtype=d), torch.as_tensor(transl[None], dtype=d),
                         torch.zeros(1, self.num_coeffs, dtype=d))

    def _predict(self, tr: _Track, root_velocity: np.ndarray | None, t_s: float) -> FitParams:
        dt = max(0.0, min(t_s - tr.time_s, self.config.reinit_after_s))
        v = tr.velocity if root_velocity is None or not np.all(np.isfinite(root_velocity)) else np.asarray(root_velocity, dtype=np.float64)
        # in numpy on the track's tensors' memory (a handful of small torch ops cost several times more)
        transl = tr.params.transl.numpy() + v * dt
        pose = tr.params.pose.numpy()
        coeffs = tr.params.coeffs.numpy().copy()
        streaming = self.config.solver != "paper"  # the paper's frame t starts from frame t-1 as it is
        if streaming and tr.pose_rate is not None and self.config.pose_velocity > 0:
            # a short extrapolation only: a track predicted for long keeps its last pose
            pose = pose + (self.config.pose_velocity * min(dt, _MAX_POSE_EXTRAPOLATION_S)) * tr.pose_rate
        else:
            pose = pose.copy()
        if streaming and tr.shape_count >= self.config.shape_frames:
            coeffs[0, :self.num_betas] = tr.consensus
        return FitParams(torch.from_numpy(pose), torch.from_numpy(transl), torch.from_numpy(coeffs))

    def _update_track(self, track_id: int, tr: _Track | None, params: FitParams, t_s: float, capsules: Capsules,
                      evidence: np.ndarray, confidence: np.ndarray) -> None:
        """Store a good fit: a new track (tr None; also a track fitted from its skeleton anew, whose
        motion state and shape restart: its warm start failed, so what it had learnt is suspect) or
        the track's update (velocity, pose rate, consensus shape)."""
        betas = params.coeffs[0, :self.num_betas].numpy().copy()
        old = self.tracks.get(track_id)
        if tr is None:
            tr = self.tracks[track_id] = _Track(params.clone(), betas, 1, capsules, t_s)
            if old is not None:
                tr.measured_s, tr.measured_conf = old.measured_s, old.measured_conf
        else:
            dt = t_s - tr.time_s
            if dt > 0:
                v = (params.transl[0].numpy() - tr.params.transl[0].numpy()) / dt
                tr.velocity = 0.5 * tr.velocity + 0.5 * v
                # per-joint pose rate; a jump over _MAX_POSE_STEP (an axis-angle wrap near pi, a
                # re-fit) carries no rate
                step = params.pose.numpy() - tr.params.pose.numpy()
                step[~(np.abs(step) < _MAX_POSE_STEP)] = 0.0
                rate = step / dt
                tr.pose_rate = rate if tr.pose_rate is None else 0.5 * tr.pose_rate + 0.5 * rate
            if tr.shape_count < self.config.shape_frames:
                tr.shape_count += 1
                tr.consensus = tr.consensus + (betas - tr.consensus) / tr.shape_count
                if tr.shape_count == self.config.shape_frames:  # the shape is final: proxies to match it
                    tr.capsules = build_capsules(self.model.data, tr.consensus)
            tr.params = params.clone()
            tr.time_s = t_s
        measured = evidence == ev.MEASURED
        tr.measured_s[measured] = t_s
        tr.measured_conf[measured] = confidence[measured]

    def _predicted(self, p: PersonObservation, tr: _Track | None, t_s: float, status: FitStatus, views: int) -> PersonResult:
        """A person not fitted this frame: the track's prediction (its keypoints PREDICTED where the
        track measured them, else MODEL), or without a track the triangulation as it came."""
        quality = {"views_used": float(views), "iterations": 0.0, "converged": 0.0, "solve_ms": 0.0,
                   "reprojection_body_px": float("nan"), "reprojection_hands_px": float("nan"),
                   "reprojection_face_px": float("nan")}
        if tr is None:
            kp = np.zeros((wb.NUM_KEYPOINTS, 4))
            evidence = np.zeros(wb.NUM_KEYPOINTS, dtype=np.uint8)
            if p.keypoints3d is not None:
                kp = _sanitize3d(p.keypoints3d)
                evidence = (np.asarray(p.keypoint_evidence, dtype=np.uint8).copy() if p.keypoint_evidence is not None
                            else np.where(kp[:, 3] > 0, ev.MEASURED, ev.MISSING).astype(np.uint8))
                kp[evidence == ev.MISSING, :3] = np.nan
            return PersonResult(p.track_id, status, {}, kp, None, None, quality, evidence)
        pred = self._predict(tr, p.root_velocity, t_s)
        known = np.isfinite(tr.measured_s) & self._keypoint_valid
        evidence = np.where(known, ev.PREDICTED, np.where(self._keypoint_valid, ev.MODEL, ev.MISSING)).astype(np.uint8)
        return self._result(p.track_id, status, pred, quality, None, evidence, np.where(known, tr.measured_conf * _PREDICTED_CONFIDENCE, 0.0))

    def _result(self, track_id: int, status: FitStatus, params: FitParams, quality: dict,
                posed: tuple[np.ndarray, np.ndarray, np.ndarray] | None, evidence: np.ndarray,
                confidence: np.ndarray) -> PersonResult:
        """posed: (keypoints (135, 3), joints (55, 3), local quaternions (55, 4)) at params when already
        computed, else None; evidence (135,) codes and confidence (135,) of the keypoints."""
        if posed is None:
            with torch.no_grad():
                st = self.kin.forward(params.pose, params.transl, params.coeffs)
                posed = (st.keypoints[0].numpy(), st.joints[0].numpy(), _local_quaternions(params.pose)[0].numpy())
        kp = np.concatenate([posed[0], confidence[:, None]], 1)
        kp[evidence == ev.MISSING, :3] = np.nan
        kp[evidence == ev.MISSING, 3] = 0.0
        # views into private float64 copies (disjoint slices: one array per name)
        pose = np.array(params.pose[0].numpy(), dtype=np.float64)
        coeffs = np.array(params.coeffs[0].numpy(), dtype=np.float64)
        S = self.num_betas
        named = {"global_orient": pose[0], "body_pose": pose[1:22].reshape(-1), "jaw_pose": pose[22], "leye_pose": pose[23],
                 "reye_pose": pose[24], "left_hand_pose": pose[25:40].reshape(-1), "right_hand_pose": pose[40:55].reshape(-1),
                 "betas": coeffs[:S], "expression": coeffs[S:], "transl": np.array(params.transl[0].numpy(), dtype=np.float64)}
        # reprojection of a part nobody observed is NaN (the wire schema's convention); all else finite
        quality = {k: float(v) if np.isfinite(v) or k.startswith("reprojection") else 0.0 for k, v in quality.items()}
        return PersonResult(track_id, status, named, kp, np.array(posed[1]), np.array(posed[2]), quality, evidence)


def _fit_evidence(obs: np.ndarray, keypoint_valid: np.ndarray, min_confidence: float) -> tuple[np.ndarray, np.ndarray]:
    """obs (V, 135, 3) the detections a fit used -> (evidence (135,) uint8, confidence (135,)): MEASURED
    with the mean confidence of its views where >= 2 views detected the keypoint, MODEL (confidence
    0) where the model has the keypoint but fewer views saw it, MISSING where the model has none."""
    seen = obs[..., 2] > min_confidence
    n = seen.sum(0)
    measured = (n >= 2) & keypoint_valid
    confidence = np.where(measured, np.where(seen, obs[..., 2], 0.0).sum(0) / np.maximum(n, 1), 0.0)
    evidence = np.where(measured, ev.MEASURED, np.where(keypoint_valid, ev.MODEL, ev.MISSING)).astype(np.uint8)
    return evidence, confidence


def _disagreement(keypoints: np.ndarray, person: PersonObservation, min_views: int) -> float:
    """keypoints (135, 3) fitted -> the largest distance (m) of a BODY_25 keypoint from its triangulation
    where >= min_views views support that; 0 when none does (or nothing says how many views)."""
    if person.keypoints3d is None or person.keypoint_views is None:
        return 0.0
    tri = person.keypoints3d[:25]
    strong = (np.asarray(person.keypoint_views[:25]) >= min_views) & (tri[:, 3] > 0) & np.isfinite(tri[:, :3]).all(1)
    if not strong.any():
        return 0.0
    return float(np.linalg.norm(keypoints[:25][strong] - tri[strong, :3], axis=1).max())


def _local_quaternions(pose: torch.Tensor) -> torch.Tensor:
    """(B, 55, 3) axis-angle -> (B, 55, 4) unit quaternions xyzw with w >= 0 (as matrix_to_quaternion of
    the local rotations, from the pose directly: a few ops instead of ~40)."""
    q = axis_angle_to_quaternion(pose)
    return torch.where(q[..., 3:] < 0, -q, q)


def _sanitize(kp2d: np.ndarray) -> np.ndarray:
    """(V, 135, 3) with NaN/inf or non-positive confidence -> zeros there (missing)."""
    kp = np.array(kp2d, dtype=np.float64)
    bad = ~(kp[..., 2] > 0)
    if not np.isfinite(kp).all():  # the per-point test only when needed (half the time per frame)
        bad |= ~np.isfinite(kp).all(-1)
    kp[bad] = 0.0
    return kp


def _sanitize3d(kp3d: np.ndarray) -> np.ndarray:
    kp = np.array(kp3d, dtype=np.float64)
    bad = ~np.isfinite(kp).all(-1) | ~(kp[..., 3] > 0)
    kp[bad] = 0.0
    return kp


def _cat(params: list[FitParams]) -> FitParams:
    return FitParams(torch.cat([p.pose for p in params]), torch.cat([p.transl for p in params]),
                     torch.cat([p.coeffs for p in params]))


_PARTS = ("body", "hands", "face")
_KEYPOINT_PART = np.full(wb.NUM_KEYPOINTS, -1, dtype=np.int64)  # index into _PARTS per keypoint
for _i, _part in enumerate((wb.BODY, slice(wb.LEFT_HAND.start, wb.RIGHT_HAND.stop), wb.FACE)):
    _KEYPOINT_PART[_part] = _i
