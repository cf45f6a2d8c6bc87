"""The canonical `wholebody135` layout: OpenPose BODY_25 | left hand 21 | right hand 21 | face 68.

Left and right are always the subject's own. Face points are the 68 iBUG/OpenPose face points
(0-16 contour, 17-67 the 51 inner points). OpenPose's two extra pupil points (68, 69) have no
body-model counterpart and are dropped by the readers: 25 + 21 + 21 + 68 = 135 (see
docs/CONVENTIONS.md for why this departs from DESIGN.md's "70").
"""

BODY_25_NAMES = (
    "nose", "neck", "right_shoulder", "right_elbow", "right_wrist", "left_shoulder",
    "left_elbow", "left_wrist", "mid_hip", "right_hip", "right_knee", "right_ankle",
    "left_hip", "left_knee", "left_ankle", "right_eye", "left_eye", "right_ear", "left_ear",
    "left_big_toe", "left_small_toe", "left_heel", "right_big_toe", "right_small_toe",
    "right_heel",
)

HAND_21_NAMES = (
    "wrist",
    "thumb1", "thumb2", "thumb3", "thumb4",
    "index1", "index2", "index3", "index4",
    "middle1", "middle2", "middle3", "middle4",
    "ring1", "ring2", "ring3", "ring4",
    "pinky1", "pinky2", "pinky3", "pinky4",
)

FACE_68_NAMES = tuple(f"{i:02d}" for i in range(68))

NAMES: tuple[str, ...] = (
    BODY_25_NAMES
    + tuple(f"left_hand_{n}" for n in HAND_21_NAMES)
    + tuple(f"right_hand_{n}" for n in HAND_21_NAMES)
    + tuple(f"face_{n}" for n in FACE_68_NAMES)
)
NUM_KEYPOINTS = len(NAMES)
assert NUM_KEYPOINTS == 135

BODY = slice(0, 25)
LEFT_HAND = slice(25, 46)
RIGHT_HAND = slice(46, 67)
FACE = slice(67, 135)

_INDEX = {n: i for i, n in enumerate(NAMES)}


def index(name: str) -> int:
    """Position of a keypoint name in `wholebody135`; KeyError names the unknown keypoint."""
    try:
        return _INDEX[name]
    except KeyError:
        raise KeyError(f"unknown wholebody135 keypoint {name!r}") from None
