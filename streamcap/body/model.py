"""The one skinning engine: shape blend, joint regression, pose blend, forward kinematics, LBS.

`BodyModel(data)` turns any `BodyModelData` (a user SMPL-X file or the embedded default) into a
batched torch module. `forward(..., keypoints_only=True)` skins only the vertices that the
`wholebody135` keypoints read (static rows of `keypoint_vertex_weights` plus every vertex a
dynamic face-contour bin can pick), with the same per-vertex arithmetic as the full mesh, so both
modes agree to float rounding.

The formulation is SMPL-X's (Pavlakos et al. 2019):
    v_shaped = v_template + shapedirs @ [betas, expression]
    J        = J_regressor @ v_shaped            (precomputed as J_template + J_dirs @ coeffs)
    v_posed  = v_shaped + posedirs^T @ vec(R_1..R_{J-1} - I)
    G_j      = G_parent(j) * [R_j | J_j - J_parent(j)]
    v        = sum_j w_vj (G_j [I | -J_j]) v_posed + transl
Forward kinematics composes the tree by pointer jumping (ceil(log2(depth)) batched steps instead
of one Python step per joint), which keeps it fast and free of data-dependent control flow so
that torch.func (vmap / jacrev) can trace it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from streamcap.body.model_data import BodyModelData
from streamcap.body.rotations import axis_angle_to_matrix
from streamcap.body.skeleton import NUM_JOINTS, POSE_GROUPS
from streamcap.keypoints import wholebody135

# Pose parameters in joint order (their concatenation is the (B, 55*3) full pose).
_POSE_ORDER = ("global_orient", "body_pose", "jaw_pose", "leye_pose", "reye_pose",
               "left_hand_pose", "right_hand_pose")
# SMPL-X picks the dynamic contour bin from the yaw of the neck's world rotation.
_NECK = 12
# The 17 dynamic contour points are wholebody135 face points 0..16 (the jaw contour).
_CONTOUR_KEYPOINTS = slice(wholebody135.FACE.start, wholebody135.FACE.start + 17)


@dataclass
class BodyOutput:
    """vertices (B, V, 3) or None (keypoints_only); joints (B, J, 3) posed, world; keypoints
    (B, 135, 3) wholebody135, world; keypoint_valid (135,) bool; joint_transforms (B, J, 4, 4)
    world frame of each joint (rotation = accumulated rotation, translation = posed joint);
    local_rotations (B, J, 3, 3) per-joint rotation relative to the parent."""

    vertices: torch.Tensor | None
    joints: torch.Tensor
    keypoints: torch.Tensor
    keypoint_valid: torch.Tensor
    joint_transforms: torch.Tensor
    local_rotations: torch.Tensor


def hand_pca_to_pose(coeffs: torch.Tensor, components: torch.Tensor,
                     mean: torch.Tensor | None = None) -> torch.Tensor:
    """(B, n) PCA coefficients, (>=n, 45) components (rows), optional (45,) mean -> (B, 45) full
    axis-angle hand pose, as SMPL-X does: coeffs @ components[:n] (+ mean)."""
    pose = coeffs @ components[: coeffs.shape[-1]]
    return pose if mean is None else pose + mean


def pointer_jumping_ancestors(parents: np.ndarray) -> list[np.ndarray]:
    """(J,) parents (-1 root) -> ancestor index arrays (J + 1,) int64, one per pointer-jumping
    forward-kinematics step (index J is an identity sentinel)."""
    j = len(parents)
    anc = np.where(parents < 0, j, parents).astype(np.int64)
    anc = np.append(anc, j)
    steps = []
    while not np.all(anc == j):
        steps.append(anc.copy())
        anc = anc[anc]
    return steps


class BodyModel(nn.Module):
    """Batched SMPL-X-formulation body model over a `BodyModelData` (float32 or float64)."""

    def __init__(self, data: BodyModelData, dtype: torch.dtype = torch.float32,
                 device: torch.device | str | None = None):
        super().__init__()
        self.data = data
        V, J = data.num_vertices, len(data.parents)
        if J != NUM_JOINTS:
            raise ValueError(f"body model {data.name!r}: expected {NUM_JOINTS} joints, got {J}")
        self.num_betas = data.num_betas
        self.num_expression = data.num_expression

        def t(a, dt=dtype):
            return torch.as_tensor(np.ascontiguousarray(a), dtype=dt, device=device)

        dirs = np.concatenate([data.shapedirs, data.exprdirs], axis=2)  # (V, 3, L)
        L = dirs.shape[2]
        j_reg = np.asarray(data.J_regressor, dtype=np.float64)
        j_template = j_reg @ data.v_template
        j_dirs = (j_reg @ dirs.reshape(V, 3 * L)).reshape(J, 3, L)  # a BLAS product: einsum took 0.15 s here

        # Keypoint geometry: which vertices the keypoints read.
        kvw = np.asarray(data.keypoint_vertex_weights, dtype=np.float64)
        static_vids = np.flatnonzero(np.any(kvw != 0, axis=0))
        has_contour = data.dynamic_lmk_faces_idx is not None
        if has_contour:
            dyn_faces = np.asarray(data.dynamic_lmk_faces_idx, dtype=np.int64)
            dyn_vids_full = np.asarray(data.faces, dtype=np.int64)[dyn_faces]
            n_bins = dyn_vids_full.shape[0]
            if n_bins % 2 != 1 or dyn_vids_full.shape[1] != 17:
                raise ValueError(f"body model {data.name!r}: dynamic_lmk_faces_idx must be (odd bins, 17), "
                                 f"got {tuple(data.dynamic_lmk_faces_idx.shape)}")
            sub = np.union1d(static_vids, dyn_vids_full.ravel())
        else:
            sub = static_vids
        pos_in_sub = np.full(V, -1, dtype=np.int64)
        pos_in_sub[sub] = np.arange(len(sub))

        self.register_buffer("v_template", t(data.v_template))
        self.register_buffer("j_template", t(j_template))
        self.register_buffer("j_dirs_t", t(j_dirs.reshape(J * 3, L).T))  # (L, J*3)
        self.register_buffer("lbs_weights", t(data.lbs_weights))
        # Shape, expression and pose blend shapes as one (V*3, L+P) matrix applied to
        # [betas, expression, vec(R - I)]: one matmul per forward. Stored row-per-coordinate and
        # used transposed, which avoids transposing the big arrays.
        self.has_posedirs = data.posedirs is not None
        blend = dirs.reshape(V * 3, L)
        if self.has_posedirs:
            posedirs = np.asarray(data.posedirs)
            if posedirs.shape != ((J - 1) * 9, V * 3):
                raise ValueError(f"body model {data.name!r}: posedirs must be {((J - 1) * 9, V * 3)}, "
                                 f"got {posedirs.shape}")
            blend = np.concatenate([blend, posedirs.T], axis=1)
        sub_rows = (sub[:, None] * 3 + np.arange(3)).ravel()
        self.register_buffer("blend", t(blend))
        self.register_buffer("sub_blend", t(blend[sub_rows]))
        self.register_buffer("faces", torch.as_tensor(np.asarray(data.faces, dtype=np.int64), device=device))
        self.register_buffer("parents", torch.as_tensor(data.parents, dtype=torch.int64, device=device))
        parents_np = np.asarray(data.parents, dtype=np.int64)
        self.register_buffer("parent_or_self", torch.as_tensor(np.where(parents_np < 0, 0, parents_np), device=device))
        self.register_buffer("root_mask", t((parents_np < 0).astype(np.float64)[None, :, None]))
        self._fk_step_names = []
        for i, anc in enumerate(pointer_jumping_ancestors(parents_np)):
            self.register_buffer(f"fk_ancestors_{i}", torch.as_tensor(anc, device=device))
            self._fk_step_names.append(f"fk_ancestors_{i}")

        self.register_buffer("sub_index", torch.as_tensor(sub, device=device))
        self.register_buffer("sub_v_template", t(data.v_template[sub]))
        self.register_buffer("sub_lbs_weights", t(data.lbs_weights[sub]))
        self.register_buffer("kp_vertex_weights_sub", t(kvw[:, sub]))  # (135, Nsub)
        self.register_buffer("kp_joint_weights", t(data.keypoint_joint_weights))
        self.register_buffer("keypoint_valid",
                             torch.as_tensor(np.asarray(data.keypoint_valid, dtype=bool), device=device))
        self.has_contour = has_contour
        if has_contour:
            self.register_buffer("dyn_vids_sub", torch.as_tensor(pos_in_sub[dyn_vids_full], device=device))
            self.register_buffer("dyn_bary", t(data.dynamic_lmk_bary_coords))
            self.contour_half_bins = (n_bins - 1) // 2
        self.register_buffer("eye3", torch.eye(3, dtype=dtype, device=device))
        self.register_buffer("homogeneous_row", t(np.array([0.0, 0.0, 0.0, 1.0])))
        self.dtype = dtype

    # ---------------------------------------------------------------- parameters
    def _param(self, name: str, value, batch: int, n: int) -> torch.Tensor:
        """Validate one (B, n) parameter (or (B, n/3, 3) for poses) and return it as (B, n)."""
        if value is None:
            return torch.zeros(batch, n, dtype=self.dtype, device=self.v_template.device)
        if not isinstance(value, torch.Tensor):
            value = torch.as_tensor(value)
        if value.ndim == 3 and value.shape[2] == 3 and value.shape[1] * 3 == n:
            value = value.reshape(value.shape[0], n)
        if value.ndim != 2 or value.shape[0] != batch or value.shape[1] != n:
            raise ValueError(f"{name}: expected shape ({batch}, {n})"
                             + (f" or ({batch}, {n // 3}, 3)" if name.endswith(("pose", "orient")) else "")
                             + f", got {tuple(value.shape)}")
        return value.to(device=self.v_template.device, dtype=self.dtype)

    def _coeffs(self, value, name: str, batch: int, n: int) -> torch.Tensor:
        """betas / expression: (B, k) with k <= n, zero-padded to n."""
        if value is None:
            return torch.zeros(batch, n, dtype=self.dtype, device=self.v_template.device)
        if not isinstance(value, torch.Tensor):
            value = torch.as_tensor(value)
        if value.ndim != 2 or value.shape[0] != batch or value.shape[1] > n:
            raise ValueError(f"{name}: expected shape ({batch}, k) with k <= {n} (model {self.data.name!r}), "
                             f"got {tuple(value.shape)}")
        value = value.to(device=self.v_template.device, dtype=self.dtype)
        if value.shape[1] < n:
            value = torch.cat([value, value.new_zeros(batch, n - value.shape[1])], dim=1)
        return value

    def full_pose(self, batch: int, **poses) -> torch.Tensor:
        """SMPL-X-named axis-angle pose groups (missing = zeros) -> (B, 55, 3)."""
        parts = [self._param(k, poses.get(k), batch, 3 * len(POSE_GROUPS[k])) for k in _POSE_ORDER]
        return torch.cat(parts, dim=1).reshape(batch, NUM_JOINTS, 3)

    # ---------------------------------------------------------------- forward
    def forward(self, betas=None, global_orient=None, body_pose=None, left_hand_pose=None,
                right_hand_pose=None, jaw_pose=None, leye_pose=None, reye_pose=None,
                expression=None, transl=None, keypoints_only: bool = False) -> BodyOutput:
        """Batched params (B, ...) axis-angle, full hand pose (B, 45); missing = zeros.
        Returns BodyOutput in metres; keypoints_only skips the full mesh (vertices None)."""
        named = dict(betas=betas, global_orient=global_orient, body_pose=body_pose, left_hand_pose=left_hand_pose,
                     right_hand_pose=right_hand_pose, jaw_pose=jaw_pose, leye_pose=leye_pose,
                     reye_pose=reye_pose, expression=expression, transl=transl)
        batch = 1
        for name, value in named.items():
            if value is not None:
                if getattr(value, "ndim", 0) < 2:
                    raise ValueError(f"{name}: expected a batched array (B, ...), got shape "
                                     f"{tuple(getattr(value, 'shape', ()))}")
                batch = int(value.shape[0])
                break
        coeffs = torch.cat([self._coeffs(betas, "betas", batch, self.num_betas),
                            self._coeffs(expression, "expression", batch, self.num_expression)], dim=1)
        pose = self.full_pose(batch, global_orient=global_orient, body_pose=body_pose,
                              left_hand_pose=left_hand_pose, right_hand_pose=right_hand_pose,
                              jaw_pose=jaw_pose, leye_pose=leye_pose, reye_pose=reye_pose)
        trans = self._param("transl", transl, batch, 3)
        return self.forward_full_pose(coeffs, pose, trans, keypoints_only)

    def forward_full_pose(self, coeffs: torch.Tensor, pose: torch.Tensor, transl: torch.Tensor,
                          keypoints_only: bool = False) -> BodyOutput:
        """coeffs (B, S+E) [betas, expression], pose (B, J, 3) axis-angle, transl (B, 3) -> BodyOutput.
        The validated core of forward(); call it directly from a solver to skip argument handling."""
        B = pose.shape[0]
        J = NUM_JOINTS
        rot = axis_angle_to_matrix(pose)  # (B, J, 3, 3)
        j_rest = self.j_template + (coeffs @ self.j_dirs_t).reshape(B, J, 3)

        # Forward kinematics: local transform [R_j | J_j - J_parent] (root: [R_0 | J_0]).
        t_local = j_rest - j_rest[:, self.parent_or_self] * (1.0 - self.root_mask)
        eye = self.eye3.expand(B, 1, 3, 3)
        r_w = torch.cat([rot, eye], dim=1)
        t_w = torch.cat([t_local, t_local.new_zeros(B, 1, 3)], dim=1)
        for name in self._fk_step_names:
            anc = getattr(self, name)
            r_a = r_w[:, anc]
            t_w = (r_a * t_w.unsqueeze(-2)).sum(-1) + t_w[:, anc]
            r_w = r_a @ r_w
        r_w, joints = r_w[:, :J], t_w[:, :J]
        # Skinning transform per joint: G_j [I | -J_rest_j].
        t_skin = joints - (r_w * j_rest.unsqueeze(-2)).sum(-1)
        a12 = torch.cat([r_w.reshape(B, J, 9), t_skin], dim=2)  # (B, J, 12)

        blend_coeffs = coeffs
        if self.has_posedirs:
            pose_feature = (rot[:, 1:] - self.eye3).reshape(B, -1)
            blend_coeffs = torch.cat([coeffs, pose_feature], dim=1)

        def skin(v_template, blend, weights):
            n = v_template.shape[0]
            v = v_template + (blend_coeffs @ blend.T).reshape(B, n, 3)
            tv = weights @ a12  # (B, n, 12)
            # 3x3 times vector elementwise: much faster than n tiny batched matmuls.
            return (tv[..., :9].reshape(B, n, 3, 3) * v.unsqueeze(-2)).sum(-1) + tv[..., 9:] + transl[:, None]

        if keypoints_only:
            vertices = None
            v_sub = skin(self.sub_v_template, self.sub_blend, self.sub_lbs_weights)
        else:
            vertices = skin(self.v_template, self.blend, self.lbs_weights)
            v_sub = vertices[:, self.sub_index]
        joints = joints + transl[:, None]
        keypoints = self.kp_vertex_weights_sub @ v_sub + self.kp_joint_weights @ joints
        if self.has_contour:
            keypoints = torch.cat([keypoints[:, :_CONTOUR_KEYPOINTS.start], self._contour(v_sub, r_w),
                                   keypoints[:, _CONTOUR_KEYPOINTS.stop:]], dim=1)
        top = torch.cat([r_w, joints.unsqueeze(-1)], dim=-1)
        bottom = self.homogeneous_row.expand(B, J, 1, 4)
        return BodyOutput(vertices=vertices, joints=joints, keypoints=keypoints,
                          keypoint_valid=self.keypoint_valid,
                          joint_transforms=torch.cat([top, bottom], dim=-2), local_rotations=rot)

    def _contour(self, v_sub: torch.Tensor, r_world: torch.Tensor) -> torch.Tensor:
        """(B, Nsub, 3) skinned vertices, (B, J, 3, 3) world rotations -> (B, 17, 3) contour points,
        the bin chosen from the neck's yaw exactly as SMPL-X does (degrees, rounded, clamped)."""
        r = r_world[:, _NECK]
        sy = torch.sqrt(r[:, 0, 0] ** 2 + r[:, 1, 0] ** 2)
        half = self.contour_half_bins
        yaw = torch.round(torch.clamp(-torch.atan2(-r[:, 2, 0], sy) * (180.0 / np.pi), max=half)).long()
        bins = torch.where(yaw < 0, torch.where(yaw < -half, torch.full_like(yaw, 2 * half), half - yaw), yaw)
        vids = self.dyn_vids_sub[bins]  # (B, 17, 3)
        bary = self.dyn_bary[bins]  # (B, 17, 3)
        batch_idx = torch.arange(v_sub.shape[0], device=v_sub.device)[:, None, None]
        return (v_sub[batch_idx, vids] * bary.unsqueeze(-1)).sum(dim=2)

    def hand_pca_to_pose(self, side: str, coeffs: torch.Tensor, add_mean: bool = True) -> torch.Tensor:
        """(B, n) hand PCA coefficients of this model's file ('left' | 'right') -> (B, 45) full pose."""
        key = f"hands_components_{side}"
        if key not in self.data.extra:
            raise ValueError(f"body model {self.data.name!r} has no hand PCA components ({key})")
        comps = torch.as_tensor(self.data.extra[key], dtype=coeffs.dtype, device=coeffs.device)
        mean = torch.as_tensor(self.data.extra[f"hands_mean_{side}"], dtype=coeffs.dtype, device=coeffs.device)
        return hand_pca_to_pose(coeffs, comps, mean if add_mean else None)
