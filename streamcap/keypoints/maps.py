"""Maps between detector keypoint layouts and the canonical `wholebody135` layout.

Each layout is data, defined once: its keypoint names in source order, each paired with the
`wholebody135` name it *is* (or None when `wholebody135` has no such point). Left/right are the
subject's own everywhere.

Derived points (built, never read from the source):
- to_wholebody135: `neck` = mid-shoulders and `mid_hip` = mid-hips (confidence = the smaller of
  the two) when the layout lacks them (COCO-17, COCO-WholeBody-133: both; COCO-18, BODY_25B: mid_hip).
- from_wholebody135: points with no `wholebody135` counterpart are built by a rule:
  * `head_top` (BODY_25B "Head", Shelf-15 "top-head") and Shelf-15 `head_bottom` follow the
    mvpose / VoxelPose Shelf evaluation rule (coco2shelf3D): with M = mid-shoulders and N = nose,
    head_bottom = M + (N - M) / 2 and head_top = M + (N - M) * s, s = (0.75, 0.75, 1.5) for 3D
    points (world z up, as Shelf's) and s = 1.5 for 2D points. Confidence = min over M and N.
    Where the nose is missing, Shelf `head_bottom` falls back to `wholebody135` `neck`.
  Going to `wholebody135`, BODY_25B's "Head" and Shelf's "top-head" are dropped (no slot);
  Shelf's "bottom-head" maps to `neck` (it sits a little above OpenPose's neck: approximate),
  Shelf's "pelvis" and Panoptic's "bodycenter" map to `mid_hip`.
Missing points have confidence 0 and zero coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from streamcap.keypoints import wholebody135 as wb

_FACE68 = tuple(f"face_{i:02d}" for i in range(68))
_HAND = wb.HAND_21_NAMES

# Derived-point rules, by name. Each is applied to (..., 135, C) wholebody135 keypoints.
HEAD_TOP = "head_top"
HEAD_BOTTOM = "head_bottom"


@dataclass(frozen=True)
class Layout:
    """A detector layout: `names` in source order, `wholebody135[i]` the canonical name of point i
    (None where there is none), `derived[i]` the rule that builds point i from wholebody135."""

    name: str
    names: tuple[str, ...]
    wholebody135: tuple[str | None, ...]
    derived: dict[int, str]

    @property
    def num_keypoints(self) -> int:
        return len(self.names)


def _layout(name: str, table: list[tuple[str, str | None]], derived: dict[str, str] | None = None) -> Layout:
    names = tuple(n for n, _ in table)
    targets = tuple(t for _, t in table)
    for t in targets:
        if t is not None:
            wb.index(t)  # fails at import on a typo in a table
    derived_idx = {names.index(k): v for k, v in (derived or {}).items()}
    return Layout(name, names, targets, derived_idx)


_BODY25_TABLE = [(n, n) for n in wb.BODY_25_NAMES]

# OpenPose BODY_25B (Pose2Sim's default): COCO-17 order, then neck, head top and the 6 foot points.
_BODY25B_TABLE = [
    ("nose", "nose"), ("left_eye", "left_eye"), ("right_eye", "right_eye"),
    ("left_ear", "left_ear"), ("right_ear", "right_ear"),
    ("left_shoulder", "left_shoulder"), ("right_shoulder", "right_shoulder"),
    ("left_elbow", "left_elbow"), ("right_elbow", "right_elbow"),
    ("left_wrist", "left_wrist"), ("right_wrist", "right_wrist"),
    ("left_hip", "left_hip"), ("right_hip", "right_hip"),
    ("left_knee", "left_knee"), ("right_knee", "right_knee"),
    ("left_ankle", "left_ankle"), ("right_ankle", "right_ankle"),
    ("neck", "neck"), ("head_top", None),
    ("left_big_toe", "left_big_toe"), ("left_small_toe", "left_small_toe"), ("left_heel", "left_heel"),
    ("right_big_toe", "right_big_toe"), ("right_small_toe", "right_small_toe"), ("right_heel", "right_heel"),
]

_COCO17_TABLE = _BODY25B_TABLE[:17]

# OpenPose COCO (18 points).
_COCO18_TABLE = [
    ("nose", "nose"), ("neck", "neck"),
    ("right_shoulder", "right_shoulder"), ("right_elbow", "right_elbow"), ("right_wrist", "right_wrist"),
    ("left_shoulder", "left_shoulder"), ("left_elbow", "left_elbow"), ("left_wrist", "left_wrist"),
    ("right_hip", "right_hip"), ("right_knee", "right_knee"), ("right_ankle", "right_ankle"),
    ("left_hip", "left_hip"), ("left_knee", "left_knee"), ("left_ankle", "left_ankle"),
    ("right_eye", "right_eye"), ("left_eye", "left_eye"), ("right_ear", "right_ear"), ("left_ear", "left_ear"),
]

# COCO-WholeBody: 17 body, 6 feet, 68 face, 21 left hand, 21 right hand (hands in OpenPose order).
_COCO_WHOLEBODY133_TABLE = (
    _COCO17_TABLE
    + [(n, n) for n in ("left_big_toe", "left_small_toe", "left_heel",
                        "right_big_toe", "right_small_toe", "right_heel")]
    + [(n, n) for n in _FACE68]
    + [(f"left_hand_{n}", f"left_hand_{n}") for n in _HAND]
    + [(f"right_hand_{n}", f"right_hand_{n}") for n in _HAND]
)

# Shelf / Campus 14 + pelvis, as 4D Association's SHELF15 (gt.txt).
_SHELF15_TABLE = [
    ("right_ankle", "right_ankle"), ("right_knee", "right_knee"), ("right_hip", "right_hip"),
    ("left_hip", "left_hip"), ("left_knee", "left_knee"), ("left_ankle", "left_ankle"),
    ("right_wrist", "right_wrist"), ("right_elbow", "right_elbow"), ("right_shoulder", "right_shoulder"),
    ("left_shoulder", "left_shoulder"), ("left_elbow", "left_elbow"), ("left_wrist", "left_wrist"),
    ("head_bottom", "neck"), ("head_top", None), ("pelvis", "mid_hip"),
]

# CMU Panoptic "coco19" (hdPose3d_stage1_coco19; VoxelPose JOINTS_DEF order).
_PANOPTIC19_TABLE = [
    ("neck", "neck"), ("nose", "nose"), ("bodycenter", "mid_hip"),
    ("left_shoulder", "left_shoulder"), ("left_elbow", "left_elbow"), ("left_wrist", "left_wrist"),
    ("left_hip", "left_hip"), ("left_knee", "left_knee"), ("left_ankle", "left_ankle"),
    ("right_shoulder", "right_shoulder"), ("right_elbow", "right_elbow"), ("right_wrist", "right_wrist"),
    ("right_hip", "right_hip"), ("right_knee", "right_knee"), ("right_ankle", "right_ankle"),
    ("left_eye", "left_eye"), ("left_ear", "left_ear"), ("right_eye", "right_eye"), ("right_ear", "right_ear"),
]

LAYOUTS: dict[str, Layout] = {
    layout.name: layout
    for layout in (
        _layout("body25", _BODY25_TABLE),
        _layout("body25b", _BODY25B_TABLE, {"head_top": HEAD_TOP}),
        _layout("coco17", _COCO17_TABLE),
        _layout("coco18", _COCO18_TABLE),
        _layout("coco_wholebody133", _COCO_WHOLEBODY133_TABLE),
        _layout("shelf15", _SHELF15_TABLE, {"head_bottom": HEAD_BOTTOM, "head_top": HEAD_TOP}),
        _layout("panoptic19", _PANOPTIC19_TABLE),
    )
}

# Points built when a layout lacks them: (target, from_a, from_b), target = midpoint.
_MIDPOINTS = (("neck", "left_shoulder", "right_shoulder"), ("mid_hip", "left_hip", "right_hip"))


def get_layout(layout: str | Layout) -> Layout:
    """The Layout named `layout` (one of LAYOUTS); a ValueError lists the known names."""
    if isinstance(layout, Layout):
        return layout
    try:
        return LAYOUTS[layout]
    except KeyError:
        raise ValueError(f"unknown keypoint layout {layout!r}; expected one of {sorted(LAYOUTS)}") from None


def _midpoint(kp: np.ndarray, a: int, b: int) -> np.ndarray:
    """(..., N, C) keypoints -> (..., C) midpoint of a and b, confidence min; zeros if either missing."""
    pa, pb = kp[..., a, :], kp[..., b, :]
    conf = np.minimum(pa[..., -1], pb[..., -1])
    out = np.concatenate([(pa[..., :-1] + pb[..., :-1]) / 2, conf[..., None]], axis=-1)
    return np.where((conf > 0)[..., None], out, 0.0)


def to_wholebody135(kp: np.ndarray, layout: str | Layout) -> np.ndarray:
    """(..., K, C) keypoints in `layout` (last channel confidence) -> (..., 135, C) wholebody135."""
    lay = get_layout(layout)
    kp = np.asarray(kp, dtype=np.float64)
    if kp.ndim < 2 or kp.shape[-2] != lay.num_keypoints or kp.shape[-1] < 2:
        raise ValueError(f"to_wholebody135({lay.name}): expected (..., {lay.num_keypoints}, C>=2), got {kp.shape}")
    out = np.zeros(kp.shape[:-2] + (wb.NUM_KEYPOINTS, kp.shape[-1]))
    src = [i for i, t in enumerate(lay.wholebody135) if t is not None]
    dst = [wb.index(lay.wholebody135[i]) for i in src]
    out[..., dst, :] = kp[..., src, :]
    present = set(lay.wholebody135)
    for target, a, b in _MIDPOINTS:
        if target not in present and a in present and b in present:
            out[..., wb.index(target), :] = _midpoint(out, wb.index(a), wb.index(b))
    return out


def _head_point(kp: np.ndarray, rule: str) -> np.ndarray:
    """(..., 135, C) wholebody135 -> (..., C) Shelf-style head point (module docstring rule)."""
    mid = _midpoint(kp, wb.index("left_shoulder"), wb.index("right_shoulder"))
    nose = kp[..., wb.index("nose"), :]
    dim = kp.shape[-1] - 1
    if rule == HEAD_BOTTOM:
        scale = np.full(dim, 0.5)
    else:
        scale = np.array([0.75, 0.75, 1.5]) if dim == 3 else np.full(dim, 1.5)
    conf = np.minimum(mid[..., -1], nose[..., -1])
    xyz = mid[..., :-1] + (nose[..., :-1] - mid[..., :-1]) * scale
    out = np.concatenate([xyz, conf[..., None]], axis=-1)
    out = np.where((conf > 0)[..., None], out, 0.0)
    if rule == HEAD_BOTTOM:  # no nose: OpenPose's neck is the nearest thing to Shelf's bottom-head
        out = np.where((conf > 0)[..., None], out, kp[..., wb.index("neck"), :])
    return out


def from_wholebody135(kp: np.ndarray, layout: str | Layout) -> np.ndarray:
    """(..., 135, C) wholebody135 keypoints (last channel confidence) -> (..., K, C) in `layout`."""
    lay = get_layout(layout)
    kp = np.asarray(kp, dtype=np.float64)
    if kp.ndim < 2 or kp.shape[-2] != wb.NUM_KEYPOINTS or kp.shape[-1] < 2:
        raise ValueError(f"from_wholebody135({lay.name}): expected (..., {wb.NUM_KEYPOINTS}, C>=2), got {kp.shape}")
    out = np.zeros(kp.shape[:-2] + (lay.num_keypoints, kp.shape[-1]))
    src = [i for i, t in enumerate(lay.wholebody135) if t is not None and i not in lay.derived]
    out[..., src, :] = kp[..., [wb.index(lay.wholebody135[i]) for i in src], :]
    for i, rule in lay.derived.items():
        out[..., i, :] = _head_point(kp, rule)
    return out


# left/right limbs of equal length on any person, compared in the image
_MIRROR_LIMBS = tuple(
    ((wb.index(f"left_{a}"), wb.index(f"left_{b}")), (wb.index(f"right_{a}"), wb.index(f"right_{b}")))
    for a, b in (("shoulder", "elbow"), ("elbow", "wrist"), ("hip", "knee"), ("knee", "ankle"))
)


def layout_misfit(keypoints: np.ndarray, layout: str | Layout, min_confidence: float = 0.3) -> float:
    """How badly (N, K, 3) 2D body keypoints read in `layout` fit a human skeleton: over detections,
    the median of the mean |log(left / right)| length of the mirror limbs and the neck's distance
    from mid-shoulders over the shoulder width. About 0.15-0.25 for real detections read in their
    own layout, 0.45-0.6 for BODY_25 read as BODY_25B or back; NaN when no detection shows the points."""
    w = to_wholebody135(np.asarray(keypoints, dtype=np.float64).reshape(-1, get_layout(layout).num_keypoints, 3), layout)
    xy, ok = w[..., :2], w[..., 2] > min_confidence

    def length(a: int, b: int) -> np.ndarray:
        return np.where(ok[:, a] & ok[:, b], np.linalg.norm(xy[:, a] - xy[:, b], axis=-1), np.nan)

    terms = [np.abs(np.log((length(*left) + 1e-6) / (length(*right) + 1e-6))) for left, right in _MIRROR_LIMBS]
    ls, rs, neck = wb.index("left_shoulder"), wb.index("right_shoulder"), wb.index("neck")
    off = np.linalg.norm(xy[:, neck] - (xy[:, ls] + xy[:, rs]) / 2, axis=-1) / (length(ls, rs) + 1e-6)
    terms.append(np.where(ok[:, neck], off, np.nan))
    terms = np.stack(terms, axis=1)
    seen = np.isfinite(terms).any(axis=1)
    if not seen.any():
        return float("nan")
    return float(np.median(np.nanmean(terms[seen], axis=1)))
