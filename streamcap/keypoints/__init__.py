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

__all__ = ["BODY", "FACE", "LEFT_HAND", "NAMES", "NUM_KEYPOINTS", "RIGHT_HAND", "index"]
