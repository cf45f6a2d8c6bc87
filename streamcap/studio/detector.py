"""A simulated 2D whole-body detector: what OpenPose-like detectors output for the studio's people.

`visibility` decides, per view, which keypoints a camera can see (image bounds, inter-person and
self occlusion). `DetectorModel` turns visible points into detections with pixel noise that grows
with the person's image size (larger for hands and face), confidences that drop for small, far and
occluded points, outliers, left/right swaps, missed hands/faces when they are tiny, false-positive
partial skeletons, and detections shuffled per view (no identity; labels are kept beside).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from streamcap.cameras.camera import Rig
from streamcap.frames import Detection2D
from streamcap.keypoints import wholebody135 as wb
from streamcap.studio.occlusion import capsule_endpoints, containing_capsules, covered, head_facing_away

NUM_KP = wb.NUM_KEYPOINTS
BODY_PART = np.zeros(NUM_KP, np.int64)  # 0 body, 1 hands, 2 face
BODY_PART[wb.LEFT_HAND] = 1
BODY_PART[wb.RIGHT_HAND] = 1
BODY_PART[wb.FACE] = 2
FALSE_POSITIVE_LABEL = -1
_NON_HEAD = np.r_[0:67]  # self-occlusion by capsules is tested for body and hands; the face uses facing
_L = [wb.index(n) for n in ("left_shoulder", "left_elbow", "left_wrist", "left_hip", "left_knee", "left_ankle",
                            "left_big_toe", "left_small_toe", "left_heel", "left_eye", "left_ear")]
_R = [wb.index(n) for n in ("right_shoulder", "right_elbow", "right_wrist", "right_hip", "right_knee", "right_ankle",
                            "right_big_toe", "right_small_toe", "right_heel", "right_eye", "right_ear")]
SWAP_GROUPS = (  # (left indices, right indices) a detector confuses together
    (np.r_[_L[0:3], np.arange(25, 46)], np.r_[_R[0:3], np.arange(46, 67)]),  # arms with their hands
    (np.array(_L[3:9]), np.array(_R[3:9])),  # legs with feet
    (np.array(_L[9:11]), np.array(_R[9:11])),  # eyes and ears
)
FP_CHAINS = (  # keypoint chains a false-positive partial skeleton is made of
    [wb.index(n) for n in ("nose", "neck", "right_shoulder", "right_elbow", "right_wrist", "left_shoulder",
                           "left_elbow", "left_wrist")],
    [wb.index(n) for n in ("mid_hip", "right_hip", "right_knee", "right_ankle", "left_hip", "left_knee",
                           "left_ankle")],
    [wb.index(n) for n in ("neck", "right_shoulder", "right_elbow", "right_wrist", "mid_hip")],
)


@dataclass(frozen=True)
class DetectorModel:
    """Detector behaviour. Noise sigmas are fractions of the person's image height (so the pixel
    error grows as the person comes closer) plus a floor in px; rates are probabilities per
    keypoint (outlier, dropout), per detection (swap, miss) or expected counts per view and frame
    (false positives); *_drop: chance an occluded point is dropped rather than reported with low
    confidence; min_*_px: hands/faces smaller than this in the image are not detected."""

    noise_scale: float = 1.0
    body_noise: float = 0.006
    hand_noise: float = 0.010
    face_noise: float = 0.008
    floor_noise_px: float = 0.5
    occluded_noise_gain: float = 3.0
    confidence_jitter: float = 0.08
    outlier_rate: float = 0.01
    swap_rate: float = 0.02
    point_dropout: float = 0.02
    miss_rate: float = 0.01
    false_positive_rate: float = 0.1
    occluded_drop: float = 0.75
    self_occluded_drop: float = 0.3
    min_hand_px: float = 15.0
    min_face_px: float = 20.0
    min_body_points: int = 3
    shuffle: bool = True

    @classmethod
    def clean(cls) -> "DetectorModel":
        """A perfect detector: exact projections of the visible points (PersonTruth.visibility),
        nothing spurious, still shuffled. Confidences keep their deterministic size model."""
        return cls(noise_scale=0.0, floor_noise_px=0.0, confidence_jitter=0.0, outlier_rate=0.0, swap_rate=0.0,
                   point_dropout=0.0, miss_rate=0.0, false_positive_rate=0.0, occluded_drop=1.0,
                   self_occluded_drop=1.0, min_hand_px=0.0, min_face_px=0.0)


@dataclass
class ViewGeometry:
    """Per view (V), person (P), frame (F), keypoint (135): uv (V, P, F, 135, 2) true distorted px,
    depth (V, P, F, 135) m, in_image, occluded_other, occluded_self (V, P, F, 135) bool;
    height_px, hand_px (V, P, F, 2), face_px (V, P, F): apparent sizes."""

    uv: np.ndarray
    depth: np.ndarray
    in_image: np.ndarray
    occluded_other: np.ndarray
    occluded_self: np.ndarray
    height_px: np.ndarray
    hand_px: np.ndarray
    face_px: np.ndarray

    @property
    def visible(self) -> np.ndarray:
        """(V, P, F, 135) bool: in the image and hidden by nobody."""
        return self.in_image & ~self.occluded_other & ~self.occluded_self


def _bbox_overlap(uv: np.ndarray, ok: np.ndarray, pad: np.ndarray) -> np.ndarray:
    """uv (P, F, N, 2), ok (P, F, N), pad (P, F) px -> (P, P, F) bool: padded boxes overlap."""
    big = 1e9
    lo = np.where(ok[..., None], uv, big).min(axis=2) - pad[..., None]
    hi = np.where(ok[..., None], uv, -big).max(axis=2) + pad[..., None]
    return np.all((lo[:, None] <= hi[None]) & (lo[None] <= hi[:, None]), axis=-1)


def visibility(rig: Rig, keypoints: np.ndarray, joints: np.ndarray, present: np.ndarray,
               keypoint_valid: np.ndarray, occlusion: bool = True) -> ViewGeometry:
    """keypoints (P, F, 135, 3), joints (P, F, 55, 3) world m, present (P, F) -> ViewGeometry."""
    P, F = present.shape
    capsules = capsule_endpoints(joints, keypoints)  # (P, F, K, 2, 3)
    contains = containing_capsules(keypoints[:, :, _NON_HEAD], capsules)  # (P, F, n, K)
    stature = np.linalg.norm(keypoints[:, :, wb.index("nose")] - keypoints[:, :, wb.index("left_heel")], axis=-1) + 0.12
    hand_len = 0.19
    face_len = 0.20
    out = {k: [] for k in ("uv", "depth", "in_image", "occ_o", "occ_s", "h", "hand", "face")}
    for cam in rig:
        f_px = float(cam.K[0, 0])
        W, H = cam.size
        uv = cam.project(keypoints)
        depth = cam.to_camera(keypoints)[..., 2]
        in_img = (depth > 0.1) & np.all(np.isfinite(uv), axis=-1)
        in_img &= (uv[..., 0] >= 0) & (uv[..., 0] < W) & (uv[..., 1] >= 0) & (uv[..., 1] < H)
        in_img &= keypoint_valid & present[..., None]
        occ_o = np.zeros_like(in_img)
        occ_s = np.zeros_like(in_img)
        if occlusion:
            cap_uv = cam.project(capsules)
            cap_z = cam.to_camera(capsules)[..., 2]
            cap_uv = np.where(np.isfinite(cap_uv), cap_uv, 1e9)
            occ_s[:, :, _NON_HEAD] = covered(uv[:, :, _NON_HEAD], depth[:, :, _NON_HEAD], cap_uv, cap_z, f_px,
                                             ignore=contains)
            occ_s |= head_facing_away(cam, keypoints)
            pad = 0.12 * f_px / np.maximum(np.median(depth, axis=2), 0.1)
            overlap = _bbox_overlap(uv, in_img, pad) & present[:, None] & present[None]
            for p in range(P):
                for q in range(P):
                    frames = np.nonzero(overlap[p, q])[0] if p != q else ()
                    if len(frames):
                        occ_o[p, frames] |= covered(uv[p, frames], depth[p, frames], cap_uv[q, frames],
                                                    cap_z[q, frames], f_px)
        pelvis_z = np.maximum(cam.to_camera(joints[:, :, 0])[..., 2], 0.1)
        out["uv"].append(uv)
        out["depth"].append(depth)
        out["in_image"].append(in_img)
        out["occ_o"].append(occ_o & in_img)
        out["occ_s"].append(occ_s & in_img)
        out["h"].append(f_px * stature / pelvis_z)
        wrists = np.maximum(depth[:, :, [wb.index("left_wrist"), wb.index("right_wrist")]], 0.1)
        out["hand"].append(f_px * hand_len / wrists)
        out["face"].append(f_px * face_len / np.maximum(depth[:, :, wb.index("nose")], 0.1))
    s = {k: np.stack(v) for k, v in out.items()}
    return ViewGeometry(s["uv"], s["depth"], s["in_image"], s["occ_o"], s["occ_s"], s["h"], s["hand"], s["face"])


def synthesize_detections(rig: Rig, geo: ViewGeometry, model: DetectorModel, rng: np.random.Generator,
                          bboxes: bool = False, signatures: np.ndarray | None = None,
                          descriptor_noise: float = 0.3) -> tuple[list[dict[str, list[Detection2D]]],
                                                                   list[dict[str, list[int]]]]:
    """-> per frame: {camera: detections} and {camera: person index per detection (-1 = false positive)}.
    signatures (P, D): appearance descriptors to attach (noisy), or None."""
    V, P, F, N = geo.in_image.shape
    m = model
    part = BODY_PART
    # keypoint-level randomness, drawn in one go in a fixed order (determinism)
    gauss = rng.standard_normal((V, P, F, N, 2))
    u_drop_o = rng.random((V, P, F, N))
    u_drop_s = rng.random((V, P, F, N))
    u_dropout = rng.random((V, P, F, N))
    u_outlier = rng.random((V, P, F, N))
    outlier_offset = rng.standard_normal((V, P, F, N, 2))
    outlier_conf = rng.uniform(0.1, 0.5, (V, P, F, N))
    conf_noise = rng.standard_normal((V, P, F, N))
    occluded_conf = rng.uniform(0.15, 0.4, (V, P, F, N))
    u_miss = rng.random((V, P, F))
    u_swap = rng.random((V, P, F))
    swap_group = rng.integers(0, len(SWAP_GROUPS), (V, P, F))

    rel = np.array([m.body_noise, m.hand_noise, m.face_noise])[part]
    h = geo.height_px[..., None]
    sigma = m.noise_scale * (rel * h + m.floor_noise_px)
    hand_px = np.repeat(geo.hand_px, 21, axis=-1)  # (V, P, F, 42)
    size = np.concatenate([np.broadcast_to(h / 250.0, h.shape[:-1] + (25,)), hand_px / 60.0,
                           np.repeat(geo.face_px[..., None] / 60.0, 68, axis=-1)], axis=-1)
    base = np.array([0.85, 0.65, 0.75])[part]
    conf = base * np.clip(size, 0.35, 1.0) * (1 + m.confidence_jitter * conf_noise)

    keep = geo.in_image.copy()
    occ_o, occ_s = geo.occluded_other, geo.occluded_self
    keep &= ~(occ_o & (u_drop_o < m.occluded_drop))
    keep &= ~(occ_s & ~occ_o & (u_drop_s < m.self_occluded_drop))
    keep[..., wb.FACE] &= ~occ_s[..., wb.FACE]  # a face turned away is not detected at all
    keep &= ~(u_dropout < m.point_dropout)
    keep[..., wb.LEFT_HAND] &= (geo.hand_px[..., 0:1] >= m.min_hand_px)
    keep[..., wb.RIGHT_HAND] &= (geo.hand_px[..., 1:2] >= m.min_hand_px)
    keep[..., wb.FACE] &= (geo.face_px[..., None] >= m.min_face_px)
    sigma = np.where(occ_o | occ_s, sigma * m.occluded_noise_gain, sigma)
    conf = np.where(occ_o, conf * occluded_conf, np.where(occ_s, conf * 0.5, conf))
    uv = geo.uv + sigma[..., None] * gauss
    outlier = keep & (u_outlier < m.outlier_rate)
    uv = np.where(outlier[..., None], uv + 0.2 * h[..., None] * outlier_offset, uv)
    conf = np.where(outlier, outlier_conf, conf)
    conf = np.clip(conf, 0.05, 0.99)
    detected = (keep[..., :25].sum(-1) >= m.min_body_points) & ~(u_miss < m.miss_rate)

    frames_views: list[dict[str, list[Detection2D]]] = []
    frames_labels: list[dict[str, list[int]]] = []
    for f in range(F):
        views, labels = {}, {}
        for v, cam in enumerate(rig):
            W, H = cam.size
            dets, labs = [], []
            for p in range(P):
                if not detected[v, p, f]:
                    continue
                k = keep[v, p, f]
                kp = np.zeros((N, 3))
                kp[k, :2] = uv[v, p, f, k]
                kp[k, 2] = conf[v, p, f, k]
                if u_swap[v, p, f] < m.swap_rate:
                    left, right = SWAP_GROUPS[swap_group[v, p, f]]
                    kp[left], kp[right] = kp[right].copy(), kp[left].copy()
                box = None
                if bboxes:
                    pts = geo.uv[v, p, f, geo.in_image[v, p, f]]
                    box = _padded_box(pts, cam.size, rng if m.noise_scale > 0 else None)
                desc = None if signatures is None else _descriptor(signatures[p], rng, descriptor_noise)
                dets.append(Detection2D(kp, bbox=box, descriptor=desc))
                labs.append(p)
            for _ in range(rng.poisson(m.false_positive_rate) if m.false_positive_rate > 0 else 0):
                fp = _false_positive(geo, v, (W, H), rng)
                if fp is None:
                    continue
                box = _padded_box(fp[fp[:, 2] > 0, :2], cam.size, None) if bboxes else None
                desc = None if signatures is None else _descriptor(rng.standard_normal(signatures.shape[1]), rng, 1.0)
                dets.append(Detection2D(fp, bbox=box, descriptor=desc))
                labs.append(FALSE_POSITIVE_LABEL)
            order = rng.permutation(len(dets)) if m.shuffle else np.arange(len(dets))
            views[cam.name] = [Detection2D(dets[i].keypoints, dets[i].bbox, dets[i].descriptor, source_index=j)
                               for j, i in enumerate(order)]
            labels[cam.name] = [labs[i] for i in order]
        frames_views.append(views)
        frames_labels.append(labels)
    return frames_views, frames_labels


def _padded_box(pts: np.ndarray, size: tuple[int, int], rng: np.random.Generator | None) -> np.ndarray | None:
    """(n, 2) px -> (4,) box padded by 8 % (jittered when rng is given), clipped to the image."""
    if len(pts) == 0:
        return None
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.08 * (hi - lo) + 2.0
    box = np.concatenate([lo - pad, hi + pad])
    if rng is not None:
        box += rng.normal(0, 0.02, 4) * np.tile(hi - lo, 2)
    return np.clip(box, 0, [size[0] - 1, size[1] - 1] * 2)


def _descriptor(signature: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
    d = signature / np.linalg.norm(signature) + noise * rng.standard_normal(signature.shape) / np.sqrt(signature.size)
    return (d / np.linalg.norm(d)).astype(np.float32)


def _false_positive(geo: ViewGeometry, v: int, size: tuple[int, int], rng: np.random.Generator):
    """A partial skeleton (3-8 body points) shaped like a real person's projection (taken from a
    random person and frame of this view), moved to a random place, with low confidence; or None."""
    ok = geo.in_image[v][..., :25].sum(-1) >= 8  # (P, F) templates with enough points
    cand = np.argwhere(ok)
    if len(cand) == 0:
        return None
    p, g = cand[rng.integers(len(cand))]
    chain = FP_CHAINS[rng.integers(len(FP_CHAINS))]
    n = int(rng.integers(3, len(chain) + 1))
    idx = np.array(chain[:n])
    pts = geo.uv[v, p, g, idx]
    centre = np.array([rng.uniform(0, size[0]), rng.uniform(0, size[1])])
    pts = centre + rng.uniform(0.6, 1.4) * (pts - pts.mean(axis=0)) + rng.normal(0, 3.0, pts.shape)
    inside = (pts[:, 0] >= 0) & (pts[:, 0] < size[0]) & (pts[:, 1] >= 0) & (pts[:, 1] < size[1])
    if inside.sum() < 3:
        return None
    kp = np.zeros((NUM_KP, 3))
    kp[idx[inside], :2] = pts[inside]
    kp[idx[inside], 2] = rng.uniform(0.05, 0.35, inside.sum())
    return kp
