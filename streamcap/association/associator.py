"""Cross-view association of one frame's 2D detections, given the tracker's predicted people.

Per frame: (1) every view's detections are assigned to the predicted people by Hungarian on the
temporal affinity (reprojection of the predicted 3D joints, optionally mixed with appearance);
(2) spatio-temporal validation (paper Eq. 7): each view is re-solved on a score that adds, to the
temporal term, the mean cross-view affinity of a detection to the detections the person owns in
the other views, so a detection moves to the person that explains it best across views and recent
frames (the prediction carries the recent frames); (3) leftover detections are grouped across
views into new people (`cluster_views`, or the paper's reference-view scheme). The associator
holds no per-person state; the tracker does.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numba
import numpy as np

from streamcap.association.affinity import (
    ASSOCIATION_JOINTS,
    combine_affinity,
    detection_scale,
    ray_pair_affinity,
    reprojection_affinity,
)
from streamcap.association.appearance import (
    PART_NAMES,
    DescriptorExtractor,
    PartColorHistogram,
    appearance_similarity,
    cosine_distance,
    part_distance,
)
from streamcap.association.matching import cluster_views, per_view_assignment, reference_view_matching
from streamcap.cameras.camera import Rig, distort_normalized
from streamcap.frames import MultiViewFrame
from streamcap.keypoints.wholebody135 import NUM_KEYPOINTS


@dataclass
class AssociationConfig:
    """Thresholds of the association (metres, pixels as fractions of person size, affinities in [0, 1]).

    min_confidence: keypoints at or below it are ignored for association.
    min_joints: detections with fewer confident body joints are left unassigned (partial false positives).
    ray_max_distance: m; two joints' rays this far apart give 0 pair affinity (4DA uses 0.15).
    reprojection_max_error: predicted-to-detected mean joint distance, as a fraction of the
      detection's box diagonal, that gives 0 temporal affinity.
    min_common_joints: joints seen by both sides needed for any affinity.
    track_min_affinity: gate for assigning a detection to a predicted person.
    pair_min_affinity, cluster_min_linkage: gates of cross-view grouping (see cluster_views).
    spatial_weight: weight of the cross-view term against the temporal one in validation.
    appearance_weight: weight of appearance when both sides have descriptors.
    appearance_midpoint, appearance_steepness: sigmoid mapping part-histogram distance -> similarity.
    embedding_midpoint, embedding_steepness: the same for other descriptors (cosine distance).
    matching: "multiway" (cycle-consistent, default) or "reference" (paper: Hungarian vs view 0).
    """

    min_confidence: float = 0.1
    min_joints: int = 5
    ray_max_distance: float = 0.15
    reprojection_max_error: float = 0.25
    min_common_joints: int = 4
    track_min_affinity: float = 0.25
    pair_min_affinity: float = 0.3
    cluster_min_linkage: float = 0.35
    spatial_weight: float = 0.5
    appearance_weight: float = 0.3
    appearance_midpoint: float = 0.6
    appearance_steepness: float = 0.05
    embedding_midpoint: float = 0.25
    embedding_steepness: float = 0.05
    matching: Literal["multiway", "reference"] = "multiway"

    def __post_init__(self) -> None:
        if self.matching not in ("multiway", "reference"):
            raise ValueError(f"AssociationConfig.matching: expected 'multiway' or 'reference', got {self.matching!r}")


@dataclass
class TrackPrediction:
    """What association needs of a tracked person: predicted keypoints3d (135, 4) [x, y, z, conf]
    (conf 0 = no prediction) and an optional appearance descriptor (D,)."""

    keypoints3d: np.ndarray
    appearance: np.ndarray | None = None


@dataclass
class Association:
    """One frame's association. Detections are (view index in rig, index into frame.views[camera]).

    tracks: per input prediction, {view index: detection index}. groups: new people, same form.
    unassigned: detections owned by nobody. descriptors: {(view, det): (D,)} computed or given.
    """

    tracks: list[dict[int, int]]
    groups: list[dict[int, int]]
    unassigned: list[tuple[int, int]]
    descriptors: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)


class Associator:
    """Associator(rig, config, extractor).associate(frame, predictions) -> Association.

    extractor computes descriptors from frame.images for detections without one (default
    PartColorHistogram); pass extractor=None to never look at images.
    """

    def __init__(self, rig: Rig, config: AssociationConfig | None = None, extractor: DescriptorExtractor | None = PartColorHistogram()):
        self.rig = rig
        self.config = config or AssociationConfig()
        self.extractor = extractor
        self._part_size = extractor.part_size if isinstance(extractor, PartColorHistogram) else None
        # per-view constants for back-projection (the same for every frame)
        self._kinv = np.stack([np.linalg.inv(cam.K) for cam in rig.cameras])
        self._rot = np.stack([cam.R for cam in rig.cameras])
        self._centre = np.stack([cam.center for cam in rig.cameras])
        self._trans = np.stack([cam.t for cam in rig.cameras])
        self._k = np.stack([cam.K for cam in rig.cameras])
        self._distorted_views = [v for v, cam in enumerate(rig.cameras) if cam.has_distortion]

    def _project(self, X: np.ndarray) -> np.ndarray:
        """World points X (..., 3) -> (V, ..., 2) distorted pixels in every view; NaN behind a camera."""
        X = np.asarray(X, dtype=np.float64)
        uv = np.empty((len(self._k), int(np.prod(X.shape[:-1])), 2))
        _world_to_normalized(np.ascontiguousarray(X.reshape(-1, 3)), self._rot, self._trans, uv)
        for v in self._distorted_views:
            uv[v] = distort_normalized(uv[v], self.rig.cameras[v].dist)
        _normalized_to_pixels(self._k, uv)
        return uv.reshape((len(self._k),) + X.shape[:-1] + (2,))

    def _rays(self, uv: np.ndarray, view: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distorted pixels uv (D, J, >= 2) of detections in views view (D,) -> world ray origins (D, 1, 3)
        (the camera centres, broadcast over joints) and unit directions (D, J, 3)."""
        xn = np.empty(uv.shape[:2] + (2,))
        _pixels_to_normalized(uv, view, self._kinv, xn)
        for v in self._distorted_views:
            sel = view == v
            if sel.any():
                xn[sel] = self.rig.cameras[v].pixels_to_normalized(uv[sel][..., :2])
        d = np.empty(uv.shape[:2] + (3,))
        _unit_directions(xn, view, self._rot, d)
        return self._centre[view][:, None], d

    def appearance_affinity(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Descriptors a (A, D), b (B, D) -> (A, B) similarity in (0, 1), NaN where not comparable.

        Descriptors of the PartColorHistogram extractor's size are compared part by part (Hellinger);
        any other descriptor is taken as an embedding and compared by cosine distance (1 - cos) / 2.
        """
        c = self.config
        if a.shape[1] != b.shape[1]:
            raise ValueError(f"Associator: descriptor sizes differ ({a.shape[1]} vs {b.shape[1]})")
        if self._part_size is not None and a.shape[1] == self._part_size * len(PART_NAMES):
            return appearance_similarity(part_distance(a, b, self._part_size), c.appearance_midpoint, c.appearance_steepness)
        return appearance_similarity(cosine_distance(a, b), c.embedding_midpoint, c.embedding_steepness)

    def associate(self, frame: MultiViewFrame, predictions: list[TrackPrediction]) -> Association:
        c = self.config
        rig = self.rig
        unknown = set(frame.views) - set(rig.names)
        if unknown:
            raise ValueError(f"Associator: frame {frame.index} has views {sorted(unknown)} not in the rig {rig.names}")
        view_l, local_l, kp_l = [], [], []
        for v, cam in enumerate(rig.cameras):
            for i, det in enumerate(frame.views.get(cam.name, ())):
                view_l.append(v)
                local_l.append(i)
                kp_l.append(det.keypoints[ASSOCIATION_JOINTS])
        D = len(view_l)
        view = np.asarray(view_l, dtype=np.int64)
        local = np.asarray(local_l, dtype=np.int64)
        body = np.stack(kp_l) if D else np.zeros((0, NUM_KEYPOINTS, 3))[:, ASSOCIATION_JOINTS]
        usable = np.empty(D, dtype=bool)
        _gate_confidence(body, float(c.min_confidence), int(c.min_joints), usable)

        descriptors = self._descriptors(frame)
        det_desc = None
        if descriptors:
            size = len(next(iter(descriptors.values())))
            det_desc = np.full((D, size), np.nan, dtype=np.float32)
            for k in range(D):
                d = descriptors.get((int(view[k]), int(local[k])))
                if d is not None:
                    det_desc[k] = d

        # cross-view pair affinity of all detections
        origins, dirs = self._rays(body, view)
        pair = ray_pair_affinity(origins, dirs, body[..., 2], view, c.ray_max_distance, c.min_common_joints)
        if det_desc is not None:
            pair = combine_affinity(pair, self.appearance_affinity(det_desc, det_desc), c.appearance_weight)
        if not usable.all():
            pair[~usable] = 0.0
            pair[:, ~usable] = 0.0

        # temporal affinity of every prediction to every detection (its own view's projection)
        T = len(predictions)
        temporal = np.zeros((T, D))
        if T and D:
            pred = np.stack([p.keypoints3d[ASSOCIATION_JOINTS] for p in predictions])  # (T, J, 4)
            uv = self._project(pred[..., :3])  # (V, T, J, 2)
            projected = uv[view].transpose(1, 0, 2, 3)  # (T, D, J, 2)
            valid = (pred[:, None, :, 3] > 0) & np.isfinite(projected).all(-1)
            temporal = reprojection_affinity(
                projected, valid, body, detection_scale(body, 0.0), c.reprojection_max_error, c.min_common_joints
            )
            if det_desc is not None:
                apps = [p.appearance for p in predictions]
                if any(a is not None for a in apps):
                    track_desc = np.stack([a if a is not None else np.full(det_desc.shape[1], np.nan, np.float32) for a in apps])
                    temporal = combine_affinity(temporal, self.appearance_affinity(track_desc, det_desc), c.appearance_weight)
            temporal[:, ~usable] = 0.0

        owner = per_view_assignment(temporal, view, len(rig), c.track_min_affinity)  # track index per detection
        if T and D:
            owner = self._validate(owner, temporal, pair, view)

        owner_l = owner.tolist()
        tracks: list[dict[int, int]] = [{} for _ in range(T)]
        for k, t in enumerate(owner_l):
            if t >= 0:
                tracks[t][view_l[k]] = local_l[k]
        left = np.flatnonzero((owner < 0) & usable)
        groups, grouped = [], set()
        if left.size >= 2:  # grouping needs two detections; skipping it saves the matcher's setup
            sub = pair[np.ix_(left, left)]
            if c.matching == "multiway":
                clusters = cluster_views(sub, view[left], c.pair_min_affinity, c.cluster_min_linkage)
            else:
                clusters = reference_view_matching(sub, view[left], c.pair_min_affinity, reference=int(view[left].min()))
            for cl in clusters:
                if len(cl) >= 2:
                    groups.append({view_l[left[k]]: local_l[left[k]] for k in cl})
                    grouped.update(int(left[k]) for k in cl)
        unassigned = [(view_l[k], local_l[k]) for k in range(D) if owner_l[k] < 0 and k not in grouped]
        return Association(tracks=tracks, groups=groups, unassigned=unassigned, descriptors=descriptors)

    def _validate(self, owner: np.ndarray, temporal: np.ndarray, pair: np.ndarray, view: np.ndarray) -> np.ndarray:
        """Paper Eq. 7: re-solve every view's assignment on temporal + cross-view support.

        owner (D,) track index per detection or -1; temporal (T, D); pair (D, D); view (D,) -> new owner.
        Support of track t for detection d: mean pair affinity of d to the detections t owns in the
        other views (from the incoming assignment, for all views at once).
        """
        c = self.config
        score = np.empty(temporal.shape)
        _validation_scores(np.asarray(owner, dtype=np.int64), np.ascontiguousarray(temporal, dtype=np.float64),
                           np.ascontiguousarray(pair, dtype=np.float64), np.asarray(view, dtype=np.int64), len(self.rig),
                           float(c.spatial_weight), float(c.cluster_min_linkage), score)
        return per_view_assignment(score, view, len(self.rig), c.track_min_affinity)

    def _descriptors(self, frame: MultiViewFrame) -> dict[tuple[int, int], np.ndarray]:
        """Given descriptors, else descriptors computed from frame.images by the extractor."""
        out: dict[tuple[int, int], np.ndarray] = {}
        for v, cam in enumerate(self.rig.cameras):
            dets = frame.views.get(cam.name, ())
            missing = []
            for i, det in enumerate(dets):
                if det.descriptor is not None:
                    out[(v, i)] = np.asarray(det.descriptor, dtype=np.float32)
                else:
                    missing.append(i)
            image = frame.images.get(cam.name) if frame.images else None
            if missing and image is not None and self.extractor is not None:
                desc = self.extractor(image, np.stack([dets[i].keypoints for i in missing]))
                for i, d in zip(missing, desc):
                    out[(v, i)] = d
        return out


@numba.njit(cache=True, nogil=True)
def _validation_scores(owner, temporal, pair, view, num_views, spatial_weight, min_linkage, out):
    """Associator._validate's scores: owner (D,) track per detection or -1, temporal (T, D), pair (D, D),
    view (D,) -> out (T, D) (1 - w) temporal + w support, w = spatial_weight where the track owns
    detections in other views (else 0); 0 where there is neither temporal evidence nor support
    >= min_linkage: a track with no temporal evidence in a view may still claim a detection its
    other views agree on (re-appearance after occlusion or a camera drop-out)."""
    T, D = temporal.shape
    per_view = np.zeros((T, num_views))
    for d in range(D):
        if owner[d] >= 0:
            per_view[owner[d], view[d]] += 1
    for t in range(T):
        owned = 0.0
        for v in range(num_views):
            owned += per_view[t, v]
        for d in range(D):
            others = owned - per_view[t, view[d]]  # owned detections in other views
            total = 0.0
            for k in range(D):
                if owner[k] == t:
                    total += pair[k, d]  # same-view pairs are 0, so only other views add
            support = total / max(others, 1.0)
            w = spatial_weight if others > 0 else 0.0
            score = (1.0 - w) * temporal[t, d] + w * support
            out[t, d] = score if temporal[t, d] > 0 or support >= min_linkage else 0.0


@numba.njit(cache=True, nogil=True)
def _gate_confidence(body, min_confidence, min_joints, usable):
    """In place: body (D, J, 3) confidences at or below min_confidence set to 0 -> usable (D,) detections
    with >= min_joints confident joints."""
    for d in range(body.shape[0]):
        n = 0
        for j in range(body.shape[1]):
            if not body[d, j, 2] > min_confidence:  # NaN too
                body[d, j, 2] = 0.0
            n += body[d, j, 2] > 0
        usable[d] = n >= min_joints


@numba.njit(cache=True, nogil=True)
def _world_to_normalized(X, R, t, out):
    """World points X (M, 3) m, camera rotations R (V, 3, 3), translations t (V, 3) -> out (V, M, 2)
    normalized coordinates (x / z, y / z) of R X + t; NaN behind a camera (z <= 1e-9)."""
    for v in range(R.shape[0]):
        for m in range(X.shape[0]):
            xc = R[v, 0, 0] * X[m, 0] + R[v, 0, 1] * X[m, 1] + R[v, 0, 2] * X[m, 2] + t[v, 0]
            yc = R[v, 1, 0] * X[m, 0] + R[v, 1, 1] * X[m, 1] + R[v, 1, 2] * X[m, 2] + t[v, 1]
            zc = R[v, 2, 0] * X[m, 0] + R[v, 2, 1] * X[m, 1] + R[v, 2, 2] * X[m, 2] + t[v, 2]
            if zc > 1e-9:
                out[v, m, 0] = xc / zc
                out[v, m, 1] = yc / zc
            else:
                out[v, m, 0] = out[v, m, 1] = np.nan


@numba.njit(cache=True, nogil=True)
def _normalized_to_pixels(K, xn):
    """In place: xn (V, M, 2) (distorted) normalized coordinates -> pixels by K (V, 3, 3)."""
    for v in range(xn.shape[0]):
        for m in range(xn.shape[1]):
            x, y = xn[v, m, 0], xn[v, m, 1]
            xn[v, m, 0] = K[v, 0, 0] * x + K[v, 0, 1] * y + K[v, 0, 2]
            xn[v, m, 1] = K[v, 1, 0] * x + K[v, 1, 1] * y + K[v, 1, 2]


@numba.njit(cache=True, nogil=True)
def _pixels_to_normalized(uv, view, K_inv, out):
    """uv (D, J, >= 2) px of detections in views view (D,), inverse intrinsics K_inv (V, 3, 3) -> out
    (D, J, 2) normalized coordinates, lens distortion ignored."""
    for d in range(uv.shape[0]):
        k = K_inv[view[d]]
        for j in range(uv.shape[1]):
            u, w = uv[d, j, 0], uv[d, j, 1]
            out[d, j, 0] = k[0, 0] * u + k[0, 1] * w + k[0, 2]
            out[d, j, 1] = k[1, 0] * u + k[1, 1] * w + k[1, 2]


@numba.njit(cache=True, nogil=True)
def _unit_directions(xn, view, R, out):
    """Normalized coordinates xn (D, J, 2) of detections in views view (D,), camera rotations R (V, 3, 3)
    -> out (D, J, 3) unit world directions R^T [x, y, 1] / |.|."""
    for d in range(xn.shape[0]):
        r = R[view[d]]
        for j in range(xn.shape[1]):
            x, y = xn[d, j, 0], xn[d, j, 1]
            dx = x * r[0, 0] + y * r[1, 0] + r[2, 0]
            dy = x * r[0, 1] + y * r[1, 1] + r[2, 1]
            dz = x * r[0, 2] + y * r[1, 2] + r[2, 2]
            n = np.sqrt(dx * dx + dy * dy + dz * dz)
            out[d, j, 0], out[d, j, 1], out[d, j, 2] = dx / n, dy / n, dz / n
