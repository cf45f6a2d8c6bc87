"""Layout maps to/from wholebody135: left/right on a labelled pose, derived points, round trips."""

from __future__ import annotations

import re
import zlib

import numpy as np
import pytest

from streamcap.keypoints import wholebody135 as wb
from streamcap.keypoints.maps import LAYOUTS, from_wholebody135, to_wholebody135

# Each format's point order, written from its own documentation (OpenPose docs, COCO, the data
# READMEs, CMU Panoptic coco19), not from streamcap's tables. "Head" is the top of the head.
_BODY17 = ("Nose LEye REye LEar REar LShoulder RShoulder LElbow RElbow LWrist RWrist LHip RHip "
           "LKnee RKnee LAnkle RAnkle").split()
_FEET = "LBigToe LSmallToe LHeel RBigToe RSmallToe RHeel".split()
_HAND = ("Wrist Thumb1 Thumb2 Thumb3 Thumb4 Index1 Index2 Index3 Index4 Middle1 Middle2 Middle3 "
         "Middle4 Ring1 Ring2 Ring3 Ring4 Pinky1 Pinky2 Pinky3 Pinky4").split()
DOC_ORDER = {
    "body25": ("Nose Neck RShoulder RElbow RWrist LShoulder LElbow LWrist MidHip RHip RKnee RAnkle "
               "LHip LKnee LAnkle REye LEye REar LEar").split() + _FEET,
    "body25b": _BODY17 + ["Neck", "Head"] + _FEET,
    "coco17": _BODY17,
    "coco18": ("Nose Neck RShoulder RElbow RWrist LShoulder LElbow LWrist RHip RKnee RAnkle LHip LKnee "
               "LAnkle REye LEye REar LEar").split(),
    "coco_wholebody133": _BODY17 + _FEET + [f"Face{i:02d}" for i in range(68)]
    + [f"LHand{n}" for n in _HAND] + [f"RHand{n}" for n in _HAND],
    # Shelf: bottom-head is read as the neck, pelvis as the mid-hip.
    "shelf15": ("RAnkle RKnee RHip LHip LKnee LAnkle RWrist RElbow RShoulder LShoulder LElbow LWrist "
                "Neck Head MidHip").split(),
    "panoptic19": ("Neck Nose MidHip LShoulder LElbow LWrist LHip LKnee LAnkle RShoulder RElbow RWrist "
                   "RHip RKnee RAnkle LEye LEar REye REar").split(),
}


def doc_label_to_wb(label: str) -> str | None:
    """'LShoulder' -> 'left_shoulder', 'LHandThumb1' -> 'left_hand_thumb1', 'Face07' -> 'face_07'."""
    m = re.fullmatch(r"([LR])Hand(\w+)", label)
    if m:
        return f"{'left' if m[1] == 'L' else 'right'}_hand_{m[2].lower()}"
    if label.startswith("Face"):
        return f"face_{label[4:]}"
    snake = re.sub(r"(?<!^)([A-Z])", r"_\1", label).lower()
    snake = re.sub(r"^l_", "left_", re.sub(r"^r_", "right_", snake))
    return snake if snake in wb.NAMES else None


def labelled_position(name: str, rng_seed: int = 0) -> np.ndarray:
    """A person facing -y, z up: the subject's left is +x, right -x, midline x = 0; other coordinates
    are distinct per point (fixed seed per name)."""
    base = re.sub(r"^(left|right)_", "", name)
    r = np.random.default_rng(zlib.crc32(base.encode()) + rng_seed)
    x = 0.05 + r.uniform(0, 0.5)
    side = 1.0 if name.startswith("left_") else -1.0 if name.startswith("right_") else 0.0
    return np.array([side * x, r.uniform(-0.3, 0.3), r.uniform(0, 1.8)])


