"""Compiled (numba) kinematics of the streaming solver: forward kinematics of the keypoints and
their Jacobians with respect to pose and shape.

The torch version of these loops ran thousands of tiny tensor ops per frame (per-op overhead, not
arithmetic, dominated). Each kernel here is one call per frame over all persons; the torch energy
of `streamcap.fitting.solver.evaluate` stays the reference (the paper solver differentiates it with
autograd, and the tests check these kernels' gradients against it).

Parameter layout of a person's vector x (n = 165 + 3 + L): pose axis-angle (55 x 3), translation
(3), coefficients [betas, expression] (L).
"""

from __future__ import annotations

import numba
import numpy as np
import torch

NP = 165  # pose parameters per person (55 joints x 3)


def as_array(x: torch.Tensor) -> np.ndarray:
    """A tensor as the kernels take it: C-contiguous float64 numpy (no copy when it already is)."""
    if x.dtype == torch.float64 and not x.requires_grad and x.is_contiguous():
        return x.numpy()  # the common case, without the detach / conversion calls
    return np.ascontiguousarray(x.detach().numpy(), dtype=np.float64)


@numba.njit(cache=True, nogil=True)
def pose_blocks(q, a, joints, axes, ent_p, ent_j, ent_block, block_joint):
    """q (B, Np, 3) pair points m, a (B, Np) pair weights, joints (B, J, 3) m, axes (B, J, 3, 3)
    G_j Jr(theta_j), entries (Ne,) x3 (pair, ancestor joint, block), block_joint (Nb,) -> (B, Nb, 3, 3)
    blocks d keypoint / d theta_j = -[Y]_x axes_j, Y = sum over the block's entries of q_p - a_p P_j."""
    B = q.shape[0]
    num_blocks = block_joint.shape[0]
    out = np.zeros((B, num_blocks, 3, 3))
    Y = np.zeros((num_blocks, 3))
    for b in range(B):
        Y[:] = 0.0
        for e in range(ent_p.shape[0]):
            p, j, k = ent_p[e], ent_j[e], ent_block[e]
            for c in range(3):
                Y[k, c] += q[b, p, c] - a[b, p] * joints[b, j, c]
        for k in range(num_blocks):
            y0, y1, y2 = Y[k, 0], Y[k, 1], Y[k, 2]
            j = block_joint[k]
            for c in range(3):
                g0, g1, g2 = axes[b, j, 0, c], axes[b, j, 1, c], axes[b, j, 2, c]
                # -[y]_x g = g x y
                out[b, k, 0, c] = g1 * y2 - g2 * y1
                out[b, k, 1, c] = g2 * y0 - g0 * y2
                out[b, k, 2, c] = g0 * y1 - g1 * y0
    return out


