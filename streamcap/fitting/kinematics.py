"""Keypoint kinematics with analytic Jacobians: the fitter's fast forward pass.

Every `wholebody135` keypoint of a `BodyModel` is a sum of points rigidly attached to joints:

    keypoint_k = sum over pairs p = (k, i):  G_i c_p + a_p P_i

where G_i / P_i are joint i's world rotation / position, c_p = M_p @ v_tilde - m_p J_i^rest (M_p the
keypoint's vertex weights times the vertices' skinning weight on joint i, v_tilde the shape- and
pose-blended rest vertices, m_p = sum M_p) and a_p = m_p plus the keypoint's own weight on joint i.
This is exactly the model's keypoints-only LBS (same numbers to float rounding) but it also gives,
in closed form, how a keypoint moves when an ancestor's rotation or the shape coefficients change:

    d keypoint_k / d theta_j = -[Y_kj]_x G_j Jr(theta_j),   Y_kj = sum_{p in k, i_p under j} (G_i c_p + a_p P_i - a_p P_j)

(theta_j the joint's axis-angle, Jr the SO(3) right Jacobian), and d/d coeffs through the shape
blend and the joints' rest positions (keypoints are linear in [betas, expression] at fixed pose).
The Jacobian ignores the pose-blend shapes' own derivative (a Gauss-Newton approximation; the
residuals themselves include them).

`forward` runs torch ops when autograd records (the paper solver differentiates through it) and
otherwise one compiled kernel with the same numbers; the Jacobians are one compiled kernel
(`streamcap.fitting.kinematics_kernels`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from streamcap.body.model import BodyModel, pointer_jumping_ancestors
from streamcap.body.rotations import axis_angle_to_matrix
from streamcap.body.skeleton import NUM_JOINTS
from streamcap.fitting.kinematics_kernels import as_array, keypoint_forward, kinematic_jacobians
from streamcap.keypoints import wholebody135

_NECK = 12
_CONTOUR = wholebody135.FACE.start  # the 17 dynamic contour points are face points 0..16


@dataclass
class KinematicState:
    """One evaluation: keypoints (B, 135, 3); joints (B, J, 3) world; rot_world (B, J, 3, 3);
    rot_local (B, J, 3, 3); pair points q (B, Np, 3) and weights a (B, Np); contour pair
    coefficients for this evaluation (for the coefficient Jacobian)."""

    keypoints: torch.Tensor
    joints: torch.Tensor
    rot_world: torch.Tensor
    rot_local: torch.Tensor
    q: torch.Tensor
    a: torch.Tensor
    contour_coef: torch.Tensor | None
    contour_vid: torch.Tensor | None
    pose: torch.Tensor | None = None  # (B, J, 3) the axis-angle pose it was posed with
    jacobians: "KinematicJacobians | None" = None  # filled by KeypointKinematics.jacobians


@dataclass
class KinematicJacobians:
    """Analytic Jacobians at one KinematicState, float64 numpy (not differentiable): axes (B, J, 3, 3)
    G_j Jr(theta_j), the world rotation axes per unit axis-angle change; pose_blocks (B, Nb, 3, 3)
    d keypoint_{block_k} / d theta_{block_j}; joint_coeff (B, J, 3, L) d joints / d coeffs;
    keypoint_coeff (B, 135, 3, L) d keypoints / d coeffs."""

    axes: np.ndarray
    pose_blocks: np.ndarray
    joint_coeff: np.ndarray
    keypoint_coeff: np.ndarray


class KeypointKinematics:
    """Pairs representation of a `BodyModel`'s keypoints (see module docstring), in `dtype`.

    forward(pose (B,J,3), transl (B,3), coeffs (B,L)) -> KinematicState;
    jacobians(state) -> KinematicJacobians (one compiled kernel); pose_jacobian(state) -> (B, 135, 3, J, 3)
    and coeff_jacobian(state) -> (B, 135, 3, L) as dense tensors."""

    def __init__(self, model: BodyModel, dtype: torch.dtype = torch.float64):
        self.dtype = dtype
        data = model.data
        t = lambda x: torch.as_tensor(np.ascontiguousarray(x), dtype=dtype)  # noqa: E731
        J = NUM_JOINTS
        parents = np.asarray(data.parents, dtype=np.int64)
        self.parent_or_self = torch.as_tensor(np.where(parents < 0, 0, parents))
        self.root_mask = t((parents < 0).astype(np.float64)[None, :, None])
        self.fk_steps = [torch.as_tensor(a) for a in pointer_jumping_ancestors(parents)]
        # ancestor-or-self matrix: anc[i, j] = 1 if j is i or an ancestor of i
        anc = np.zeros((J, J))
        for i in range(J):
            j = i
            while j >= 0:
                anc[i, j] = 1.0
                j = parents[j]
        self.ancestors = anc > 0
        self.parents = parents

        dirs = np.concatenate([data.shapedirs, data.exprdirs], axis=2)  # (V, 3, L)
        L = dirs.shape[2]
        j_reg = np.asarray(data.J_regressor, dtype=np.float64)
        self.j_template = t(j_reg @ data.v_template)
        jd = (j_reg @ dirs.reshape(-1, 3 * L)).reshape(J, 3, L)  # (J, 3, L); a BLAS product (einsum: 0.05 s)
        self.j_dirs_t = t(jd.reshape(J * 3, L).T)  # (L, J*3)
        self.num_coeffs = L
        self.num_betas = data.num_betas
        kvw = np.asarray(data.keypoint_vertex_weights, dtype=np.float64)
        kjw = np.asarray(data.keypoint_joint_weights, dtype=np.float64)
        self.has_contour = data.dynamic_lmk_faces_idx is not None
        sub = np.flatnonzero(np.any(kvw != 0, axis=0))
        if self.has_contour:
            dyn_full = np.asarray(data.faces, dtype=np.int64)[np.asarray(data.dynamic_lmk_faces_idx, dtype=np.int64)]
            sub = np.union1d(sub, dyn_full.ravel())
        pos_in_sub = np.full(data.num_vertices, -1, dtype=np.int64)
        pos_in_sub[sub] = np.arange(len(sub))
        n_sub = len(sub)
        self.sub_v_template = t(data.v_template[sub])
        self.sub_dirs_t = t(dirs[sub].reshape(n_sub * 3, L).T)  # (L, Nsub*3)
        self.has_posedirs = data.posedirs is not None
        if self.has_posedirs:
            rows = (sub[:, None] * 3 + np.arange(3)).ravel()
            self.sub_posedirs_t = t(np.asarray(data.posedirs)[:, rows])  # (P, Nsub*3)
        lbs = np.asarray(data.lbs_weights, dtype=np.float64)[sub]  # (Nsub, J)
        kvw = kvw[:, sub]
        K = kvw.shape[0]
        static_rows = np.ones(K, dtype=bool)
        if self.has_contour:
            static_rows[_CONTOUR:_CONTOUR + 17] = False

        # static pairs (k, i): vertex part M_p (Np, Nsub) and joint weight
        static_k = np.flatnonzero(static_rows)
        mv = kvw[static_k][:, None, :] * lbs.T[None]  # (K static, J, Nsub)
        pair_k, pair_i = np.nonzero(np.any(mv != 0, axis=2) | (kjw[static_k] != 0))  # sorted by k, then joint
        M = mv[pair_k, pair_i].reshape(len(pair_k), n_sub)
        pk, pi, jw = static_k[pair_k].tolist(), pair_i.tolist(), kjw[static_k[pair_k], pair_i].tolist()
        self.static_M = t(M)
        nz = M != 0
        self.static_M_csr = (np.concatenate([[0], np.cumsum(nz.sum(1))]).astype(np.int64), np.nonzero(nz)[1].astype(np.int64),
                             M[nz].astype(np.float64))
        self.static_m = t(M.sum(1))
        self.static_a = t(M.sum(1) + np.array(jw))
        n_static = len(pk)

        if self.has_contour:
            vid = pos_in_sub[dyn_full]  # (bins, 17, 3)
            bary = np.asarray(data.dynamic_lmk_bary_coords, dtype=np.float64)  # (bins, 17, 3)
            self.contour_half_bins = (vid.shape[0] - 1) // 2
            ck, ci = [], []
            for s in range(17):
                joints_s = np.flatnonzero(np.any(lbs[vid[:, s].ravel()] != 0, axis=0))
                for i in joints_s:
                    ck.append(_CONTOUR + s)
                    ci.append(int(i))
            slot = np.array(ck) - _CONTOUR
            ci_a = np.array(ci)
            # per bin and contour pair: the 3 vertices and their coefficient bary * lbs weight
            self.contour_vid_table = torch.as_tensor(vid[:, slot])  # (bins, Npc, 3)
            self.contour_coef_table = t(bary[:, slot] * lbs[vid[:, slot], ci_a[None, :, None]])
            pk += ck
            pi += ci
        self.n_static = n_static
        self.pair_k = torch.as_tensor(np.array(pk, dtype=np.int64))
        self.pair_i = torch.as_tensor(np.array(pi, dtype=np.int64))
        self.num_pairs = len(pk)

        # entries (pair p, ancestor j of i_p) grouped into (k, j) Jacobian blocks
        ent_p, ent_j = np.nonzero(anc[np.array(pi)])  # (Ne,)
        blocks = np.array(pk)[ent_p] * J + ent_j
        uniq, inv = np.unique(blocks, return_inverse=True)
        self.block_k = torch.as_tensor(uniq // J)
        self.block_j = torch.as_tensor(uniq % J)
        # the same as numpy arrays for the compiled kernels; keypoint k's blocks (sorted by k, then
        # joint) are block_ptr[k]:block_ptr[k + 1]
        self.kernel_entries = (ent_p.astype(np.int64), ent_j.astype(np.int64), inv.astype(np.int64).ravel(),
                               (uniq % J).astype(np.int64))
        self.block_ptr = np.searchsorted(uniq // J, np.arange(K + 1)).astype(np.int64)
        # local joint offsets' shape derivative: d(J_i^rest - J_parent^rest)/d coeffs (J, 3, L)
        self.joint_offset_dirs = np.ascontiguousarray(jd - jd[np.where(parents < 0, 0, parents)] * (parents >= 0)[:, None, None])
        self.joint_dirs = np.ascontiguousarray(jd)
        # static pairs' c_p shape derivative: M_p @ sub_dirs - m_p * jd_i  (Np_s, 3, L)
        self.static_c_dirs = np.ascontiguousarray((M @ dirs[sub].reshape(n_sub, 3 * L)).reshape(-1, 3, L)
                                                  - M.sum(1)[:, None, None] * jd[np.array(pi[:n_static], dtype=np.int64)])
        self.sub_dirs = np.ascontiguousarray(dirs[sub], dtype=np.float64)  # (Nsub, 3, L)
        self.pair_i_np = np.array(pi, dtype=np.int64)
        self.pair_k_np = np.array(pk, dtype=np.int64)
        self.keypoint_valid = torch.as_tensor(np.asarray(data.keypoint_valid, dtype=bool))
        # the compiled forward pass's constants (float64 numpy)
        order, seen = [], set()
        while len(order) < J:  # parents before children
            for j in range(J):
                if j not in seen and (parents[j] < 0 or parents[j] in seen):
                    order.append(j)
                    seen.add(j)
        f64 = lambda x: np.ascontiguousarray(x, dtype=np.float64)  # noqa: E731
        no_contour = np.zeros((0, len(pk) - n_static, 3))
        self._kernel_forward_args = (
            np.array(order, dtype=np.int64), parents, f64(j_reg @ data.v_template), f64(jd.reshape(J * 3, L).T),
            f64(data.v_template[sub]), f64(dirs[sub].reshape(n_sub * 3, L).T))
        self._kernel_posedirs = f64(self.sub_posedirs_t.numpy()) if self.has_posedirs else np.zeros((0, n_sub * 3))
        self._kernel_pair_args = (
            *self.static_M_csr, f64(M.sum(1)), f64(M.sum(1) + np.array(jw)), self.pair_i_np, self.pair_k_np,
            wholebody135.NUM_KEYPOINTS,
            self.contour_vid_table.numpy().astype(np.int64) if self.has_contour else no_contour.astype(np.int64),
            f64(self.contour_coef_table.numpy()) if self.has_contour else no_contour, _NECK)

    # ------------------------------------------------------------------ forward
    def rest_joints(self, coeffs: torch.Tensor) -> torch.Tensor:
        """coeffs (B, L) -> (B, J, 3) rest joint positions."""
        return self.j_template + (coeffs @ self.j_dirs_t).reshape(coeffs.shape[0], NUM_JOINTS, 3)

    def forward_kinematics(self, rot: torch.Tensor, j_rest: torch.Tensor, transl: torch.Tensor):
        """rot (B,J,3,3) local, j_rest (B,J,3), transl (B,3) -> (rot_world (B,J,3,3), joints (B,J,3))."""
        B = rot.shape[0]
        t_local = j_rest - j_rest[:, self.parent_or_self] * (1.0 - self.root_mask)
        eye = torch.eye(3, dtype=rot.dtype).expand(B, 1, 3, 3)
        r_w = torch.cat([rot, eye], dim=1)
        t_w = torch.cat([t_local, t_local.new_zeros(B, 1, 3)], dim=1)
        for anc in self.fk_steps:
            r_a = r_w[:, anc]
            t_w = (r_a @ t_w.unsqueeze(-1)).squeeze(-1) + t_w[:, anc]
            r_w = r_a @ r_w
        return r_w[:, :NUM_JOINTS], t_w[:, :NUM_JOINTS] + transl[:, None]

    def forward(self, pose: torch.Tensor, transl: torch.Tensor, coeffs: torch.Tensor) -> KinematicState:
        """pose (B, J, 3) axis-angle, transl (B, 3), coeffs (B, L) [betas, expression] -> KinematicState.
        Differentiable (torch ops) when autograd records and an input requires grad; else the
        compiled kernel (same numbers, a fraction of the time: the streaming solver's path)."""
        if not (torch.is_grad_enabled() and (pose.requires_grad or transl.requires_grad or coeffs.requires_grad)):
            return self._forward_compiled(pose, transl, coeffs)
        B = pose.shape[0]
        rot = axis_angle_to_matrix(pose)
        j_rest = self.rest_joints(coeffs)
        r_w, joints = self.forward_kinematics(rot, j_rest, transl)
        v = self.sub_v_template + (coeffs @ self.sub_dirs_t).reshape(B, -1, 3)
        if self.has_posedirs:
            feat = (rot[:, 1:] - torch.eye(3, dtype=rot.dtype)).reshape(B, -1)
            v = v + (feat @ self.sub_posedirs_t).reshape(B, -1, 3)
        ns = self.n_static
        pi = self.pair_i
        # one (Np, Nsub) x (Nsub, B*3) product rather than B tiny batched ones
        mv = (self.static_M @ v.permute(1, 0, 2).reshape(v.shape[1], -1)).reshape(ns, B, 3).transpose(0, 1)
        c_static = mv - self.static_m[:, None] * j_rest[:, pi[:ns]]
        a = self.static_a.expand(B, ns)
        coef = vid = None
        if self.has_contour:
            vid, coef = self._contour_pairs(r_w)
            bidx = torch.arange(B)[:, None, None]
            m_c = coef.sum(-1)  # (B, Npc)
            c_contour = (coef.unsqueeze(-1) * v[bidx, vid]).sum(2) - m_c.unsqueeze(-1) * j_rest[:, pi[ns:]]
            c = torch.cat([c_static, c_contour], dim=1)
            a = torch.cat([a, m_c], dim=1)
        else:
            c = c_static
        q = (r_w[:, pi] @ c.unsqueeze(-1)).squeeze(-1) + a.unsqueeze(-1) * joints[:, pi]
        kp = torch.zeros(B, 135, 3, dtype=q.dtype).index_add_(1, self.pair_k, q)
        return KinematicState(kp, joints, r_w, rot, q, a, coef, vid, pose)

    def _forward_compiled(self, pose: torch.Tensor, transl: torch.Tensor, coeffs: torch.Tensor) -> KinematicState:
        kp, joints, r_w, rot, q, a, bins = (keypoint_forward(
            as_array(pose), as_array(transl), as_array(coeffs), *self._kernel_forward_args,
            self._kernel_posedirs if self.has_posedirs else self._kernel_posedirs[:0], *self._kernel_pair_args))
        kp, joints, r_w, rot, q, a = (torch.from_numpy(x) for x in (kp, joints, r_w, rot, q, a))
        if self.dtype != torch.float64:
            kp, joints, r_w, rot, q, a = (x.to(self.dtype) for x in (kp, joints, r_w, rot, q, a))
        coef = vid = None
        if self.has_contour:  # the tables indexed in numpy (a torch gather costs several times more)
            vid = torch.from_numpy(self._kernel_pair_args[-3][bins])
            coef = torch.from_numpy(self._kernel_pair_args[-2][bins]).to(self.dtype)
        return KinematicState(kp, joints, r_w, rot, q, a, coef, vid, pose)

    def _contour_pairs(self, r_world: torch.Tensor):
        """The dynamic contour bin from the neck's yaw (as BodyModel._contour) -> (vid, coef) (B, Npc, 3)."""
        r = r_world[:, _NECK]
        sy = torch.sqrt(r[:, 0, 0] ** 2 + r[:, 1, 0] ** 2)
        half = self.contour_half_bins
        yaw = torch.round(torch.clamp(-torch.atan2(-r[:, 2, 0], sy) * (180.0 / np.pi), max=half)).long()
        bins = torch.where(yaw < 0, torch.where(yaw < -half, torch.full_like(yaw, 2 * half), half - yaw), yaw)
        return self.contour_vid_table[bins], self.contour_coef_table[bins]

    # ------------------------------------------------------------------ Jacobians
    def jacobians(self, s: KinematicState) -> KinematicJacobians:
        """The analytic Jacobians at s (one compiled kernel; cached on s)."""
        if s.jacobians is None:
            B = s.joints.shape[0]
            if self.has_contour:
                vid, coef = np.ascontiguousarray(s.contour_vid.numpy(), dtype=np.int64), as_array(s.contour_coef)
            else:
                vid, coef = np.zeros((B, 0, 3), dtype=np.int64), np.zeros((B, 0, 3))
            s.jacobians = KinematicJacobians(*kinematic_jacobians(
                as_array(s.pose), as_array(s.rot_world), as_array(s.joints), as_array(s.q), as_array(s.a), self.parents,
                self.joint_offset_dirs, self.ancestors, *self.kernel_entries, self.static_c_dirs, self.pair_i_np,
                self.pair_k_np, wholebody135.NUM_KEYPOINTS, vid, coef, self.sub_dirs, self.joint_dirs))
        return s.jacobians

    def pose_jacobian(self, s: KinematicState) -> torch.Tensor:
        """-> (B, 135, 3, J, 3): d keypoints / d axis-angle pose (dense)."""
        B = s.joints.shape[0]
        blocks = torch.from_numpy(self.jacobians(s).pose_blocks)
        out = torch.zeros(B, 135, NUM_JOINTS, 3, 3, dtype=blocks.dtype)
        out[:, self.block_k, self.block_j] = blocks
        return out.permute(0, 1, 3, 2, 4)

    def coeff_jacobian(self, s: KinematicState) -> torch.Tensor:
        """-> (B, 135, 3, L): d keypoints / d [betas, expression] (exact: keypoints are linear in them)."""
        return torch.from_numpy(self.jacobians(s).keypoint_coeff)
