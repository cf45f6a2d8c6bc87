"""The SMPL-X kinematic tree (55 joints) that every body model in streamcap is expressed in.

Both user SMPL-X files and the embedded default model use these joint names, this order and
these parents, so that parameters (`body_pose` = joints 1..21, `jaw_pose` = 22, eyes 23/24,
hands 25..39 / 40..54) mean the same thing whatever model is loaded.
"""

import numpy as np

JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "jaw", "left_eye", "right_eye",
    "left_index1", "left_index2", "left_index3", "left_middle1", "left_middle2", "left_middle3",
    "left_pinky1", "left_pinky2", "left_pinky3", "left_ring1", "left_ring2", "left_ring3",
    "left_thumb1", "left_thumb2", "left_thumb3",
    "right_index1", "right_index2", "right_index3", "right_middle1", "right_middle2",
    "right_middle3", "right_pinky1", "right_pinky2", "right_pinky3", "right_ring1",
    "right_ring2", "right_ring3", "right_thumb1", "right_thumb2", "right_thumb3",
)
NUM_JOINTS = len(JOINT_NAMES)
assert NUM_JOINTS == 55

PARENTS = np.array(
    [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15,
     20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35, 20, 37, 38,
     21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50, 21, 52, 53],
    dtype=np.int64,
)

# Parameter groups in SMPL-X naming: name -> joint indices it rotates (axis-angle, 3 per joint).
POSE_GROUPS: dict[str, tuple[int, ...]] = {
    "global_orient": (0,),
    "body_pose": tuple(range(1, 22)),
    "jaw_pose": (22,),
    "leye_pose": (23,),
    "reye_pose": (24,),
    "left_hand_pose": tuple(range(25, 40)),
    "right_hand_pose": tuple(range(40, 55)),
}