def source_pose(layout: str, conf: float = 0.9) -> np.ndarray:
    """(K, 4) labelled 3D pose in `layout` order (Head: above the nose), confidence `conf`."""
    rows = []
    for label in DOC_ORDER[layout]:
        name = doc_label_to_wb(label)
        p = labelled_position(name) if name else labelled_position("nose") + [0, 0, 0.2]
        rows.append(np.append(p, conf))
    return np.array(rows)


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_layout_size_matches_documentation(layout):
    assert LAYOUTS[layout].num_keypoints == len(DOC_ORDER[layout])


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_to_wholebody135_keeps_left_and_right(layout):
    src = source_pose(layout)
    out = to_wholebody135(src, layout)
    assert out.shape == (135, 4)
    mapped = [doc_label_to_wb(lbl) for lbl in DOC_ORDER[layout]]
    for name in filter(None, mapped):
        np.testing.assert_allclose(out[wb.index(name)], np.append(labelled_position(name), 0.9), err_msg=name)
    for i, name in enumerate(wb.NAMES):
        if out[i, 3] > 0 and name.startswith("left_"):
            assert out[i, 0] > 0, f"{layout}: {name} not on the subject's left"
        if out[i, 3] > 0 and name.startswith("right_"):
            assert out[i, 0] < 0, f"{layout}: {name} not on the subject's right"
    # Nothing invented beyond the documented points and the two midpoints.
    present = {n for n in mapped if n} | {"neck", "mid_hip"}
    assert {wb.NAMES[i] for i in np.flatnonzero(out[:, 3] > 0)} <= present


@pytest.mark.parametrize("layout", ["coco17", "coco_wholebody133"])
def test_missing_neck_and_mid_hip_are_midpoints_with_min_confidence(layout):
    src = source_pose(layout)
    labels = DOC_ORDER[layout]
    src[labels.index("LShoulder"), 3] = 0.4
    src[labels.index("RHip"), 3] = 0.0  # a missing hip makes mid_hip missing
    out = to_wholebody135(src, layout)
    neck = (labelled_position("left_shoulder") + labelled_position("right_shoulder")) / 2
    np.testing.assert_allclose(out[wb.index("neck")], np.append(neck, 0.4))
    assert neck[0] == pytest.approx(0.0)  # left and right shoulder mirror each other
    np.testing.assert_array_equal(out[wb.index("mid_hip")], 0.0)


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_round_trip_to_and_from(layout, rng):
    lay = LAYOUTS[layout]
    src = np.concatenate([rng.normal(size=(lay.num_keypoints, 2)), rng.uniform(0.1, 1, (lay.num_keypoints, 1))], 1)
    back = from_wholebody135(to_wholebody135(src, layout), layout)
    direct = [i for i, lbl in enumerate(DOC_ORDER[layout]) if doc_label_to_wb(lbl) and i not in lay.derived]
    np.testing.assert_allclose(back[direct], src[direct])
    # and wholebody135 -> layout -> wholebody135 keeps every point the layout has
    full = np.concatenate([rng.normal(size=(135, 3)), rng.uniform(0.1, 1, (135, 1))], 1)
    again = to_wholebody135(from_wholebody135(full, layout), layout)
    for i in direct:
        j = wb.index(doc_label_to_wb(DOC_ORDER[layout][i]))
        np.testing.assert_allclose(again[j], full[j])


def test_shelf_head_points_follow_the_documented_rule():
    kp = np.zeros((135, 4))
    kp[wb.index("left_shoulder")] = [0.2, 0.0, 1.4, 1.0]
    kp[wb.index("right_shoulder")] = [-0.2, 0.0, 1.4, 0.8]
    kp[wb.index("nose")] = [0.0, 0.1, 1.6, 0.9]
    shelf = from_wholebody135(kp, "shelf15")
    # by hand: M = (0, 0, 1.4), N - M = (0, 0.1, 0.2)
    np.testing.assert_allclose(shelf[12], [0.0, 0.05, 1.5, 0.8])
    np.testing.assert_allclose(shelf[13], [0.0, 0.075, 1.7, 0.8])
    kp[wb.index("nose"), 3] = 0.0
    kp[wb.index("neck")] = [0.0, 0.0, 1.45, 0.7]
    shelf = from_wholebody135(kp, "shelf15")
    np.testing.assert_allclose(shelf[12], [0.0, 0.0, 1.45, 0.7])  # falls back to the neck
    np.testing.assert_array_equal(shelf[13], 0.0)


def test_batched_shapes_and_bad_input():
    x = np.zeros((2, 3, 17, 3))
    assert to_wholebody135(x, "coco17").shape == (2, 3, 135, 3)
    assert from_wholebody135(np.zeros((4, 135, 3)), "body25b").shape == (4, 25, 3)
    with pytest.raises(ValueError, match="coco17"):
        to_wholebody135(np.zeros((18, 3)), "coco17")
    with pytest.raises(ValueError, match="unknown keypoint layout"):
        to_wholebody135(np.zeros((18, 3)), "coco19")
