"""Compiled (numba) energy systems of the streaming solver's Gauss-Newton step: the data term
(reprojection), collisions and priors, each accumulated into the normal equations (A, g), and the
reprojection error it reports. Why compiled, the torch reference and the layout of a person's
parameter vector: streamcap.fitting.kinematics_kernels.
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

from streamcap.fitting.kinematics_kernels import NP
from streamcap.fitting.projection import MIN_DEPTH


@numba.njit(cache=True, nogil=True, inline="always")  # inlined into the per-view loops: ~3x faster than a call there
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


class DataTermInputs(NamedTuple):
    """What the data term compares the model with, fixed for a problem (data_system's `inputs`)."""

    cam_R: np.ndarray  # (V, 3, 3)
    cam_t: np.ndarray  # (V, 3)
    cam_K: np.ndarray  # (V, 3, 3)
    cam_dist: np.ndarray  # (V, 5)
    observed: np.ndarray  # (B, V, K, 3) px + confidence
    target3d: np.ndarray  # (B, K, 4) for the 3D data term, or (0, 0, 0)
    weight: np.ndarray  # (K,)
    sigma: float  # Geman-McClure scale, px (m in 3D)
    coeff_start: np.ndarray  # (B,)


@numba.njit(cache=True, nogil=True)
def data_system(keypoints, blocks, jcoef, kp_block_ptr, block_joint, inputs, with_system, energy, A, g):
    """The data term (Eq. 9, Geman-McClure, sigma px; or with target3d (B, K, 4) non-empty its 3D
    version, sigma m) and its Gauss-Newton normal equations, robust weights by IRLS.

    keypoints (B, K, 3) m; blocks (B, Nb, 3, 3) pose Jacobian blocks, keypoint k's are
    kp_block_ptr[k]:kp_block_ptr[k+1] (joints block_joint, ascending); jcoef (B, K, 3, L) d keypoint
    / d coeffs; cameras (V,3,3), (V,3), (V,3,3), (V,5); observed (B, V, K, 3) px + confidence;
    weight (K,) gamma times model validity; coeff_start (B,): the first coefficient each person's
    system has (S: betas held fixed, their rows left zero). Writes energy (B,); with_system adds
    J^T H J to A (B, n, n) and the gradient to g (B, n). inputs: a DataTermInputs."""
    cam_R, cam_t, cam_K, cam_dist, observed, target3d, weight, sigma, coeff_start = inputs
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


@numba.njit(cache=True, nogil=True)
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


@numba.njit(cache=True, nogil=True)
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


@numba.njit(cache=True, nogil=True)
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
