"""Online multi-person tracker: association, robust triangulation and per-person state per frame.

`Tracker(rig, config).step(frame) -> TrackedFrame`, or in two stages (the engine times them apart):
`association = tracker.associate(frame)` then `tracker.update(frame, association) -> TrackedFrame`. Lifecycle (thresholds in TrackerConfig, see
docs/TRACKING.md):

- tentative: born from a cross-view group of >= `min_views` views whose triangulated skeleton has
  >= `min_valid_joints` body joints and lies inside the capture volume (its root projects into at
  least min(`capture_volume_views`, V) images). Deleted at its first miss.
- confirmed: at birth when the group is seen in >= `confirm_views` views (a person is then output
  from its first frame), else after `confirm_hits` consecutive observed frames.
- lost: a confirmed track not observed this frame. For `coast_s` it keeps being predicted and
  offered to association; afterwards only re-identification (appearance, bone lengths, position
  reachable at `reid_max_speed`) against new groups can revive it, with its old id.
- deleted: lost for longer than `delete_lost_s`.

With `independent_frames` (snapshot data) nothing is kept between frames: every group is a new
person, confirmed at once, ids count from 0 in each frame, no joint is filled from a track; a
person only one camera sees is placed from that view (`single_view`, streamcap.tracking.single_view).

"Observed" means owning detections in >= `min_views` views that triangulate to >= `min_valid_joints`
body joints. A track owning a detection in one view only is not triangulated (that frame is a miss).

A frame with candidate peaks (bottom-up sources, `MultiViewFrame.candidates`) gets a second pass:
each triangulated person's body joints take, per view, the peak nearest their projection (a track's
joint missing this frame: its prediction's; `streamcap.tracking.candidates`), and are triangulated
again from those where that keeps the first triangulation's views (docs/TRACKING.md, step 5).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np
from scipy.optimize import linear_sum_assignment

from streamcap.association.affinity import _box_diagonal
from streamcap.association.appearance import DescriptorExtractor, PartColorHistogram
from streamcap.association.associator import Association, AssociationConfig, Associator, TrackPrediction
from streamcap.cameras.camera import Rig
from streamcap.cameras.triangulation import triangulate
from streamcap.frames import Detection2D, MultiViewFrame
from streamcap.keypoints.evidence import MEASURED, MISSING, PREDICTED, SINGLE_VIEW
from streamcap.keypoints.wholebody135 import NUM_KEYPOINTS
from streamcap.results import CONFIRMED, LOST, TENTATIVE
from streamcap.tracking.candidates import choose_peaks, stack_candidates
from streamcap.tracking.kalman import JointFilter, RootFilter
from streamcap.tracking.single_view import SingleViewConfig, explained_by, lift_single_view

# BODY_25 bones used as the person's shape signature: arms, legs, shoulder and hip width, trunk.
SHAPE_BONES = np.array([(2, 3), (3, 4), (5, 6), (6, 7), (9, 10), (10, 11), (12, 13), (13, 14), (2, 5), (9, 12), (1, 8)])
_ROOT_JOINTS = np.array([8, 9, 12, 1, 2, 5])  # mid hip, hips, neck, shoulders
_BONE_A, _BONE_B = SHAPE_BONES[:, 0].copy(), SHAPE_BONES[:, 1].copy()


@dataclass
class TrackerConfig:
    """Tracker thresholds. Times are seconds; distances metres; reprojection pixels.

    min_views: views needed to triangulate a person (and to start a new one).
    min_confidence: 2D keypoints at or below it are not triangulated (0.2 chosen on Shelf: +0.5 PCP over 0.1).
    outlier_px, outlier_ratio: a view whose joint reprojects further than max(outlier_px,
      outlier_ratio x the people's median box diagonal) is dropped for that joint (triangulate()),
      so the gate follows image resolution and distance (OpenPose joint noise scales with person size).
    two_view_outlier_px, two_view_outlier_ratio: the same gate for a joint left with two views (no
      view can be dropped from those; their epipolar mismatch is all there is to test).
    max_limb_asymmetry: a limb joint (elbow, wrist, knee, ankle) of two views whose bone differs from
      its mirror bone by more than this factor (either way) is dropped, when the mirror bone is as
      well supported (a joint taken from another person, a left/right mix-up).
    min_valid_joints: triangulated body joints for a frame to count as an observation.
    min_view_inlier_fraction: a view keeping fewer of its joints as inliers is removed from the person.
    capture_volume_views: a new person must project into this many images (capped at V).
    confirm_views: a new person seen in at least this many views is confirmed at birth.
    confirm_hits, coast_s, delete_lost_s: lifecycle (see module docstring).
    reid_base_distance, reid_max_speed: a lost track is re-identified only within
      base + speed * time lost (m) of its last root position.
    reid_max_bone_error: mean relative bone-length difference allowed for re-identification.
    reid_min_appearance: appearance similarity needed when both sides have descriptors.
    appearance_momentum, bone_momentum: exponential moving average factors of the person's models.
    fill_missing_s, fill_confidence: an observed person's joint that was triangulated within the last
      fill_missing_s keeps its Kalman prediction when it is missing this frame, with confidence
      scaled by fill_confidence (so consumers can tell; 0 disables).
    default_dt: frame interval used when timestamps do not advance.
    independent_frames: snapshot data (frames unrelated in time): no state across frames, every
      person is new in every frame and published at once, ids are per frame, nothing is filled.
    single_view: with independent_frames, people only one camera sees (streamcap.tracking.single_view).
    """

    association: AssociationConfig = field(default_factory=AssociationConfig)
    min_views: int = 2
    min_confidence: float = 0.2
    outlier_px: float = 15.0
    outlier_ratio: float = 0.06
    two_view_outlier_px: float = 8.0
    two_view_outlier_ratio: float = 0.02
    max_limb_asymmetry: float = 1.5
    min_valid_joints: int = 6
    min_view_inlier_fraction: float = 0.5
    capture_volume_views: int = 2
    confirm_views: int = 3
    confirm_hits: int = 2
    coast_s: float = 0.5
    delete_lost_s: float = 10.0
    reid_base_distance: float = 0.5
    reid_max_speed: float = 2.0
    reid_max_bone_error: float = 0.15
    reid_min_appearance: float = 0.5
    appearance_momentum: float = 0.9
    bone_momentum: float = 0.9
    fill_missing_s: float = 0.25
    fill_confidence: float = 0.5
    default_dt: float = 1.0 / 30.0
    independent_frames: bool = False
    single_view: SingleViewConfig = field(default_factory=SingleViewConfig)


@dataclass
class TrackedPerson:
    """One live track at one frame (a snapshot; arrays are copies).

    keypoints3d (135, 4) [x, y, z, conf] m this frame, NaN xyz / conf 0 where not triangulated (all
    of it when not observed); predicted_keypoints3d (135, 4) the prediction association used;
    detections {camera name: index into frame.views[camera]}; num_views: views triangulated from.
    Warm-start state: last_keypoints3d (135, 4) last observed skeleton; bone_lengths (len(SHAPE_BONES),)
    m, NaN unknown; appearance (D,) or None; root_position, root_velocity (3,) and root_covariance
    (6, 6) of the root Kalman filter; age_s since birth, lost_s since last observation.
    keypoint_evidence (135,) uint8 (`streamcap.keypoints.evidence`): MEASURED where triangulated this
    frame, PREDICTED where a missing joint was filled from the track, MISSING elsewhere.
    inlier_views (V, 135) bool, rig order: the views whose detection of the keypoint the
    triangulation kept (all False where it was not triangulated this frame).
    keypoints2d (V, 135, 3) px, rig order: the 2D keypoints the triangulation was given (its
    detections', with re-chosen candidate peaks where the frame has them; zeros elsewhere), None
    when not observed.
    """

    track_id: int
    status: str
    detections: dict[str, int]
    keypoints3d: np.ndarray
    predicted_keypoints3d: np.ndarray
    num_views: int
    last_keypoints3d: np.ndarray
    bone_lengths: np.ndarray
    appearance: np.ndarray | None
    root_position: np.ndarray
    root_velocity: np.ndarray
    root_covariance: np.ndarray
    age_s: float
    lost_s: float
    keypoint_evidence: np.ndarray | None = None
    inlier_views: np.ndarray | None = None
    single_view: bool = False  # seen by one view; keypoints placed by streamcap.tracking.single_view
    keypoints2d: np.ndarray | None = None

    @property
    def observed(self) -> bool:
        return self.status in (TENTATIVE, CONFIRMED)


@dataclass
class TrackedFrame:
    """Tracker output for one frame: every live track (iterating the result iterates them), and the
    detections nobody owns as (camera name, index into frame.views[camera])."""

    index: int
    timestamp_ns: int
    people: list[TrackedPerson]
    unassigned: list[tuple[str, int]]

    def __iter__(self):
        return iter(self.people)

    def __len__(self) -> int:
        return len(self.people)

    @property
    def observed(self) -> list[TrackedPerson]:
        """People triangulated this frame (tentative or confirmed)."""
        return [p for p in self.people if p.observed]

    @property
    def confirmed(self) -> list[TrackedPerson]:
        return [p for p in self.people if p.status == CONFIRMED]


def bone_lengths(points: np.ndarray) -> np.ndarray:
    """points (..., 135 or 25, 3) m, NaN missing -> (..., len(SHAPE_BONES)) lengths, NaN where an end is missing."""
    points = np.asarray(points, dtype=np.float64)
    flat = np.ascontiguousarray(points.reshape((-1,) + points.shape[-2:]))
    out = np.empty((flat.shape[0], len(SHAPE_BONES)))
    for b in range(flat.shape[0]):
        _bone_lengths(flat[b], out[b])
    return out.reshape(points.shape[:-2] + (len(SHAPE_BONES),))


@numba.njit(cache=True, nogil=True)
def _bone_lengths(points: np.ndarray, out: np.ndarray) -> None:
    """points (135 or 25, >= 3) m, NaN missing -> out (len(SHAPE_BONES),) lengths, NaN where an end is missing."""
    for b in range(_BONE_A.shape[0]):
        dx = points[_BONE_A[b], 0] - points[_BONE_B[b], 0]
        dy = points[_BONE_A[b], 1] - points[_BONE_B[b], 1]
        dz = points[_BONE_A[b], 2] - points[_BONE_B[b], 2]
        out[b] = np.sqrt(dx * dx + dy * dy + dz * dz)


@numba.njit(cache=True, nogil=True)
def _root_position(points: np.ndarray, out: np.ndarray) -> bool:
    """points (135 or 25, >= 3) m, NaN missing -> out (3,) the mean of the valid hip/torso joints, else of
    all valid body joints; returns False (out NaN) when no body joint is valid."""
    for pass_ in range(2):
        n = 0
        sx = sy = sz = 0.0
        for k in range(_ROOT_JOINTS.shape[0] if pass_ == 0 else 25):
            j = _ROOT_JOINTS[k] if pass_ == 0 else k
            if np.isfinite(points[j, 0]) and np.isfinite(points[j, 1]) and np.isfinite(points[j, 2]):
                n += 1
                sx += points[j, 0]
                sy += points[j, 1]
                sz += points[j, 2]
        if n > 0:
            out[0], out[1], out[2] = sx / n, sy / n, sz / n
            return True
    out[:] = np.nan
    return False


def root_position(points: np.ndarray) -> np.ndarray | None:
    """points (135, 3) m, NaN missing -> (3,) root: mean of the valid hip/torso joints, else of all valid
    body joints; None when no body joint is valid."""
    root = np.empty(3)
    return root if _root_position(np.ascontiguousarray(points, dtype=np.float64), root) else None


class _Track:
    """Mutable per-person state owned by the Tracker."""

    def __init__(self, track_id: int, keypoints3d: np.ndarray, appearance: np.ndarray | None, t: float):
        self.id = track_id
        self.status = TENTATIVE
        self.hits = 1
        self.born = t
        self.last_seen = t
        self.joints = JointFilter(NUM_KEYPOINTS)
        self.joints.update(keypoints3d[:, :3], keypoints3d[:, 3])
        self.root = RootFilter(root_position(keypoints3d[:, :3]))
        self.bones = bone_lengths(keypoints3d[:, :3])
        self.appearance = appearance
        self.last = keypoints3d.copy()
        self.predicted = keypoints3d.copy()
        self.joint_seen = np.where(keypoints3d[:, 3] > 0, t, -np.inf)
        self.last_root = root_position(keypoints3d[:, :3])
        self.measured = np.isfinite(keypoints3d[:, 0]) & (keypoints3d[:, 3] > 0)  # this frame, not filled
        self.inliers: np.ndarray | None = None  # (V, 135) views kept by this frame's triangulation
        self.keypoints2d: np.ndarray | None = None  # (V, 135, 3) what this frame's triangulation was given

    def update_appearance(self, appearance: np.ndarray | None, config: TrackerConfig) -> None:
        if appearance is not None:
            if self.appearance is None:
                self.appearance = appearance
            else:
                self.appearance = _blend_descriptors(self.appearance, appearance, config.appearance_momentum)


def _predict_tracks(tracks: list[_Track], dt: float) -> None:
    """Advance every track's filters by dt and set its predicted keypoints3d."""
    for tr in tracks:
        tr.joints.predict(dt)
        tr.root.predict(dt)
        _predicted_keypoints(tr.joints.position, tr.joints.valid, tr.last, tr.predicted)


@numba.njit(cache=True, nogil=True)
def _predicted_keypoints(position: np.ndarray, valid: np.ndarray, last: np.ndarray, out: np.ndarray) -> None:
    """Joint filter position (135, 3) m, valid (135,), last keypoints3d (135, 4) -> out (135, 4) the
    prediction: the filter's position, confidence the last one (at least 0.05) where valid, else 0."""
    for j in range(position.shape[0]):
        for k in range(3):
            out[j, k] = position[j, k]
        out[j, 3] = max(last[j, 3], 0.05) if valid[j] else 0.0


def _update_tracks(tracks: list[_Track], keypoints3d: list[np.ndarray], appearance: list[np.ndarray | None], t: float,
                   config: TrackerConfig) -> None:
    """Apply this frame's observations keypoints3d (135, 4) per track (each becomes the track's `last`):
    joint and root filters, bone-length and appearance models, the missing-joint fill, lifecycle counters."""
    root = np.empty(3)
    for tr, points, desc in zip(tracks, keypoints3d, appearance):
        tr.measured = np.isfinite(points[:, 0]) & (points[:, 3] > 0)  # before the fill below
        seen = tr.joints.update(points[:, :3], points[:, 3])
        if _absorb_observation(points, seen, tr.joints.valid, tr.predicted, tr.joint_seen, tr.bones, float(t), float(config.fill_missing_s),
                               float(config.fill_confidence), float(config.bone_momentum), root):
            tr.root.update(root)
            tr.last_root = root.copy()
        tr.update_appearance(desc, config)
        tr.last = points
        tr.last_seen = t
        tr.hits += 1
        if tr.status == LOST or tr.hits >= config.confirm_hits:
            tr.status = CONFIRMED


@numba.njit(cache=True, nogil=True)
def _absorb_observation(points, seen, joint_valid, predicted, joint_seen, bones, t, fill_s, fill_confidence, bone_momentum, root) -> bool:
    """One track's observation points (135, 4) [x, y, z, conf] m, seen (135,) joints observed, joint_valid
    (135,) joints its filter knows, predicted (135, 4) this frame's prediction, t s -> in place:
    bones (len(SHAPE_BONES),) m moving average (a side unknown keeps the other), joint_seen (135,) s
    last observation times, and points' missed joints seen within fill_s filled with the prediction
    at confidence x fill_confidence; root (3,) the observed root. Returns whether a root exists."""
    new = np.empty(bones.shape[0])
    _bone_lengths(points, new)
    for b in range(bones.shape[0]):
        if np.isfinite(bones[b]):
            if np.isfinite(new[b]):
                bones[b] = bone_momentum * bones[b] + (1 - bone_momentum) * new[b]
        else:
            bones[b] = new[b]
    has_root = _root_position(points, root)
    for j in range(points.shape[0]):
        if seen[j]:
            joint_seen[j] = t
        elif joint_valid[j] and t - joint_seen[j] <= fill_s + 1e-9:
            for k in range(3):
                points[j, k] = predicted[j, k]
            points[j, 3] = predicted[j, 3] * fill_confidence
    return has_root


@numba.njit(cache=True, nogil=True)
def _solvable_joints(kp: np.ndarray, min_confidence: float, min_views: int) -> np.ndarray:
    """kp (V, P, 135, 3) px (finite: Detection2D guarantees it; zeros where unseen) -> (C,) flat indices
    p * 135 + joint of the joints seen (conf > min_confidence) by >= min_views views: only those are
    worth solving (hands and face are often absent)."""
    V, P, J = kp.shape[0], kp.shape[1], kp.shape[2]
    cols = np.empty(P * J, dtype=np.int64)
    n = 0
    for p in range(P):
        for j in range(J):
            views = 0
            for v in range(V):
                views += kp[v, p, j, 2] > min_confidence
            if views >= min_views:
                cols[n] = p * J + j
                n += 1
    return cols[:n]


@numba.njit(cache=True, nogil=True)
def _median_body_scale(kp: np.ndarray, min_confidence: float) -> float:
    """kp (V, P, 135, 3) px -> median box diagonal (px, see detection_scale) of the body detections
    present (>= 2 body joints above min_confidence); 0 when none is."""
    V, P = kp.shape[0], kp.shape[1]
    scales = np.empty(V * P)
    n = 0
    for v in range(V):
        for p in range(P):
            seen = 0
            for j in range(25):
                seen += kp[v, p, j, 2] > min_confidence
            if seen >= 2:
                scales[n] = _box_diagonal(kp[v, p], 25, min_confidence)
                n += 1
    if n == 0:
        return 0.0
    scales = np.sort(scales[:n])
    mid = n // 2
    return scales[mid] if n % 2 else (scales[mid - 1] + scales[mid]) / 2


@numba.njit(cache=True, nogil=True)
def _people_from_points(kp, cols, points, confidence, inliers, reprojection, gate, two_view_gate, min_confidence, result,
                        fraction, n_valid, kept_views):
    """Split a batch triangulation back into people. kp (V, P, 135, 3) the people's 2D keypoints;
    cols (C,) flat index p * 135 + joint of each triangulated point; points (C, 3), confidence (C,),
    inliers (V, C), reprojection (C,) px its Triangulation -> result (P, 135, 4) [x, y, z, conf] (NaN
    xyz, 0 conf where not triangulated or reprojecting beyond gate px, two_view_gate px for a point of
    two views (no view can be dropped from those, so inconsistent joints are removed here)), fraction (P, V) of each view's seen
    body joints (2D conf > min_confidence, 3D kept) that are inliers (0 where it sees none), n_valid
    (P,) body joints kept, kept_views (P, V, 135) the inlier views of each kept point (False elsewhere)."""
    V, P, J = kp.shape[0], kp.shape[1], kp.shape[2]
    result[:, :, :3] = np.nan
    result[:, :, 3] = 0.0
    kept_views[:] = False
    inlier = np.zeros((V, P, J), dtype=np.bool_)
    for c in range(cols.shape[0]):
        p, j = cols[c] // J, cols[c] % J
        views = 0
        for v in range(V):
            inlier[v, p, j] = inliers[v, c]
            views += inliers[v, c]
        if reprojection[c] <= (two_view_gate if views == 2 else gate):  # False for NaN
            for k in range(3):
                result[p, j, k] = points[c, k]
            result[p, j, 3] = confidence[c]
            for v in range(V):
                kept_views[p, v, j] = inliers[v, c]
    for p in range(P):
        n_valid[p] = 0
        for v in range(V):
            fraction[p, v] = 0.0
        for v in range(V):
            seen = kept = 0
            for j in range(25):
                if np.isfinite(result[p, j, 0]) and kp[v, p, j, 2] > min_confidence:
                    seen += 1
                    kept += inlier[v, p, j]
            fraction[p, v] = kept / seen if seen > 0 else 0.0
        for j in range(25):
            n_valid[p] += np.isfinite(result[p, j, 0])


# (joint, its parent, the mirror joint, the mirror's parent) for the limb check, BODY_25
_LIMB_MIRRORS = np.array([(3, 2, 6, 5), (4, 3, 7, 6), (6, 5, 3, 2), (7, 6, 4, 3),
                          (10, 9, 13, 12), (11, 10, 14, 13), (13, 12, 10, 9), (14, 13, 11, 10)])
# each row's bone over the trunk (neck to mid hip) in adults: upper arm, forearm, thigh, shin
_LIMB_TO_TRUNK = np.array([0.54, 0.48, 0.54, 0.48, 0.77, 0.75, 0.77, 0.75])


@numba.njit(cache=True, nogil=True)
def _drop_implausible_limbs(result, kept_views, max_ratio, n_valid):
    """result (P, 135, 4), kept_views (P, V, 135): drop (NaN, conf 0, no views) each two-view limb
    joint whose bone to its parent is over max_ratio times longer or shorter than the mirror bone,
    where the mirror bone's ends have more views, or as many and the mirror bone is the closer of
    the two to its usual share of the trunk (without a trunk, both go); n_valid (P,) updated."""
    P, V = kept_views.shape[0], kept_views.shape[1]
    for p in range(P):
        views = np.zeros(25, dtype=np.int64)
        for j in range(25):
            for v in range(V):
                views[j] += kept_views[p, v, j]
        trunk = 0.0
        for k in range(3):
            trunk += (result[p, 1, k] - result[p, 8, k]) ** 2
        trunk = np.sqrt(trunk)  # NaN without neck or mid hip
        drop = np.zeros(25, dtype=np.bool_)
        for r in range(_LIMB_MIRRORS.shape[0]):
            j, a, m, b = _LIMB_MIRRORS[r, 0], _LIMB_MIRRORS[r, 1], _LIMB_MIRRORS[r, 2], _LIMB_MIRRORS[r, 3]
            if views[j] != 2 or views[a] == 0 or views[m] == 0 or views[b] == 0:
                continue
            own, mirror = min(views[j], views[a]), min(views[m], views[b])
            if mirror < own:
                continue
            d1 = d2 = 0.0
            for k in range(3):
                d1 += (result[p, j, k] - result[p, a, k]) ** 2
                d2 += (result[p, m, k] - result[p, b, k]) ** 2
            d1, d2 = np.sqrt(d1), np.sqrt(d2)
            if not (d2 > 0 and not (d1 <= max_ratio * d2 and d2 <= max_ratio * d1)):
                continue
            if mirror == own and trunk > 0:  # a tie: the bone farther from its usual proportion goes
                usual = _LIMB_TO_TRUNK[r] * trunk
                if abs(np.log(d1 / usual)) < abs(np.log(d2 / usual)):
                    continue
            drop[j] = True
        for j in range(25):
            if drop[j]:
                result[p, j, :3] = np.nan
                result[p, j, 3] = 0.0
                for v in range(V):
                    kept_views[p, v, j] = False
                n_valid[p] -= 1


def _blend_descriptors(model: np.ndarray, new: np.ndarray, momentum: float) -> np.ndarray:
    """EMA of descriptors where both are present; a side missing (NaN or zero) keeps the other."""
    m = np.nan_to_num(model)
    n = np.nan_to_num(new)
    return np.where((m != 0) & (n != 0), momentum * m + (1 - momentum) * n, np.where(m != 0, m, n)).astype(np.float32)


class Tracker:
    """Tracker(rig, config, extractor).step(frame) -> TrackedFrame (= update(frame, associate(frame)));
    see the module docstring."""

    def __init__(self, rig: Rig, config: TrackerConfig | None = None, extractor: DescriptorExtractor | None = PartColorHistogram()):
        self.rig = rig
        self.config = config or TrackerConfig()
        self.associator = Associator(rig, self.config.association, extractor)
        self._image_size = np.array([cam.size for cam in rig.cameras], dtype=np.float64)  # (V, 2) width, height
        self.tracks: list[_Track] = []
        self._next_id = 0
        self._time: float | None = None
        self._pending: tuple[int, Association, list[_Track]] | None = None  # associate() awaiting update()
        # the compiled kernels load (or compile, the first time on a machine: seconds) on first use: do
        # that here, so that a live session's first frame is not late
        self._warm_up()

    def _warm_up(self) -> None:
        """Run every kernel of a step once on a tiny input (one zero detection per view, one track)."""
        c = self.config
        zeros = np.zeros((NUM_KEYPOINTS, 3))
        frame = MultiViewFrame(index=-1, timestamp_ns=0, views={name: [Detection2D(zeros)] for name in self.rig.names})
        keypoints3d = np.zeros((NUM_KEYPOINTS, 4))
        keypoints3d[:, 3] = 1.0
        track = _Track(-1, keypoints3d, None, 0.0)
        _predict_tracks([track], c.default_dt)
        self.associator.associate(frame, [TrackPrediction(track.predicted)])
        self._triangulate(frame, [dict.fromkeys(range(len(self.rig)), 0)])
        choose_peaks(np.zeros((1, len(self.rig), 25, 2)), np.zeros(1, dtype=np.int64), np.zeros((1, 3)),
                     np.zeros((len(self.rig), 26), dtype=np.int64), 1.0, np.empty((1, len(self.rig), 25), dtype=np.int64))
        _update_tracks([track], [keypoints3d], [None], c.default_dt, c)

    def reset(self) -> None:
        self.tracks = []
        self._next_id = 0
        self._time = None
        self._pending = None

    def cancel(self) -> None:
        """Forget an association that will not reach `update` (its frame failed and was skipped), so
        the next frame can be associated; the tracks keep their state."""
        self._pending = None

    def step(self, frame: MultiViewFrame) -> TrackedFrame:
        """Associate then update: `update(frame, associate(frame))`."""
        return self.update(frame, self.associate(frame))

    def associate(self, frame: MultiViewFrame) -> Association:
        """First half of a step: advance every track to the frame's time and associate the frame's
        detections with the predictions (`Associator.associate`). Must be followed by
        `update(frame, association)` before the next frame's `associate`."""
        if self._pending is not None:
            raise RuntimeError(f"Tracker.associate: frame {self._pending[0]}'s association was never passed to update()")
        c = self.config
        if c.independent_frames:  # nothing carries over: no tracks, ids from 0, no motion model
            self.reset()
        t = frame.timestamp_ns * 1e-9
        dt = c.default_dt if self._time is None or t <= self._time else t - self._time
        if self._time is not None and t <= self._time:
            t = self._time + dt
        self._time = t
        _predict_tracks(self.tracks, dt)
        active = [tr for tr in self.tracks if tr.status != LOST or t - tr.last_seen <= c.coast_s + 1e-9]
        assoc = self.associator.associate(frame, [TrackPrediction(tr.predicted, tr.appearance) for tr in active])
        self._pending = (frame.index, assoc, active)
        return assoc

    def update(self, frame: MultiViewFrame, association: Association) -> TrackedFrame:
        """Second half of a step: triangulate the associated people, update their state and
        lifecycle, start or re-identify new ones -> TrackedFrame. association: what `associate(frame)`
        returned for this same frame."""
        if self._pending is None or self._pending[1] is not association or self._pending[0] != frame.index:
            raise RuntimeError(f"Tracker.update: frame {frame.index} was not associated by this tracker's associate() just before")
        _, assoc, active = self._pending
        self._pending = None
        c = self.config
        t = self._time

        # triangulate every multi-view track and group in one batch
        owners = [dict(d) for d in assoc.tracks] + [dict(g) for g in assoc.groups]
        points, inliers, keypoints2d, removed = self._triangulate(frame, owners)
        if frame.candidates:
            # a track's joint missing this frame but seen within fill_missing_s is looked for at its prediction
            recent = [np.where((t - tr.joint_seen <= c.fill_missing_s + 1e-9)[:, None], tr.predicted[:, :3], np.nan)
                      for tr in active]
            self._rechoose_peaks(frame, owners, points, inliers, keypoints2d, recent + [None] * len(assoc.groups))
        unassigned = list(assoc.unassigned) + removed
        observed: set[int] = set()
        track_views: dict[int, dict[int, int]] = {}
        seen_k = []
        for k, tr in enumerate(active):
            track_views[tr.id] = owners[k]
            if points[k] is not None:
                seen_k.append(k)
                observed.add(tr.id)
        _update_tracks([active[k] for k in seen_k], [points[k] for k in seen_k],
                       [self._mean_descriptor(owners[k], assoc.descriptors) for k in seen_k], t, c)
        for k in seen_k:
            active[k].inliers, active[k].keypoints2d = inliers[k], keypoints2d[k]
        # new groups: re-identify lost tracks first, else start tentative tracks
        births = []
        for g in range(len(assoc.groups)):
            k = len(active) + g
            if points[k] is None:
                unassigned += list(owners[k].items())
            elif not self._in_capture_volume(points[k]):
                unassigned += list(owners[k].items())
            else:
                births.append(k)
        # tracks missed this frame are candidates too: their association may have failed (fast motion)
        candidates = [tr for tr in self.tracks if tr.status != TENTATIVE and tr.id not in observed]
        birth_desc = [self._mean_descriptor(owners[k], assoc.descriptors) for k in births]
        revived = self._reidentify(candidates, [points[k] for k in births], birth_desc, t)
        for j, (k, desc) in enumerate(zip(births, birth_desc)):
            if j in revived:
                tr = revived[j]
                # a detection the revived track owned alone this frame (one view) goes back to the pool
                unassigned += [vi for vi in track_views.get(tr.id, {}).items() if vi not in owners[k].items()]
                if t - tr.last_seen > c.coast_s:  # the old motion state is stale after a long absence
                    tr.joints = JointFilter(NUM_KEYPOINTS)
                    tr.root = RootFilter(root_position(points[k][:, :3]))
                _update_tracks([tr], [points[k]], [desc], t, c)
            else:
                tr = _Track(self._next_id, points[k], desc, t)
                if c.independent_frames or len(owners[k]) >= c.confirm_views:
                    tr.status = CONFIRMED
                self._next_id += 1
                self.tracks.append(tr)
            tr.inliers, tr.keypoints2d = inliers[k], keypoints2d[k]
            observed.add(tr.id)
            track_views[tr.id] = owners[k]

        # lifecycle
        kept = []
        for tr in self.tracks:
            if tr.id not in observed:
                if tr.status == TENTATIVE:
                    continue
                tr.status = LOST
                if t - tr.last_seen > c.delete_lost_s:
                    continue
            kept.append(tr)
        self.tracks = kept

        names = self.rig.names
        people = []
        for tr in self.tracks:
            views = track_views.get(tr.id, {})
            seen = tr.id in observed
            kp = tr.last.copy() if seen else _missing()
            if seen:
                evidence = np.where(tr.measured, MEASURED, np.where(np.isfinite(kp[:, 0]), PREDICTED, MISSING)).astype(np.uint8)
                inlier_views, keypoints2d_seen = tr.inliers.copy(), tr.keypoints2d.copy()
            else:
                evidence, inlier_views = np.zeros(NUM_KEYPOINTS, dtype=np.uint8), np.zeros((len(names), NUM_KEYPOINTS), dtype=bool)
                keypoints2d_seen = None
            people.append(
                TrackedPerson(
                    track_id=tr.id,
                    status=tr.status,
                    detections={names[v]: i for v, i in sorted(views.items())},
                    keypoints3d=kp,
                    predicted_keypoints3d=tr.predicted.copy(),
                    num_views=len(views) if seen else 0,
                    last_keypoints3d=tr.last.copy(),
                    bone_lengths=tr.bones.copy(),
                    appearance=None if tr.appearance is None else tr.appearance.copy(),
                    root_position=tr.root.position,
                    root_velocity=tr.root.velocity,
                    root_covariance=tr.root.covariance,
                    age_s=t - tr.born,
                    lost_s=t - tr.last_seen,
                    keypoint_evidence=evidence,
                    inlier_views=inlier_views,
                    keypoints2d=keypoints2d_seen,
                )
            )
        # a detection owned by a track that could not be triangulated stays reported by that track
        owned = {vi for tr in self.tracks for vi in track_views.get(tr.id, {}).items()}
        unassigned = sorted({u for u in unassigned if u not in owned})
        if c.independent_frames and c.single_view.enabled and unassigned:
            singles = self._single_view_people(frame, unassigned, people)
            people += singles
            used = {(self.rig.index(cam), i) for p in singles for cam, i in p.detections.items()}
            unassigned = [u for u in unassigned if u not in used]
        return TrackedFrame(frame.index, frame.timestamp_ns, people, [(names[v], i) for v, i in unassigned])

    def _triangulate(self, frame: MultiViewFrame, owners: list[dict[int, int]]
                     ) -> tuple[list[np.ndarray | None], list[np.ndarray | None], list[np.ndarray | None], list[tuple[int, int]]]:
        """Triangulate each owner's views (edited in place when a view is rejected) in one batch.

        -> per owner keypoints3d (135, 4) or None (too few views / joints), its inlier views (V, 135)
        bool or None, the 2D keypoints (V, 135, 3) it was triangulated from or None, and the
        rejected detections.
        """
        c = self.config
        V, P = len(self.rig), len(owners)
        names = self.rig.names
        out: list[np.ndarray | None] = [None] * P
        kept: list[np.ndarray | None] = [None] * P
        given: list[np.ndarray | None] = [None] * P
        removed: list[tuple[int, int]] = []
        todo = [p for p in range(P) if len(owners[p]) >= c.min_views]
        for _ in range(V):  # each pass may remove one view per person
            if not todo:
                break
            kp4 = np.zeros((V, len(todo), NUM_KEYPOINTS, 3))
            for n, p in enumerate(todo):
                for v, i in owners[p].items():
                    kp4[v, n] = frame.views[names[v]][i].keypoints
            result, fraction, n_valid, kept_views = self._solve(kp4)
            frac, n_valid = fraction.tolist(), n_valid.tolist()  # [P][V], [P]
            retry = []
            for n, p in enumerate(todo):
                worst = min(owners[p], key=frac[n].__getitem__)  # first of the lowest, like argmin
                if frac[n][worst] < c.min_view_inlier_fraction:
                    if len(owners[p]) > c.min_views:
                        removed.append((worst, owners[p].pop(worst)))
                        retry.append(p)
                    continue
                if n_valid[n] >= c.min_valid_joints:
                    out[p] = result[n]
                    kept[p] = kept_views[n]
                    given[p] = kp4[:, n].copy()
            todo = retry
        return out, kept, given, removed

    def _outlier_gates(self, kp4: np.ndarray) -> tuple[float, float]:
        """kp4 (V, P, 135, 3) px -> the triangulation's outlier gate and two-view gate (px) for these people."""
        c = self.config
        scale = _median_body_scale(kp4, float(c.min_confidence))
        gate = float(max(c.outlier_px, c.outlier_ratio * scale))
        return gate, float(min(gate, max(c.two_view_outlier_px, c.two_view_outlier_ratio * scale)))

    def _solve(self, kp4: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """kp4 (V, P, 135, 3) px the people's 2D keypoints -> result (P, 135, 4) [x, y, z, conf] m, each
        view's inlier fraction (P, V), body joints kept (P,), inlier views (P, V, 135)."""
        c = self.config
        V, P = kp4.shape[:2]
        cols = _solvable_joints(kp4, float(c.min_confidence), int(c.min_views))
        gate, two_view_gate = self._outlier_gates(kp4)
        tri = triangulate(self.rig, kp4.reshape(V, -1, 3)[:, cols], c.min_views, gate, c.min_confidence)
        result = np.empty((P, NUM_KEYPOINTS, 4))
        fraction, n_valid = np.empty((P, V)), np.empty(P, dtype=np.int64)
        kept_views = np.empty((P, V, NUM_KEYPOINTS), dtype=bool)
        _people_from_points(kp4, cols, tri.points, tri.confidence, tri.inliers, tri.reprojection_px, gate, two_view_gate,
                            float(c.min_confidence), result, fraction, n_valid, kept_views)
        _drop_implausible_limbs(result, kept_views, float(c.max_limb_asymmetry), n_valid)
        return result, fraction, n_valid, kept_views

    def _rechoose_peaks(self, frame: MultiViewFrame, owners: list[dict[int, int]], points: list[np.ndarray | None],
                        inliers: list[np.ndarray | None], keypoints2d: list[np.ndarray | None],
                        predicted: list[np.ndarray | None]) -> None:
        """The candidate-peak pass (module docstring): for every triangulated owner, its body joints'
        2D keypoints become the peaks nearest their projections within the outlier gate (a peak another
        owner's triangulation kept is not theirs), and it is triangulated again; a joint keeps the first
        triangulation unless the second keeps all of its views. predicted: per owner (135, 3) m or None,
        where to look for a joint the first triangulation lacks (NaN: nowhere). Edits the lists in place."""
        solved = [p for p in range(len(owners)) if points[p] is not None]
        if not solved:
            return
        names = self.rig.names
        peak_xy, peak_detection, start = stack_candidates(frame.candidates, names, 25)
        if not len(peak_xy):
            return
        owner_of = np.full((len(names), 1 + max(len(frame.views.get(name, ())) for name in names)), -1, dtype=np.int64)
        for n, p in enumerate(solved):
            for v, i in owners[p].items():
                owner_of[v, i] = n
        rows = np.repeat(np.arange(len(names)), start[:, -1] - start[:, 0])
        peak_owner = owner_of[rows, peak_detection]  # detection -1 reads the last column: nobody
        # a peak stays its owner's only where the owner's triangulation kept it (an inlier view of that joint)
        keypoint = np.concatenate([np.repeat(np.arange(25), np.diff(start[v])) for v in range(len(names))])
        kept = np.stack([inliers[p][:, :25] for p in solved])  # (S, V, 25)
        peak_owner = np.where((peak_owner >= 0) & kept[np.maximum(peak_owner, 0), rows, keypoint], peak_owner, -1)
        body = np.stack([points[p][:25, :3] if predicted[p] is None else
                         np.where(np.isfinite(points[p][:25, :1]), points[p][:25, :3], predicted[p][:25])
                         for p in solved])  # (S, 25, 3), NaN where neither triangulated nor predicted
        uv = np.ascontiguousarray(self.rig.project(body).transpose(1, 0, 2, 3))  # (S, V, 25, 2)
        kp4 = np.stack([keypoints2d[p] for p in solved], axis=1)  # (V, S, 135, 3)
        gate, _ = self._outlier_gates(kp4)
        choice = np.empty(uv.shape[:3], dtype=np.int64)
        choose_peaks(uv, peak_owner, peak_xy, start, gate, choice)
        # only views that came with candidates are re-chosen (a view without any keeps its detections)
        with_candidates = np.array([name in frame.candidates for name in names])
        has_uv = np.isfinite(uv).all(-1).transpose(1, 0, 2) & with_candidates[:, None, None]  # (V, S, 25)
        chosen = choice.transpose(1, 0, 2)
        kp4[:, :, :25] = np.where(has_uv[..., None], np.where(chosen[..., None] >= 0, peak_xy[np.maximum(chosen, 0)], 0.0),
                                  kp4[:, :, :25])
        result, _, _, kept_views = self._solve(kp4)
        _, two_view_gate = self._outlier_gates(kp4)  # the one the second triangulation used
        residual = np.linalg.norm(self.rig.project(result[:, :25, :3]) - kp4[:, :, :25, :2], axis=-1)  # (V, S, 25) px
        residual_first = np.linalg.norm(uv.transpose(1, 0, 2, 3) - np.stack([keypoints2d[p][:, :25, :2] for p in solved], axis=1),
                                        axis=-1)
        worse = ~(residual <= np.maximum(residual_first, two_view_gate))
        for n, p in enumerate(solved):
            # a joint takes the second triangulation only where it keeps every view of the first and none of
            # these fits worse than before or the strict two-view gate: the pass adds support, never trades it
            # (a peak nearly along a view's ray can pull the point far off while fitting the other views)
            first = inliers[p][:, :25]
            lost = (first & (~kept_views[n][:, :25] | worse[:, n])).any(0)
            take = np.zeros(NUM_KEYPOINTS, dtype=bool)
            take[:25] = np.isfinite(result[n, :25, 0]) & ~lost
            points[p] = np.where(take[:, None], result[n], points[p])
            inliers[p] = np.where(take[None], kept_views[n], inliers[p])
            keypoints2d[p] = np.where(take[None, :, None], kp4[:, n], keypoints2d[p])

    def _single_view_people(self, frame: MultiViewFrame, unassigned: list[tuple[int, int]],
                            people: list[TrackedPerson]) -> list[TrackedPerson]:
        """Snapshot mode: the people among the detections nobody owns (view index, detection index)
        that one camera sees alone (streamcap.tracking.single_view): detections with enough joints
        that no captured person's reprojection explains, placed by the floor or the body's size;
        the fullest first, each in turn explaining the later ones as a captured person does."""
        c, sv = self.config, self.config.single_view
        names = self.rig.names
        captured = [p.keypoints3d[:25, :3] for p in people if p.observed]
        candidates = []
        for v, i in unassigned:
            kp = frame.views[names[v]][i].keypoints
            n = int((kp[:25, 2] > c.min_confidence).sum())
            if n >= sv.min_joints:
                candidates.append((n, v, i))
        out = []
        for _, v, i in sorted(candidates, key=lambda x: (-x[0], x[1], x[2])):
            cam = self.rig.cameras[v]
            kp = frame.views[cam.name][i].keypoints
            confident = kp[:25, 2] > c.min_confidence
            projected = self.associator._project(np.stack(captured))[v] if captured else np.zeros((0, 25, 2))
            if explained_by(kp[:25], confident, projected, sv.explained_fraction, sv.explained_radius):
                continue
            points, _ = lift_single_view(cam, kp, c.min_confidence, sv)
            if points is None:
                continue
            placed = np.isfinite(points[:, 0])
            kp3 = _missing()
            kp3[placed, :3] = points[placed]
            kp3[placed, 3] = kp[placed, 2] * sv.confidence
            evidence = np.where(placed, SINGLE_VIEW, MISSING).astype(np.uint8)
            inlier_views = np.zeros((len(names), NUM_KEYPOINTS), dtype=bool)
            inlier_views[v] = placed
            root = root_position(kp3[:, :3])
            zero = np.zeros(3)
            out.append(TrackedPerson(
                track_id=self._next_id, status=CONFIRMED, detections={cam.name: i}, keypoints3d=kp3,
                predicted_keypoints3d=_missing(), num_views=1, last_keypoints3d=kp3.copy(),
                bone_lengths=bone_lengths(kp3[:, :3]), appearance=None, root_position=root,
                root_velocity=zero, root_covariance=np.zeros((6, 6)), age_s=0.0, lost_s=0.0,
                keypoint_evidence=evidence, inlier_views=inlier_views, single_view=True))
            self._next_id += 1
            captured.append(kp3[:25, :3])
        return out

    def _in_capture_volume(self, keypoints3d: np.ndarray) -> bool:
        root = root_position(keypoints3d[:, :3])
        need = min(self.config.capture_volume_views, len(self.rig))
        uv = self.associator._project(root)  # (V, 2), NaN behind a camera (fails every comparison)
        inside = (uv >= 0).all(-1) & (uv < self._image_size).all(-1)
        return int(inside.sum()) >= need

    def _mean_descriptor(self, views: dict[int, int], descriptors: dict[tuple[int, int], np.ndarray]) -> np.ndarray | None:
        ds = [descriptors[(v, i)] for v, i in views.items() if (v, i) in descriptors]
        if not ds:
            return None
        stack = np.stack(ds).astype(np.float64)
        present = np.nan_to_num(stack) != 0
        total = np.where(present, np.nan_to_num(stack), 0.0).sum(0)
        return (total / np.maximum(present.sum(0), 1)).astype(np.float32)

    def _reidentify(self, lost: list[_Track], points: list[np.ndarray], descriptors: list[np.ndarray | None], t: float) -> dict[int, _Track]:
        """Match new people to lost tracks by position reachability, bone lengths and appearance -> {new index: track}."""
        c = self.config
        if not lost or not points:
            return {}
        score = np.zeros((len(points), len(lost)))
        for j, (pts, desc) in enumerate(zip(points, descriptors)):
            root = root_position(pts[:, :3])
            bones = bone_lengths(pts[:, :3])
            for k, tr in enumerate(lost):
                gate = c.reid_base_distance + c.reid_max_speed * (t - tr.last_seen)
                dist = float(np.linalg.norm(root - tr.last_root))  # the filter's coasting drifts off
                if dist > gate:
                    continue
                terms = [1.0 - dist / gate]
                both = np.isfinite(bones) & np.isfinite(tr.bones)
                if both.sum() >= 4:
                    err = float(np.mean(np.abs(bones[both] - tr.bones[both]) / tr.bones[both]))
                    if err > c.reid_max_bone_error:
                        continue
                    terms.append(1.0 - err / c.reid_max_bone_error)
                if desc is not None and tr.appearance is not None:
                    sim = float(self.associator.appearance_affinity(desc[None], tr.appearance[None])[0, 0])
                    if np.isfinite(sim):
                        if sim < c.reid_min_appearance:
                            continue
                        terms.append(sim)
                score[j, k] = 1e-3 + float(np.mean(terms))
        rows, cols = linear_sum_assignment(-score)
        return {int(r): lost[int(k)] for r, k in zip(rows, cols) if score[r, k] > 0}


def _missing() -> np.ndarray:
    kp = np.zeros((NUM_KEYPOINTS, 4))
    kp[:, :3] = np.nan
    return kp
