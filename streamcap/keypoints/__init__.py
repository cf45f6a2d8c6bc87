"""Keypoint layouts: the canonical `wholebody135` layout and maps from detector layouts."""

from streamcap.keypoints.wholebody135 import (
    BODY,
    FACE,
    LEFT_HAND,
    NAMES,
    NUM_KEYPOINTS,
    RIGHT_HAND,
    index,
)
from streamcap.keypoints.maps import LAYOUTS, Layout, from_wholebody135, get_layout, to_wholebody135

__all__ = [
    "BODY", "FACE", "LAYOUTS", "LEFT_HAND", "NAMES", "NUM_KEYPOINTS", "RIGHT_HAND", "Layout",
    "from_wholebody135", "get_layout", "index", "to_wholebody135",
]
