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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from streamcap.body.model import BodyModel, pointer_jumping_ancestors
from streamcap.body.rotations import axis_angle_to_matrix, skew
from streamcap.body.skeleton import NUM_JOINTS
from streamcap.keypoints import wholebody135

_NECK = 12
_CONTOUR = wholebody135.FACE.start  # the 17 dynamic contour points are face points 0..16
_SMALL_ANGLE_SQ = 1e-6


def so3_right_jacobian(theta: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle -> (..., 3, 3) right Jacobian Jr: exp(theta + d) ~= exp(theta) exp(Jr d)."""
    t2 = (theta * theta).sum(-1, keepdim=True).unsqueeze(-1)
    small = t2 < _SMALL_ANGLE_SQ
    t2s = torch.where(small, torch.ones_like(t2), t2)
    t = torch.sqrt(t2s)
    a = torch.where(small, 0.5 - t2 / 24.0, (1.0 - torch.cos(t)) / t2s)
    b = torch.where(small, 1.0 / 6.0 - t2 / 120.0, (t - torch.sin(t)) / (t2s * t))
    # [theta]_x^2 = theta theta^T - |theta|^2 I: elementwise, no tiny batched matmul
    eye = torch.eye(3, dtype=theta.dtype, device=theta.device)
    return (1.0 - b * t2) * eye - a * skew(theta) + b * (theta.unsqueeze(-1) * theta.unsqueeze(-2))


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
    world_axes: torch.Tensor | None = None  # G_j Jr(theta_j), filled by KeypointKinematics.world_axes


class KeypointKinematics:
    """Pairs representation of a `BodyModel`'s keypoints (see module docstring), in `dtype`.

    forward(pose (B,J,3), transl (B,3), coeffs (B,L)) -> KinematicState;
    pose_jacobian(state, pose) -> (B, 135, 3, J, 3); coeff_jacobian(state) -> (B, 135, 3, L);
    joint_pose_jacobian(state, pose, points (B,N,3), joint_idx (N,)) for points attached to joints."""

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
        self.ancestors = anc
        self.anc_t = t(anc)

        dirs = np.concatenate([data.shapedirs, data.exprdirs], axis=2)  # (V, 3, L)
        L = dirs.shape[2]
        j_reg = np.asarray(data.J_regressor, dtype=np.float64)
        self.j_template = t(j_reg @ data.v_template)
        jd = np.einsum("jv,vkl->jkl", j_reg, dirs)  # (J, 3, L)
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
        self.sub_dirs = t(dirs[sub])  # (Nsub, 3, L)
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
        pk, pi, rows, jw = [], [], [], []
        for k in np.flatnonzero(static_rows):
            mv = kvw[k][:, None] * lbs  # (Nsub, J)
            for i in range(J):
                if np.any(mv[:, i] != 0) or kjw[k, i] != 0:
                    pk.append(k)
                    pi.append(i)
                    rows.append(mv[:, i])
                    jw.append(kjw[k, i])
        M = np.array(rows).reshape(len(rows), n_sub)
        self.static_M = t(M)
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
        self.ent_p = torch.as_tensor(ent_p)
        self.ent_j = torch.as_tensor(ent_j)
        self.ent_block = torch.as_tensor(inv)
        self.block_k = torch.as_tensor(uniq // J)
        self.block_j = torch.as_tensor(uniq % J)
        # local joint offsets' shape derivative: d(J_i^rest - J_parent^rest)/d coeffs (J, 3, L)
        jd = t(jd)
        self.joint_offset_dirs = jd - jd[self.parent_or_self] * (1.0 - self.root_mask[0, :, :, None])
        self.joint_dirs = jd
        # static pairs' c_p shape derivative: M_p @ sub_dirs - m_p * jd_i  (Np_s, 3, L)
        self.static_c_dirs = torch.einsum("pv,vcl->pcl", self.static_M, self.sub_dirs) - self.static_m[:, None, None] * jd[self.pair_i[:n_static]]
        self.keypoint_valid = torch.as_tensor(np.asarray(data.keypoint_valid, dtype=bool))
        self._entries_cache: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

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
        """pose (B, J, 3) axis-angle, transl (B, 3), coeffs (B, L) [betas, expression] -> KinematicState."""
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
        return KinematicState(kp, joints, r_w, rot, q, a, coef, vid)

    def _contour_pairs(self, r_world: torch.Tensor):
        """The dynamic contour bin from the neck's yaw (as BodyModel._contour) -> (vid, coef) (B, Npc, 3)."""
        r = r_world[:, _NECK]
        sy = torch.sqrt(r[:, 0, 0] ** 2 + r[:, 1, 0] ** 2)
        half = self.contour_half_bins
        yaw = torch.round(torch.clamp(-torch.atan2(-r[:, 2, 0], sy) * (180.0 / np.pi), max=half)).long()
        bins = torch.where(yaw < 0, torch.where(yaw < -half, torch.full_like(yaw, 2 * half), half - yaw), yaw)
        return self.contour_vid_table[bins], self.contour_coef_table[bins]

    # ------------------------------------------------------------------ Jacobians
    def pose_jacobian_blocks(self, s: KinematicState, pose: torch.Tensor) -> torch.Tensor:
        """-> (B, Nb, 3, 3): the nonzero blocks d keypoint_{block_k} / d theta_{block_j}."""
        B = pose.shape[0]
        y = s.q[:, self.ent_p] - s.a[:, self.ent_p].unsqueeze(-1) * s.joints[:, self.ent_j]
        Y = torch.zeros(B, len(self.block_k), 3, dtype=y.dtype).index_add_(1, self.ent_block, y)
        return -skew(Y) @ self.world_axes(s, pose)[:, self.block_j]

    @staticmethod
    def world_axes(s: KinematicState, pose: torch.Tensor) -> torch.Tensor:
        """-> (B, J, 3, 3) G_j Jr(theta_j): world rotation axis per unit axis-angle change (cached on s)."""
        if s.world_axes is None:
            s.world_axes = s.rot_world @ so3_right_jacobian(pose)
        return s.world_axes

    def pose_jacobian(self, s: KinematicState, pose: torch.Tensor) -> torch.Tensor:
        """-> (B, 135, 3, J, 3): d keypoints / d axis-angle pose (dense)."""
        B = pose.shape[0]
        blocks = self.pose_jacobian_blocks(s, pose)
        out = torch.zeros(B, 135, NUM_JOINTS, 3, 3, dtype=blocks.dtype)
        out[:, self.block_k, self.block_j] = blocks
        return out.permute(0, 1, 3, 2, 4)

    def coeff_jacobian(self, s: KinematicState) -> torch.Tensor:
        """-> (B, 135, 3, L): d keypoints / d [betas, expression] (exact: keypoints are linear in them)."""
        B = s.joints.shape[0]
        pi = self.pair_i
        ns = self.n_static
        d_joints = self.joint_coeff_jacobian(s)
        c_dirs = self.static_c_dirs.expand(B, -1, -1, -1)
        if self.has_contour:
            vd = self.sub_dirs[s.contour_vid]  # (B, Npc, 3, 3, L)
            cd = (s.contour_coef[..., None, None] * vd).sum(2) - s.contour_coef.sum(-1)[..., None, None] * self.joint_dirs[pi[ns:]]
            c_dirs = torch.cat([c_dirs, cd], dim=1)
        dq = s.rot_world[:, pi] @ c_dirs + s.a[..., None, None] * d_joints[:, pi]
        return torch.zeros(B, 135, 3, self.num_coeffs, dtype=dq.dtype).index_add_(1, self.pair_k, dq)

    def joint_coeff_jacobian(self, s: KinematicState) -> torch.Tensor:
        """-> (B, J, 3, L): d joint positions / d coeffs (each local offset's derivative rotated by
        the parent's world rotation, summed down the chain)."""
        r_par = torch.where(self.root_mask[..., None].bool(), torch.eye(3, dtype=s.rot_world.dtype),
                            s.rot_world[:, self.parent_or_self])
        return torch.einsum("ij,bjcl->bicl", self.anc_t, r_par @ self.joint_offset_dirs)

    def joint_pose_jacobian(self, s: KinematicState, pose: torch.Tensor, points: torch.Tensor,
                            joint_idx: torch.Tensor) -> torch.Tensor:
        """points (B, N, 3) rigidly attached to joints joint_idx (N,) -> (B, N, 3, J, 3) d points / d pose."""
        B, N = points.shape[:2]
        ent_n, ent_j = self._ancestor_entries(joint_idx)
        # only (point, ancestor joint) entries are nonzero: compute those, scatter into the dense layout
        rel = points[:, ent_n] - s.joints[:, ent_j]  # (B, Ne, 3)
        gj = self.world_axes(s, pose)
        jac = points.new_zeros(B, N, NUM_JOINTS, 3, 3)
        jac[:, ent_n, ent_j] = -skew(rel) @ gj[:, ent_j]
        return jac.permute(0, 1, 3, 2, 4)

    def _ancestor_entries(self, joint_idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N,) joints -> (point index, ancestor-or-self joint) pairs (Ne,) each, cached per index set."""
        key = tuple(joint_idx.tolist())
        hit = self._entries_cache.get(key)
        if hit is None:
            with torch.inference_mode(False):  # plain tensors: autograd may save them later
                hit = tuple(torch.nonzero(self.anc_t[joint_idx] > 0).unbind(1))
            self._entries_cache[key] = hit
        return hit
