"""The arrays that define a body model, whatever file they came from.

A loader (user SMPL-X .npz/.pkl, or the embedded default exported from anny) produces a
`BodyModelData`; the one skinning engine in `streamcap.body.model` consumes it. Joints are always
the 55 SMPL-X joints of `streamcap.body.skeleton` (names, order, parents).

Keypoints (`wholebody135`) are linear in the posed vertices and joints:
    keypoints = keypoint_vertex_weights @ posed_vertices + keypoint_joint_weights @ posed_joints
Both matrices are (135, V) / (135, J) and sparse in practice (a keypoint is a joint, a vertex, or a
barycentric blend of a few vertices). Keypoints with no counterpart (e.g. the pupils for SMPL-X)
have all-zero rows and `keypoint_valid = False`.

When `dynamic_lmk_faces_idx` is set (SMPL-X), the model fills the 17 face-contour keypoints
(wholebody135 face 0..16, indices 67..83) from it, choosing the bin from the neck's yaw as SMPL-X
does; their rows in the two matrices are then zero. Optional `extra` keys: `hands_components_left`
/ `_right` (n, 45) and `hands_mean_left` / `_right` (45,) for models with PCA hands.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class BodyModelData:
    """name; v_template (V, 3); faces (F, 3) int; shapedirs (V, 3, S); exprdirs (V, 3, E) (E may
    be 0); posedirs (P, V*3) with P = (J-1)*9 or None; J_regressor (J, V) dense; parents (J,);
    lbs_weights (V, J); keypoint_vertex_weights (135, V); keypoint_joint_weights (135, J);
    keypoint_valid (135,) bool; dynamic face contour data (SMPL-X only, else None); licence and
    provenance text."""

    name: str
    v_template: np.ndarray
    faces: np.ndarray
    shapedirs: np.ndarray
    exprdirs: np.ndarray
    posedirs: np.ndarray | None
    J_regressor: np.ndarray
    parents: np.ndarray
    lbs_weights: np.ndarray
    keypoint_vertex_weights: np.ndarray
    keypoint_joint_weights: np.ndarray
    keypoint_valid: np.ndarray
    # SMPL-X dynamic contour (17 face points that follow the head's yaw): per-angle-bin face ids
    # (B, 17) and barycentric coordinates (B, 17, 3); None when the model has no dynamic contour.
    dynamic_lmk_faces_idx: np.ndarray | None = None
    dynamic_lmk_bary_coords: np.ndarray | None = None
    provenance: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def num_vertices(self) -> int:
        return int(self.v_template.shape[0])

    @property
    def num_betas(self) -> int:
        return int(self.shapedirs.shape[2])

    @property
    def num_expression(self) -> int:
        return int(self.exprdirs.shape[2])