@numba.njit(cache=True, nogil=True)
def kinematic_jacobians(pose, rot_world, joints, q, a, parent, joint_offset_dirs, ancestors, ent_p, ent_j, ent_block,
                        block_joint, static_c_dirs, pair_i, pair_k, num_keypoints, contour_vid, contour_coef, sub_dirs,
                        joint_dirs):
    """Analytic Jacobians of one kinematic evaluation (see streamcap.fitting.kinematics).

    pose (B, J, 3) axis-angle; rot_world (B, J, 3, 3); joints (B, J, 3) m; pairs q (B, Np, 3) m,
    a (B, Np) of keypoints pair_k (Np,) on joints pair_i (Np,); parent (J,) (-1: root);
    joint_offset_dirs (J, 3, L) m; ancestors (J, J) ancestor-or-self; entries (Ne,) x3 and
    block_joint (Nb,) (see pose_blocks); static_c_dirs (Ns, 3, L) m of the first Ns pairs; the other
    pairs' (contour) vertex ids contour_vid (B, Np - Ns, 3) and weights contour_coef (B, Np - Ns, 3)
    into sub_dirs (Nsub, 3, L), with joint_dirs (J, 3, L).
    -> axes (B, J, 3, 3) G_j Jr(theta_j), blocks (B, Nb, 3, 3) d keypoint / d theta_j,
    joint_coeff (B, J, 3, L) d joints / d coeffs, keypoint_coeff (B, K, 3, L) d keypoints / d coeffs."""
    B, J = pose.shape[0], pose.shape[1]
    L = joint_offset_dirs.shape[2]
    Np = pair_i.shape[0]
    Ns = static_c_dirs.shape[0]
    axes = np.empty((B, J, 3, 3))
    joint_coeff = np.zeros((B, J, 3, L))
    keypoint_coeff = np.zeros((B, num_keypoints, 3, L))
    off = np.empty((J, 3, L))
    cd = np.empty((3, L))
    jr = np.empty((3, 3))
    for b in range(B):
        for j in range(J):
            # right Jacobian Jr(theta) = (1 - c2 t2) I - c1 [theta]_x + c2 theta theta^T
            t0, t1, t2_ = pose[b, j, 0], pose[b, j, 1], pose[b, j, 2]
            tt = t0 * t0 + t1 * t1 + t2_ * t2_
            if tt < 1e-6:
                c1 = 0.5 - tt / 24.0
                c2 = 1.0 / 6.0 - tt / 120.0
            else:
                th = np.sqrt(tt)
                c1 = (1.0 - np.cos(th)) / tt
                c2 = (th - np.sin(th)) / (tt * th)
            d = 1.0 - c2 * tt
            jr[0, 0] = d + c2 * t0 * t0
            jr[0, 1] = c1 * t2_ + c2 * t0 * t1
            jr[0, 2] = -c1 * t1 + c2 * t0 * t2_
            jr[1, 0] = -c1 * t2_ + c2 * t1 * t0
            jr[1, 1] = d + c2 * t1 * t1
            jr[1, 2] = c1 * t0 + c2 * t1 * t2_
            jr[2, 0] = c1 * t1 + c2 * t2_ * t0
            jr[2, 1] = -c1 * t0 + c2 * t2_ * t1
            jr[2, 2] = d + c2 * t2_ * t2_
            for r in range(3):
                for c in range(3):
                    axes[b, j, r, c] = (rot_world[b, j, r, 0] * jr[0, c] + rot_world[b, j, r, 1] * jr[1, c]
                                        + rot_world[b, j, r, 2] * jr[2, c])
        # each joint's local offset derivative, rotated by its parent's world rotation
        for j in range(J):
            p = parent[j]
            for r in range(3):
                for l in range(L):
                    if p < 0:
                        off[j, r, l] = joint_offset_dirs[j, r, l]
                    else:
                        off[j, r, l] = (rot_world[b, p, r, 0] * joint_offset_dirs[j, 0, l] + rot_world[b, p, r, 1] * joint_offset_dirs[j, 1, l]
                                        + rot_world[b, p, r, 2] * joint_offset_dirs[j, 2, l])
        for i in range(J):
            for j in range(J):
                if ancestors[i, j]:
                    for r in range(3):
                        for l in range(L):
                            joint_coeff[b, i, r, l] += off[j, r, l]
        # keypoints: sum over their pairs of G_i c_dirs_p + a_p d joint_i
        for p in range(Np):
            i = pair_i[p]
            k = pair_k[p]
            if p < Ns:
                for r in range(3):
                    for l in range(L):
                        cd[r, l] = static_c_dirs[p, r, l]
            else:
                pc = p - Ns
                msum = contour_coef[b, pc, 0] + contour_coef[b, pc, 1] + contour_coef[b, pc, 2]
                for r in range(3):
                    for l in range(L):
                        cd[r, l] = -msum * joint_dirs[i, r, l]
                for v in range(3):
                    w = contour_coef[b, pc, v]
                    vid = contour_vid[b, pc, v]
                    for r in range(3):
                        for l in range(L):
                            cd[r, l] += w * sub_dirs[vid, r, l]
            ap = a[b, p]
            for r in range(3):
                for l in range(L):
                    keypoint_coeff[b, k, r, l] += (rot_world[b, i, r, 0] * cd[0, l] + rot_world[b, i, r, 1] * cd[1, l]
                                                   + rot_world[b, i, r, 2] * cd[2, l] + ap * joint_coeff[b, i, r, l])
    blocks = pose_blocks(q, a, joints, axes, ent_p, ent_j, ent_block, block_joint)
    return axes, blocks, joint_coeff, keypoint_coeff


