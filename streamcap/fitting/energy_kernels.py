"""Compiled (numba) kernels of the streaming solver's Gauss-Newton system.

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

from streamcap.fitting.projection import MIN_DEPTH

NP = 165  # pose parameters per person (55 joints x 3)


def as_array(x: torch.Tensor) -> np.ndarray:
    """A tensor as the kernels take it: C-contiguous float64 numpy (no copy when it already is)."""
    if x.dtype == torch.float64 and not x.requires_grad and x.is_contiguous():
        return x.numpy()  # the common case, without the detach / conversion calls
    return np.ascontiguousarray(x.detach().numpy(), dtype=np.float64)


@numba.njit(cache=True)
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


@numba.njit(cache=True, inline="always")  # inlined into the per-view loops: ~3x faster than a call there
def _project_point(X, R, t, K, dist, jac):
    """X (3,) world m, one camera R (3,3) t (3,) K (3,3) dist (5,) OpenCV -> (u, v, ok); fills jac
    (2, 3) d (u, v) / d X px/m when ok (in front of the camera)."""
    x0 = R[0, 0] * X[0] + R[0, 1] * X[1] + R[0, 2] * X[2] + t[0]
    x1 = R[1, 0] * X[0] + R[1, 1] * X[1] + R[1, 2] * X[2] + t[1]
    z = R[2, 0] * X[0] + R[2, 1] * X[1] + R[2, 2] * X[2] + t[2]
    if not z > MIN_DEPTH:
        return 0.0, 0.0, False
    iz = 1.0 / z
    x = x0 * iz
    y = x1 * iz
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    fx, fy, sk, cx, cy = K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2]
    dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
    j00 = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
    j01 = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
    j11 = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
    a00 = fx * j00 + sk * j01
    a01 = fx * j01 + sk * j11
    a10 = fy * j01
    a11 = fy * j11
    for c in range(3):
        dx = (R[0, c] - x * R[2, c]) * iz
        dy = (R[1, c] - y * R[2, c]) * iz
        jac[0, c] = a00 * dx + a01 * dy
        jac[1, c] = a10 * dx + a11 * dy
    return fx * xd + sk * yd + cx, fy * yd + cy, True


@numba.njit(cache=True)
def data_system(keypoints, blocks, jcoef, kp_block_ptr, block_joint, cam_R, cam_t, cam_K, cam_dist, observed,
                target3d, weight, sigma, coeff_start, with_system, energy, A, g):
    """The data term (Eq. 9, Geman-McClure, sigma px; or with target3d (B, K, 4) non-empty its 3D
    version, sigma m) and its Gauss-Newton normal equations, robust weights by IRLS.

    keypoints (B, K, 3) m; blocks (B, Nb, 3, 3) pose Jacobian blocks, keypoint k's are
    kp_block_ptr[k]:kp_block_ptr[k+1] (joints block_joint, ascending); jcoef (B, K, 3, L) d keypoint
    / d coeffs; cameras (V,3,3), (V,3), (V,3,3), (V,5); observed (B, V, K, 3) px + confidence;
    weight (K,) gamma times model validity; coeff_start (B,): the first coefficient each person's
    system has (S: betas held fixed, their rows left zero). Writes energy (B,); with_system adds
    J^T H J to A (B, n, n) and the gradient to g (B, n)."""
    B, K = keypoints.shape[0], keypoints.shape[1]
    L = jcoef.shape[3]
    mode3d = target3d.shape[0] > 0
    V = cam_R.shape[0]
    s2 = sigma * sigma
    max_cols = 3 * 55 + 3 + L
    cols = np.zeros(max_cols, dtype=np.int64)
    Jk = np.zeros((3, max_cols))
    T = np.zeros((max_cols, 3))  # H Jk, transposed
    ju = np.zeros((2, 3))
    H = np.zeros((3, 3))
    gk = np.zeros(3)
    for b in range(B):
        e_b = 0.0
        for k in range(K):
            wk = weight[k]
            if wk == 0.0:
                continue
            X = keypoints[b, k]
            H[:] = 0.0
            gk[:] = 0.0
            any_w = False
            if mode3d:
                w = target3d[b, k, 3] * wk
                if w == 0.0:
                    continue
                r0 = X[0] - target3d[b, k, 0]
                r1 = X[1] - target3d[b, k, 1]
                r2 = X[2] - target3d[b, k, 2]
                sq = r0 * r0 + r1 * r1 + r2 * r2
                e_b += w * sq / (s2 + sq)
                W = 2.0 * w * s2 / ((s2 + sq) * (s2 + sq))
                H[0, 0] = W
                H[1, 1] = W
                H[2, 2] = W
                gk[0] = W * r0
                gk[1] = W * r1
                gk[2] = W * r2
                any_w = True
            else:
                for v in range(V):
                    w = observed[b, v, k, 2] * wk
                    if w == 0.0:
                        continue
                    u_, v_, ok = _project_point(X, cam_R[v], cam_t[v], cam_K[v], cam_dist[v], ju)
                    if not ok:
                        continue
                    r0 = u_ - observed[b, v, k, 0]
                    r1 = v_ - observed[b, v, k, 1]
                    sq = r0 * r0 + r1 * r1
                    e_b += w * sq / (s2 + sq)
                    if with_system:
                        W = 2.0 * w * s2 / ((s2 + sq) * (s2 + sq))
                        for i in range(3):
                            gk[i] += W * (ju[0, i] * r0 + ju[1, i] * r1)
                            for j in range(3):
                                H[i, j] += W * (ju[0, i] * ju[0, j] + ju[1, i] * ju[1, j])
                        any_w = True
            if not (with_system and any_w):
                continue
            # keypoint k's Jacobian on the columns it depends on (ascending): its ancestors' pose,
            # the translation (identity), the coefficients
            m = 0
            for bi in range(kp_block_ptr[k], kp_block_ptr[k + 1]):
                j = block_joint[bi]
                for c in range(3):
                    cols[m] = 3 * j + c
                    for r in range(3):
                        Jk[r, m] = blocks[b, bi, r, c]
                    m += 1
            for c in range(3):
                cols[m] = NP + c
                for r in range(3):
                    Jk[r, m] = 1.0 if r == c else 0.0
                m += 1
            for c in range(coeff_start[b], L):
                if jcoef[b, k, 0, c] == 0.0 and jcoef[b, k, 1, c] == 0.0 and jcoef[b, k, 2, c] == 0.0:
                    continue  # a structural zero (an expression far from this keypoint)
                cols[m] = NP + 3 + c
                for r in range(3):
                    Jk[r, m] = jcoef[b, k, r, c]
                m += 1
            for i in range(m):
                for r in range(3):
                    T[i, r] = H[r, 0] * Jk[0, i] + H[r, 1] * Jk[1, i] + H[r, 2] * Jk[2, i]
            gb = g[b]
            for i in range(m):
                ci = cols[i]
                j0, j1, j2 = Jk[0, i], Jk[1, i], Jk[2, i]
                gb[ci] += j0 * gk[0] + j1 * gk[1] + j2 * gk[2]
                row = A[b, ci]
                for jj in range(i, m):
                    row[cols[jj]] += j0 * T[jj, 0] + j1 * T[jj, 1] + j2 * T[jj, 2]
        energy[b] = e_b
    if with_system:  # the upper triangle was accumulated
        n = A.shape[1]
        for b in range(B):
            for i in range(n):
                for j in range(i + 1, n):
                    A[b, j, i] = A[b, i, j]


@numba.njit(cache=True)
def collision_system(pen, s, t, ends, other, cap_joint, joints, axes, joint_coeff_jac, ancestors, weight, A, g):
    """Gauss-Newton rows of the collision energy weight * sum pen^2 (pen (B, B, N, N) m, see
    streamcap.body.collision.pairwise_penetration, with its closest-point parameters s, t).
    ends (B, N, 2, 3) own posed capsules m, other (B, N, 2, 3) the others' (obstacles: fixed);
    cap_joint (N,) owning joints; joints (B, J, 3); axes (B, J, 3, 3) G_j Jr(theta_j);
    joint_coeff_jac (B, J, 3, L); ancestors (J, J) ancestor-or-self. Adds to A (B, n, n), g (B, n)."""
    B, N = ends.shape[0], ends.shape[1]
    J = joints.shape[1]
    L = joint_coeff_jac.shape[3]
    n = NP + 3 + L
    row = np.zeros(n)
    nz = np.zeros(n, dtype=np.int64)
    pa = np.zeros(3)
    pb = np.zeros(3)
    nrm = np.zeros(3)
    for a_ in range(B):
        for b_ in range(B):
            for i in range(N):
                for j in range(N):
                    p = pen[a_, b_, i, j]
                    if not p > 0.0:
                        continue
                    sa, tb = s[a_, b_, i, j], t[a_, b_, i, j]
                    is_self = a_ == b_
                    for c in range(3):
                        pa[c] = ends[a_, i, 0, c] + sa * (ends[a_, i, 1, c] - ends[a_, i, 0, c])
                        if is_self:
                            pb[c] = ends[a_, j, 0, c] + tb * (ends[a_, j, 1, c] - ends[a_, j, 0, c])
                        else:
                            pb[c] = other[b_, j, 0, c] + tb * (other[b_, j, 1, c] - other[b_, j, 0, c])
                    dn = np.sqrt((pa[0] - pb[0]) ** 2 + (pa[1] - pb[1]) ** 2 + (pa[2] - pb[2]) ** 2)
                    dn = max(dn, 1e-9)
                    for c in range(3):
                        nrm[c] = (pa[c] - pb[c]) / dn
                    # d pen / d x = -n . d pa / dx (+ n . d pb / dx when pb is a's own capsule)
                    row[:] = 0.0
                    for side in range(2 if is_self else 1):
                        sign = -1.0 if side == 0 else 1.0
                        jt = cap_joint[i] if side == 0 else cap_joint[j]
                        pt = pa if side == 0 else pb
                        for m in range(J):
                            if not ancestors[jt, m]:
                                continue
                            # d pt / d theta_m = -[pt - P_m]_x axes_m; n . (-[y]_x G) = (y x n) . G
                            y0 = pt[0] - joints[a_, m, 0]
                            y1 = pt[1] - joints[a_, m, 1]
                            y2 = pt[2] - joints[a_, m, 2]
                            c0 = y1 * nrm[2] - y2 * nrm[1]
                            c1 = y2 * nrm[0] - y0 * nrm[2]
                            c2 = y0 * nrm[1] - y1 * nrm[0]
                            for c in range(3):
                                row[3 * m + c] += sign * (c0 * axes[a_, m, 0, c] + c1 * axes[a_, m, 1, c] + c2 * axes[a_, m, 2, c])
                        for c in range(3):
                            row[NP + c] += sign * nrm[c]
                        for c in range(L):
                            row[NP + 3 + c] += sign * (nrm[0] * joint_coeff_jac[a_, jt, 0, c] + nrm[1] * joint_coeff_jac[a_, jt, 1, c]
                                                       + nrm[2] * joint_coeff_jac[a_, jt, 2, c])
                    cnt = 0
                    for c in range(n):
                        if row[c] != 0.0:
                            nz[cnt] = c
                            cnt += 1
                    for u in range(cnt):
                        cu = nz[u]
                        ru = 2.0 * weight * row[cu]
                        g[a_, cu] += ru * p
                        for v in range(cnt):
                            A[a_, cu, nz[v]] += ru * row[nz[v]]


@numba.njit(cache=True)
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


@numba.njit(cache=True)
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


@numba.njit(cache=True)
def prior_system(x, body_start, means, chol, const, prec, body_weight, limits, limit_weight, l2, betas_ref, mu,
                 shape_eps, pose_ref, transl_ref, smooth_pose, smooth_transl, prior, shape, smooth, A, g):
    """The priors (Eq. 11), the temporal shape term (Eq. 13) and the pose smoothness term, their
    Hessians and gradients (closed form), per person.

    x (B, n) parameter vectors; the body-pose prior: a max-mixture of K Gaussians over the D
    columns from body_start, means (K, D), precision Cholesky factors chol (K, D, D) and precisions
    prec (K, D, D), const (K,) -log w - 0.5 log det P; limits (165, 2) rad per pose column; l2 (n,)
    per-column L2 weights; betas_ref (B, S) (B = 0: no shape term; the betas follow the pose and
    translation) with mu (B,) and shape_eps; pose_ref (B, 165), transl_ref (B, 3) (B = 0: no
    smoothness) with weights smooth_pose, smooth_transl (B,). Writes the energies prior, shape, smooth (B,); A (B, n, n), g (B, n) non-empty:
    adds the Hessians and gradients."""
    B, n = x.shape
    K, D = means.shape
    with_system = A.shape[0] > 0
    S = betas_ref.shape[1]
    diff = np.empty(D)
    proj = np.empty(D)
    cmin = const.min()
    lower = True  # lower-triangular factors (the usual Cholesky): half the products
    for k in range(K):
        for d in range(D):
            for e in range(d + 1, D):
                if chol[k, d, e] != 0.0:
                    lower = False
    for b in range(B):
        # the active (lowest-cost) mixture component
        best = 0
        best_cost = np.inf
        for k in range(K):
            for d in range(D):
                diff[d] = x[b, body_start + d] - means[k, d]
            # proj = chol^T diff, accumulated row by row of chol (contiguous)
            proj[:] = 0.0
            for d in range(D):
                dd = diff[d]
                for e in range(d + 1 if lower else D):
                    proj[e] += dd * chol[k, d, e]
            cost = 0.0
            for e in range(D):
                cost += proj[e] * proj[e]
            cost = 0.5 * cost + const[k]
            if cost < best_cost:
                best_cost = cost
                best = k
        e_prior = body_weight * (best_cost - cmin)
        if with_system:
            for d in range(D):
                diff[d] = x[b, body_start + d] - means[best, d]
            for d in range(D):
                acc = 0.0
                for e in range(D):
                    acc += prec[best, d, e] * diff[e]
                    A[b, body_start + d, body_start + e] += body_weight * prec[best, d, e]
                g[b, body_start + d] += body_weight * acc
        for c in range(NP):  # joint limits: squared excess beyond the box
            v = x[b, c]
            ex = v - limits[c, 1] if v > limits[c, 1] else (v - limits[c, 0] if v < limits[c, 0] else 0.0)
            e_prior += limit_weight * ex * ex
            if with_system and ex != 0.0:
                g[b, c] += 2.0 * limit_weight * ex
                A[b, c, c] += 2.0 * limit_weight
        for c in range(n):  # L2 priors
            e_prior += l2[c] * x[b, c] * x[b, c]
            if with_system:
                g[b, c] += 2.0 * l2[c] * x[b, c]
                A[b, c, c] += 2.0 * l2[c]
        prior[b] = e_prior
        if betas_ref.shape[0] > 0:  # mu (sqrt(|d|^2 + eps^2) - eps); IRLS weight mu / sqrt(...)
            sq = 0.0
            for c in range(S):
                dc = x[b, NP + 3 + c] - betas_ref[b, c]
                sq += dc * dc
            nd = np.sqrt(sq + shape_eps * shape_eps)
            shape[b] = mu[b] * (nd - shape_eps)
            if with_system:
                for c in range(S):
                    g[b, NP + 3 + c] += mu[b] * (x[b, NP + 3 + c] - betas_ref[b, c]) / nd
                    A[b, NP + 3 + c, NP + 3 + c] += mu[b] / nd
        if pose_ref.shape[0] > 0:
            e_s = 0.0
            for c in range(NP + 3):
                w = smooth_pose[b] if c < NP else smooth_transl[b]
                dc = x[b, c] - (pose_ref[b, c] if c < NP else transl_ref[b, c - NP])
                e_s += w * dc * dc
                if with_system:
                    g[b, c] += 2.0 * w * dc
                    A[b, c, c] += 2.0 * w
            smooth[b] = e_s


@numba.njit(cache=True)
def eliminate_blocks(A, g, damp, core, block_start, block_size, group_blocks, S, rhs, chol, X, w, cols, count):
    """Block elimination of one person's damped system (A (n, n) + diag(damp (n,))) x = g (n,):
    the small diagonal blocks of block_size columns from block_start (Nb,) (the fingers) are
    factored (Cholesky, chol (Nb, bs, bs) lower) and eliminated into the Schur complement on the
    core columns core (nc,): S (nc, nc), rhs (nc,). The blocks come in groups of group_blocks
    (a hand) that share the core columns they couple with: per group, count (Ng,) such columns at
    positions cols (Ng, nc) in core, X (Ng, group_blocks * bs, nc) = L^-1 C on them; per block
    w (Nb, bs) = L^-1 g_block. -> 1 done, 0 a block is not positive definite, -1 two blocks are
    coupled (no elimination)."""
    nc = core.shape[0]
    nb = block_start.shape[0]
    lo = block_start[0]
    hi = block_start[nb - 1] + block_size
    coupling = 0.0  # the blocks must not couple with one another
    for r in range(lo, hi):
        r0 = lo + ((r - lo) // block_size) * block_size
        for c in range(lo, r0):
            coupling += abs(A[r, c])
        for c in range(r0 + block_size, hi):
            coupling += abs(A[r, c])
    if coupling != 0.0:
        return -1
    for i in range(nc):
        ci = core[i]
        rhs[i] = g[ci]
        for j in range(nc):
            S[i, j] = A[ci, core[j]]
        S[i, i] += damp[ci]
    touched = np.zeros(nc, dtype=np.bool_)
    rows = group_blocks * block_size
    for grp in range(nb // group_blocks):
        touched[:] = False
        for f in range(grp * group_blocks, (grp + 1) * group_blocks):
            for i in range(block_size):
                for j in range(nc):
                    if A[block_start[f] + i, core[j]] != 0.0:
                        touched[j] = True
        m = 0
        for j in range(nc):
            if touched[j]:
                cols[grp, m] = j
                m += 1
        count[grp] = m
        Xg = np.empty((rows, m))  # contiguous for the product below
        wg = np.empty(rows)
        for fb in range(group_blocks):
            f = grp * group_blocks + fb
            s0 = block_start[f]
            L = chol[f]
            for i in range(block_size):  # Cholesky, row by row
                for j in range(i + 1):
                    acc = A[s0 + i, s0 + j] + (damp[s0 + i] if i == j else 0.0)
                    for k in range(j):
                        acc -= L[i, k] * L[j, k]
                    if i == j:
                        if not acc > 0.0:
                            return 0
                        L[i, i] = np.sqrt(acc)
                    else:
                        L[i, j] = acc / L[j, j]
            r0 = fb * block_size
            for i in range(block_size):  # forward substitution: X = L^-1 C, w = L^-1 g
                wi = g[s0 + i]
                for k in range(i):
                    wi -= L[i, k] * wg[r0 + k]
                wg[r0 + i] = wi / L[i, i]
                w[f, i] = wg[r0 + i]
                for u in range(m):
                    acc = A[s0 + i, core[cols[grp, u]]]
                    for k in range(i):
                        acc -= L[i, k] * Xg[r0 + k, u]
                    Xg[r0 + i, u] = acc / L[i, i]
        for i in range(rows):
            for u in range(m):
                X[grp, i, u] = Xg[i, u]
        # Schur complement: S -= X^T X, rhs -= X^T w
        U = np.dot(Xg.T, Xg)
        t = np.dot(Xg.T, wg)
        for u in range(m):
            cu = cols[grp, u]
            rhs[cu] -= t[u]
            for v in range(m):
                S[cu, cols[grp, v]] -= U[u, v]
    return 1


@numba.njit(cache=True)
def back_substitute_blocks(x_core, block_start, block_size, group_blocks, chol, X, w, cols, count, x):
    """The eliminated blocks' part of the solution (see eliminate_blocks): per block,
    x_block = L^-T (w - X x_core[cols]), written into x (n,)."""
    y = np.empty(block_size)
    for f in range(block_start.shape[0]):
        grp = f // group_blocks
        r0 = (f % group_blocks) * block_size
        s0 = block_start[f]
        L = chol[f]
        for i in range(block_size):
            acc = w[f, i]
            for u in range(count[grp]):
                acc -= X[grp, r0 + i, u] * x_core[cols[grp, u]]
            y[i] = acc
        for i in range(block_size - 1, -1, -1):
            acc = y[i]
            for k in range(i + 1, block_size):
                acc -= L[k, i] * x[s0 + k]
            x[s0 + i] = acc / L[i, i]


@numba.njit(cache=True)
def _cholesky_solve(M, b, x):
    """M (n, n) symmetric, b (n,) -> x (n,) = M^-1 b and True; False (x untouched) where M is not
    positive definite. LAPACK's Cholesky (numba's np.linalg.cholesky, ~4x a plain-loop one here),
    then the two triangular solves."""
    try:
        L = np.linalg.cholesky(M)  # C-ordered lower factor
    except Exception:  # numba raises LinAlgError where potrf reports a non-positive pivot
        return False
    n = M.shape[0]
    y = b.copy()
    for i in range(n):  # L y = b
        acc = y[i]
        for k in range(i):
            acc -= L[i, k] * y[k]
        y[i] = acc / L[i, i]
    for k in range(n - 1, -1, -1):  # L^T x = y, along L's rows
        y[k] /= L[k, k]
        yk = y[k]
        for i in range(k):
            y[i] -= L[k, i] * yk
    x[:] = y
    return True


@numba.njit(cache=True)
def damped_solve(A, g, lam, core, block_start, block_size, group_blocks, dx):
    """One person's LM step: dx (n,) = -(A + lam (diag A + 1e-6) + 1e-9)^-1 g for A (n, n) symmetric,
    g (n,); dx untouched if that is not positive definite. The blocks of block_size columns from
    block_start (the fingers, in groups of group_blocks) are eliminated into the core columns core
    (nc,) (`eliminate_blocks`), whose Schur complement one Cholesky solves; if two blocks couple,
    one Cholesky of the whole system."""
    n = A.shape[0]
    damp = np.empty(n)
    for i in range(n):
        damp[i] = lam * (A[i, i] + 1e-6) + 1e-9
    nc, nb = core.shape[0], block_start.shape[0]
    ng = nb // group_blocks
    S, rhs = np.empty((nc, nc)), np.empty(nc)
    chol, X = np.zeros((nb, block_size, block_size)), np.empty((ng, group_blocks * block_size, nc))
    w, cols, count = np.empty((nb, block_size)), np.empty((ng, nc), dtype=np.int64), np.empty(ng, dtype=np.int64)
    state = eliminate_blocks(A, g, damp, core, block_start, block_size, group_blocks, S, rhs, chol, X, w, cols, count)
    if state == 0:
        return
    x = np.zeros(n)
    if state < 0:
        M = A.copy()
        for i in range(n):
            M[i, i] += damp[i]
        if not _cholesky_solve(M, g, x):
            return
    else:
        x_core = np.empty(nc)
        if not _cholesky_solve(S, rhs, x_core):
            return
        for i in range(nc):
            x[core[i]] = x_core[i]
        back_substitute_blocks(x_core, block_start, block_size, group_blocks, chol, X, w, cols, count, x)
    for i in range(n):
        dx[i] = -x[i]


@numba.njit(cache=True)
def reprojection_error(keypoints, cam_R, cam_t, cam_K, cam_dist, observed, min_conf, part, total, count):
    """keypoints (B, K, 3) m, cameras as data_system's, observed (B, V, K, 3) px + confidence; part
    (K,) the keypoint's part (0..P-1; -1 none) -> adds, per person and part, the reprojection error
    px of the detections with confidence over min_conf in front of the camera to total (B, P) and
    their number to count (B, P)."""
    B, K = keypoints.shape[0], keypoints.shape[1]
    V = cam_R.shape[0]
    ju = np.zeros((2, 3))
    for b in range(B):
        for v in range(V):
            for k in range(K):
                if part[k] < 0 or not observed[b, v, k, 2] > min_conf:
                    continue
                u_, v_, ok = _project_point(keypoints[b, k], cam_R[v], cam_t[v], cam_K[v], cam_dist[v], ju)
                if ok:
                    du = u_ - observed[b, v, k, 0]
                    dv = v_ - observed[b, v, k, 1]
                    total[b, part[k]] += np.sqrt(du * du + dv * dv)
                    count[b, part[k]] += 1
