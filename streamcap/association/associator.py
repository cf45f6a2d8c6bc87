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
    matching: str = "multiway"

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
        self._rot_t = np.ascontiguousarray(self._rot.transpose(0, 2, 1))
        self._k_t = np.ascontiguousarray(self._k.transpose(0, 2, 1))

    def _project(self, X: np.ndarray) -> np.ndarray:
        """World points X (..., 3) -> (V, ..., 2) distorted pixels in every view; NaN behind a camera."""
        lead = X.shape[:-1]
        flat = X.reshape(1, -1, 3)
        xc = flat @ self._rot_t + self._trans[:, None, :]  # (V, M, 3)
        z = xc[..., 2:]
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = np.where(z > 1e-9, xc[..., :2] / z, np.nan)
        for v in self._distorted_views:
            xn[v] = distort_normalized(xn[v], self.rig.cameras[v].dist)
        uv = xn @ self._k_t[:, :2, :2] + self._k[:, None, :2, 2]
        return uv.reshape((len(self._k),) + lead + (2,))

    def _rays(self, uv: np.ndarray, view: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distorted pixels uv (D, J, 2) of detections in views view (D,) -> world ray origins (D, 1, 3)
        (the camera centres, broadcast over joints) and unit directions (D, J, 3)."""
        kinv = self._kinv[view]  # (D, 3, 3)
        xn = uv @ kinv[:, :2, :2].transpose(0, 2, 1) + kinv[:, None, :2, 2]
        for v in self._distorted_views:
            sel = view == v
            if sel.any():
                xn[sel] = self.rig.cameras[v].pixels_to_normalized(uv[sel])
        # R^T [x, y, 1] per joint, as row vectors: x @ R[:2] + R[2]
        rot = self._rot[view]
        d = xn @ rot[:, :2] + rot[:, None, 2]
        d /= np.sqrt(np.einsum("...k,...k->...", d, d))[..., None]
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
        body[..., 2] = np.where(body[..., 2] > c.min_confidence, body[..., 2], 0.0)
        usable = (body[..., 2] > 0).sum(-1) >= c.min_joints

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
        origins, dirs = self._rays(body[..., :2], view)
        pair = ray_pair_affinity(origins, dirs, body[..., 2], view, c.ray_max_distance, c.min_common_joints)
        if det_desc is not None:
            pair = combine_affinity(pair, self.appearance_affinity(det_desc, det_desc), c.appearance_weight)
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
        T = temporal.shape[0]
        V = len(self.rig)
        own = (owner[None, :] == np.arange(T)[:, None]).astype(np.float64)  # (T, D)
        per_view = own @ (view[:, None] == np.arange(V)).astype(np.float64)  # (T, V) owned per view
        others = per_view.sum(1, keepdims=True) - per_view[:, view]  # (T, D) owned detections elsewhere
        support = (own @ pair) / np.maximum(others, 1)  # same-view pairs are 0, so only other views add
        w = np.where(others > 0, c.spatial_weight, 0.0)
        score = (1.0 - w) * temporal + w * support
        # a track with no temporal evidence in a view may still claim a detection its other views agree
        # on (re-appearance after occlusion or a camera drop-out)
        score = np.where((temporal > 0) | (support >= c.cluster_min_linkage), score, 0.0)
        return per_view_assignment(score, view, V, c.track_min_affinity)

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