@numba.njit(cache=True, nogil=True)
def keypoint_forward(pose, transl, coeffs, fk_order, parents, j_template, j_dirs_t, sub_v_template, sub_dirs_t,
                     sub_posedirs_t, m_ptr, m_col, m_val, static_m, static_a, pair_i, pair_k, num_keypoints,
                     contour_vid_table, contour_coef_table, neck):
    """The pairs forward pass of streamcap.fitting.kinematics (same numbers as its torch version).

    pose (B, J, 3) axis-angle, transl (B, 3) m, coeffs (B, L); fk_order (J,) parents first, parents
    (J,) (-1: root); j_template (J, 3) m and j_dirs_t (L, J*3) rest joints; sub_v_template (Nsub, 3),
    sub_dirs_t (L, Nsub*3), sub_posedirs_t (P, Nsub*3) (P = 0: no pose blend shapes) the keypoints'
    vertices; static pairs' rows of M in CSR (m_ptr (Ns+1,), m_col, m_val), static_m, static_a (Ns,);
    pair_i, pair_k (Np,); contour tables (bins, Np - Ns, 3) (bins = 0: no dynamic contour) picked by
    the neck joint's yaw.
    -> keypoints (B, K, 3), joints (B, J, 3), rot_world (B, J, 3, 3), rot_local (B, J, 3, 3),
    q (B, Np, 3), a (B, Np), contour bin (B,)."""
    B, J = pose.shape[0], pose.shape[1]
    Ns = static_m.shape[0]
    Np = pair_i.shape[0]
    n_sub = sub_v_template.shape[0]
    rot = np.empty((B, J, 3, 3))
    rot_w = np.empty((B, J, 3, 3))
    joints = np.empty((B, J, 3))
    j_rest = j_template.reshape(1, J * 3) + coeffs @ j_dirs_t  # (B, J*3)
    v = sub_v_template.reshape(1, n_sub * 3) + coeffs @ sub_dirs_t  # (B, Nsub*3)
    for b in range(B):
        for j in range(J):
            # Rodrigues as axis_angle_to_matrix: cos I + a [r]_x + b r r^T, series at small angles
            x, y, z = pose[b, j, 0], pose[b, j, 1], pose[b, j, 2]
            tt = x * x + y * y + z * z
            if tt < 1e-6:
                sa = 1.0 - tt / 6.0
                cb = 0.5 - tt / 24.0
            else:
                th = np.sqrt(tt)
                sa = np.sin(th) / th
                cb = (1.0 - np.cos(th)) / tt
            c = 1.0 - cb * tt
            rot[b, j, 0, 0] = c + cb * x * x
            rot[b, j, 0, 1] = -sa * z + cb * x * y
            rot[b, j, 0, 2] = sa * y + cb * x * z
            rot[b, j, 1, 0] = sa * z + cb * y * x
            rot[b, j, 1, 1] = c + cb * y * y
            rot[b, j, 1, 2] = -sa * x + cb * y * z
            rot[b, j, 2, 0] = -sa * y + cb * z * x
            rot[b, j, 2, 1] = sa * x + cb * z * y
            rot[b, j, 2, 2] = c + cb * z * z
        for j in fk_order:
            p = parents[j]
            if p < 0:
                for r in range(3):
                    joints[b, j, r] = j_rest[b, 3 * j + r]
                    for cc in range(3):
                        rot_w[b, j, r, cc] = rot[b, j, r, cc]
                continue
            for r in range(3):
                acc = joints[b, p, r]
                for cc in range(3):
                    acc += rot_w[b, p, r, cc] * (j_rest[b, 3 * j + cc] - j_rest[b, 3 * p + cc])
                joints[b, j, r] = acc
                for cc in range(3):
                    rot_w[b, j, r, cc] = (rot_w[b, p, r, 0] * rot[b, j, 0, cc] + rot_w[b, p, r, 1] * rot[b, j, 1, cc]
                                          + rot_w[b, p, r, 2] * rot[b, j, 2, cc])
        for j in range(J):
            for r in range(3):
                joints[b, j, r] += transl[b, r]
    if sub_posedirs_t.shape[0] > 0:  # pose blend shapes from the non-root joints' (R - I)
        feat = np.empty((B, (J - 1) * 9))
        for b in range(B):
            for j in range(1, J):
                for r in range(3):
                    for cc in range(3):
                        feat[b, (j - 1) * 9 + 3 * r + cc] = rot[b, j, r, cc] - (1.0 if r == cc else 0.0)
        v = v + feat @ sub_posedirs_t
    bins = np.zeros(B, dtype=np.int64)
    half = (contour_vid_table.shape[0] - 1) // 2
    a = np.empty((B, Np))
    q = np.empty((B, Np, 3))
    keypoints = np.zeros((B, num_keypoints, 3))
    cvec = np.empty(3)
    for b in range(B):
        if contour_vid_table.shape[0] > 0:  # the dynamic contour bin from the neck's yaw (BodyModel._contour)
            sy = np.sqrt(rot_w[b, neck, 0, 0] ** 2 + rot_w[b, neck, 1, 0] ** 2)
            yaw = int(round(min(-np.arctan2(-rot_w[b, neck, 2, 0], sy) * (180.0 / np.pi), float(half))))
            bins[b] = (2 * half if yaw < -half else half - yaw) if yaw < 0 else yaw
        for p in range(Np):
            i = pair_i[p]
            if p < Ns:
                for r in range(3):
                    acc = 0.0
                    for e in range(m_ptr[p], m_ptr[p + 1]):
                        acc += m_val[e] * v[b, 3 * m_col[e] + r]
                    cvec[r] = acc - static_m[p] * j_rest[b, 3 * i + r]
                a[b, p] = static_a[p]
            else:
                pc = p - Ns
                msum = 0.0
                for r in range(3):
                    cvec[r] = 0.0
                for u in range(3):
                    w = contour_coef_table[bins[b], pc, u]
                    vid = contour_vid_table[bins[b], pc, u]
                    msum += w
                    for r in range(3):
                        cvec[r] += w * v[b, 3 * vid + r]
                for r in range(3):
                    cvec[r] -= msum * j_rest[b, 3 * i + r]
                a[b, p] = msum
            k = pair_k[p]
            for r in range(3):
                qr = (rot_w[b, i, r, 0] * cvec[0] + rot_w[b, i, r, 1] * cvec[1] + rot_w[b, i, r, 2] * cvec[2]
                      + a[b, p] * joints[b, i, r])
                q[b, p, r] = qr
                keypoints[b, k, r] += qr
    return keypoints, joints, rot_w, rot, q, a, bins
