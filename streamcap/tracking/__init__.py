"""Per-person tracking across frames: lifecycle, Kalman state, re-identification (paper Sec. 3.2)."""

from streamcap.tracking.kalman import JointFilter, RootFilter
from streamcap.tracking.tracker import (
    CONFIRMED, LOST, SHAPE_BONES, TENTATIVE, TrackedFrame, TrackedPerson, Tracker, TrackerConfig, bone_lengths, root_position,
)

__all__ = [
    "CONFIRMED", "LOST", "SHAPE_BONES", "TENTATIVE", "TrackedFrame", "JointFilter", "RootFilter", "TrackedPerson", "Tracker",
    "TrackerConfig", "bone_lengths", "root_position",
]
