"""The fitting problem of one frame (all persons in one batch) and its two solvers.

`FitProblem` holds what the energy needs (observations, weights, priors, references, collision
proxies); `energy(problem, params)` evaluates Eq. 8 per person from the pure terms of
`streamcap.fitting.energy` and `streamcap.body.collision` (autograd-differentiable: the paper
solver's L-BFGS uses it). `gauss_newton_system` builds, from the same quantities, the Gauss-Newton
normal equations with analytic Jacobians (robust terms by IRLS weights, collision by its active
pairs); `solve_lm` is the streaming solver's damped Gauss-Newton (Levenberg-Marquardt) over all
persons at once, and `solve_lbfgs` the paper's optimiser (torch.optim.LBFGS, lr 1, strong Wolfe).

Persons interact only through collision; inside one LM iteration each person sees the others'
capsules where they were at the start of the iteration (a Jacobi sweep), so every person's normal
equations stay independent and are solved as one batched Cholesky.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from streamcap.body.collision import Capsules, pairwise_penetration, pose_capsules_batch
from streamcap.body.priors import GaussianMixturePrior
from streamcap.body.skeleton import NUM_JOINTS
from streamcap.fitting.energy import (BODY_POSE, HANDS, JAW_EYES, SHAPE_NORM_EPS, PriorWeights, data_term, geman_mcclure,
                                      joint_limits, pose_smoothness_term, prior_term, squared_norm, temporal_shape_term)
from streamcap.fitting.kinematics import KeypointKinematics, KinematicState
from streamcap.fitting.projection import RigTensors, project

NP = NUM_JOINTS * 3  # pose parameters per person


@dataclass
class FitParams:
    """pose (B, 55, 3) axis-angle, transl (B, 3) m, coeffs (B, L) = [betas (S), expression (E)]."""

    pose: torch.Tensor
    transl: torch.Tensor
    coeffs: torch.Tensor

    def vector(self) -> torch.Tensor:
        """-> (B, 165 + 3 + L)."""
        return torch.cat([self.pose.flatten(1), self.transl, self.coeffs], dim=1)

    @staticmethod
    def from_vector(x: torch.Tensor) -> "FitParams":
        B = x.shape[0]
        return FitParams(x[:, :NP].reshape(B, NUM_JOINTS, 3), x[:, NP:NP + 3], x[:, NP + 3:])

    def select(self, mask: torch.Tensor, other: "FitParams") -> "FitParams":
        """Per person: self where mask (B,) else other."""
        m = mask[:, None]
        return FitParams(torch.where(m[..., None], self.pose, other.pose), torch.where(m, self.transl, other.transl),
                         torch.where(m, self.coeffs, other.coeffs))

    def clone(self) -> "FitParams":
        return FitParams(self.pose.clone(), self.transl.clone(), self.coeffs.clone())

    def index(self, idx) -> "FitParams":
        return FitParams(self.pose[idx], self.transl[idx], self.coeffs[idx])


@dataclass
class FitProblem:
    """One frame's problem for B persons.

    observed (B, V, 135, 3) detections (x, y, conf) per view, zeros where unseen; or target3d
    (B, 135, 4) (x, y, z, conf) for the 3D initialisation stage (then sigma3d applies).
    keypoint_weight (135,) gamma; priors; betas_ref (B, S) or None for the temporal shape term;
    pose_ref / transl_ref (B, 55, 3) / (B, 3) for the smoothness term; capsules: per person (list
    of B) or None to disable collision; shape_free (B,) bool (False: betas held fixed)."""

    kinematics: KeypointKinematics
    rig: RigTensors | None
    observed: torch.Tensor | None
    keypoint_weight: torch.Tensor
    priors: PriorWeights
    pose_prior: GaussianMixturePrior
    sigma: float = 100.0
    target3d: torch.Tensor | None = None
    sigma3d: float = 0.1
    betas_ref: torch.Tensor | None = None
    shape_mu: float | torch.Tensor = 50.0  # or (B,) per person
    pose_ref: torch.Tensor | None = None
    transl_ref: torch.Tensor | None = None
    smooth_pose: float = 0.0
    smooth_transl: float = 0.0
    capsules: list[Capsules] | None = None
    collision_weight: float = 0.0
    self_collision: bool = True
    shape_free: torch.Tensor | None = None

    @property
    def num_betas(self) -> int:
        return self.kinematics.num_betas


@dataclass
class Evaluation:
    """energy (B,) and its terms (name -> (B,)), the kinematic state and projections it came from."""

    energy: torch.Tensor
    terms: dict[str, torch.Tensor]
    state: KinematicState
    uv: torch.Tensor | None
    valid: torch.Tensor | None
    jac_uv: torch.Tensor | None
    ends: torch.Tensor | None
    contacts: tuple | None = None  # pairwise_penetration's (pen, s, t) for the Gauss-Newton system


def _collision(problem: FitProblem, ends: torch.Tensor, obstacles: torch.Tensor | None):
    """-> (energy (B,), pen, s, t) of `pairwise_penetration` (others' capsules from obstacles)."""
    pen, s, t = pairwise_penetration(ends, problem.capsules, obstacles, problem.self_collision)
    return problem.collision_weight * (pen * pen).flatten(1).sum(1), pen, s, t


def evaluate(problem: FitProblem, params: FitParams, with_jacobian: bool = False,
             obstacles: torch.Tensor | None = None) -> Evaluation:
    """Eq. 8 per person (B,) at params; obstacles: see `_collision`."""
    kin = problem.kinematics
    st = kin.forward(params.pose, params.transl, params.coeffs)
    S = problem.num_betas
    betas, expr = params.coeffs[:, :S], params.coeffs[:, S:]
    terms: dict[str, torch.Tensor] = {}
    uv = valid = jac = None
    kv = kin.keypoint_valid
    if problem.target3d is not None:
        w = problem.target3d[..., 3] * problem.keypoint_weight * kv
        r = st.keypoints - problem.target3d[..., :3].nan_to_num()
        terms["data"] = (w * geman_mcclure(squared_norm(r), problem.sigma3d)).sum(1)
    else:
        uv, valid, jac = project(st.keypoints, problem.rig, with_jacobian)
        valid = valid & kv
        terms["data"] = data_term(uv, valid, problem.observed, problem.keypoint_weight, problem.sigma)
    terms["prior"] = prior_term(params.pose, betas, expr, problem.priors, problem.pose_prior)
    terms["shape"] = temporal_shape_term(betas, problem.betas_ref, problem.shape_mu)
    terms["smooth"] = pose_smoothness_term(params.pose, params.transl, problem.pose_ref, problem.transl_ref,
                                           problem.smooth_pose, problem.smooth_transl)
    ends = contacts = None
    if problem.capsules is not None and problem.collision_weight > 0:
        ends = pose_capsules_batch(problem.capsules, st.rot_world, st.joints)
        terms["collision"], *contacts = _collision(problem, ends, obstacles)
    energy = sum(terms.values())
    return Evaluation(energy, terms, st, uv, valid, jac, ends, contacts)


def gauss_newton_system(problem: FitProblem, params: FitParams, obstacles: torch.Tensor | None = None):
    """-> (Evaluation, A (B, n, n), g (B, n)): Gauss-Newton approximation of the Hessian and the exact
    gradient of `evaluate`'s energy (pose-blend-shape derivatives aside)."""
    kin = problem.kinematics
    ev = evaluate(problem, params, with_jacobian=True, obstacles=obstacles)
    st = ev.state
    B = params.pose.shape[0]
    L = params.coeffs.shape[1]
    n = NP + 3 + L
    dt = params.pose.dtype
    # d keypoints / d x, per part with only the columns the part depends on
    blocks = kin.pose_jacobian_blocks(st, params.pose)  # (B, Nb, 3, 3)
    jcoef = kin.coeff_jacobian(st)  # (B, 135, 3, L)
    eye3 = torch.eye(3, dtype=dt)
    kv = kin.keypoint_valid
    if problem.target3d is not None:
        w = problem.target3d[..., 3] * problem.keypoint_weight * kv  # (B, K)
        r = st.keypoints - problem.target3d[..., :3].nan_to_num()
        s2 = problem.sigma3d ** 2
        sq = squared_norm(r)
        W = 2 * w * s2 / (s2 + sq) ** 2  # d(w rho)/d(sq) * 2
        Hk = W[..., None, None] * torch.eye(3, dtype=dt)
        gk = W[..., None] * r
    else:
        w = problem.observed[..., 2] * problem.keypoint_weight * ev.valid  # (B, V, K)
        r = torch.where(ev.valid[..., None], ev.uv - problem.observed[..., :2], torch.zeros_like(ev.uv))
        s2 = problem.sigma ** 2
        sq = squared_norm(r)
        W = 2 * w * s2 / (s2 + sq) ** 2
        ju = ev.jac_uv  # (B, V, K, 2, 3)
        Hk = torch.einsum("bvk,bvkci,bvkcj->bkij", W, ju, ju)
        gk = torch.einsum("bvk,bvkci,bvkc->bki", W, ju, r)
    A = torch.zeros(B, n * n, dtype=dt)
    g = torch.zeros(B, n, dtype=dt)
    for grp in _keypoint_groups(kin, n):
        kps, cols, flat = grp.kps, grp.cols, grp.flat
        Kg, Jg = kps.numel(), grp.num_joints
        jp = blocks.new_zeros(B, Kg, Jg, 3, 3)
        jp[:, grp.block_row, grp.block_col] = blocks[:, grp.block_idx]
        jg = torch.cat([jp.permute(0, 1, 3, 2, 4).reshape(B, Kg, 3, 3 * Jg), eye3.expand(B, Kg, 3, 3),
                        jcoef[:, kps]], dim=-1)  # (B, Kg, 3, ng)
        hj = Hk[:, kps] @ jg
        ng = cols.numel()
        ag = jg.reshape(B, -1, ng).transpose(1, 2) @ hj.reshape(B, -1, ng)
        A.index_add_(1, flat, ag.reshape(B, -1))
        g.index_add_(1, cols, torch.einsum("bkcn,bkc->bn", jg, gk[:, kps]))
    A = A.reshape(B, n, n)

    # priors (their Hessians and gradients in closed form)
    Hd = torch.zeros(B, n, dtype=dt)  # diagonal part
    x = params.vector()
    pr = problem.priors
    pose = params.pose
    # learned body-pose prior: max-mixture, the active component's quadratic
    gp = problem.pose_prior.to(dt)
    body = pose[:, BODY_POSE].reshape(B, 63)
    diff = body[:, None] - gp.means[None]
    z = torch.einsum("bkd,kde->bke", diff, gp.precisions_cholesky)
    const = -torch.log(gp.weights) - 0.5 * gp.log_det_precision
    k = (0.5 * (z * z).sum(-1) + const).argmin(1)
    P = _precisions(gp)[k]  # (B, 63, 63)
    sl = slice(3, 66)
    A[:, sl, sl] += pr.body_pose * P
    g[:, sl] += pr.body_pose * (P @ diff[torch.arange(B), k].unsqueeze(-1)).squeeze(-1)
    # joint limits
    lim = joint_limits(dt)
    below = torch.relu(lim[..., 0] - pose)
    above = torch.relu(pose - lim[..., 1])
    g[:, :NP] += 2 * pr.joint_limits * (above - below).flatten(1)
    Hd[:, :NP] += 2 * pr.joint_limits * ((above > 0) | (below > 0)).flatten(1).to(dt)
    # L2 priors: hands, jaw/eyes, betas, expression
    S = problem.num_betas
    for sl_, lam in ((slice(HANDS.start * 3, HANDS.stop * 3), pr.hands), (slice(JAW_EYES.start * 3, JAW_EYES.stop * 3), pr.jaw_eyes),
                     (slice(NP + 3, NP + 3 + S), pr.betas), (slice(NP + 3 + S, n), pr.expression)):
        g[:, sl_] += 2 * lam * x[:, sl_]
        Hd[:, sl_] += 2 * lam
    # temporal shape term by IRLS: weight mu / sqrt(|d|^2 + eps^2) majorizes the smoothed norm
    if problem.betas_ref is not None:
        d = params.coeffs[:, :S] - problem.betas_ref
        nd = torch.sqrt((d * d).sum(1, keepdim=True) + SHAPE_NORM_EPS ** 2)
        mu = torch.as_tensor(problem.shape_mu, dtype=dt).reshape(-1, 1)
        g[:, NP + 3:NP + 3 + S] += mu * d / nd
        Hd[:, NP + 3:NP + 3 + S] += mu / nd
    # smoothness
    if problem.pose_ref is not None and (problem.smooth_pose or problem.smooth_transl):
        g[:, :NP] += 2 * problem.smooth_pose * (pose - problem.pose_ref).flatten(1)
        Hd[:, :NP] += 2 * problem.smooth_pose
        g[:, NP:NP + 3] += 2 * problem.smooth_transl * (params.transl - problem.transl_ref)
        Hd[:, NP:NP + 3] += 2 * problem.smooth_transl
    # collision: rows of active pairs, d pen / d x = -n . (moving end points)
    if ev.ends is not None:
        _add_collision_system(problem, ev, params, obstacles, A, g)
    torch.diagonal(A, dim1=1, dim2=2).add_(Hd)
    return ev, A, g


_PRECISION_CACHE: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}


def _precisions(prior: GaussianMixturePrior) -> torch.Tensor:
    """(K, D, D) precision matrices L L^T of the prior's components (cached per prior tensors)."""
    Lc = prior.precisions_cholesky
    hit = _PRECISION_CACHE.get(id(Lc))
    if hit is None or hit[0] is not Lc:
        with torch.inference_mode(False):  # a plain tensor: autograd may save it later
            hit = (Lc, Lc @ Lc.transpose(1, 2))
        _PRECISION_CACHE[id(Lc)] = hit
    return hit[1]


@dataclass
class _Group:
    """A part's keypoints (Kg,), its joints (Jg,) and the parameter columns they move (ng,):
    [the joints' pose (3 Jg), translation (3), coefficients (L)]; flat: (ng*ng,) indices into the
    (n*n) normal matrix; block_idx / block_row / block_col: which kinematic Jacobian blocks fill the
    part's (Kg, Jg) block grid."""

    kps: torch.Tensor
    num_joints: int
    cols: torch.Tensor
    flat: torch.Tensor
    block_idx: torch.Tensor
    block_row: torch.Tensor
    block_col: torch.Tensor


_GROUPS_CACHE: dict[tuple[int, int], list[_Group]] = {}


def _keypoint_groups(kin: KeypointKinematics, n: int) -> list[_Group]:
    """Body, each hand and the face with the parameters their keypoints depend on: the Jacobian's
    block sparsity (a finger never moves a face point)."""
    key = (id(kin), n)
    if key not in _GROUPS_CACHE:
        with torch.inference_mode(False):  # plain tensors: autograd may save them later
            _GROUPS_CACHE[key] = _build_keypoint_groups(kin, n)
    return _GROUPS_CACHE[key]


def _build_keypoint_groups(kin: KeypointKinematics, n: int) -> list[_Group]:
    from streamcap.keypoints import wholebody135 as wb

    out = []
    for part in (wb.BODY, wb.LEFT_HAND, wb.RIGHT_HAND, wb.FACE):
        kps = torch.arange(part.start, part.stop)
        in_part = torch.nonzero((kin.block_k >= part.start) & (kin.block_k < part.stop)).squeeze(1)
        joints = torch.unique(kin.block_j[in_part])
        pos = torch.full((NUM_JOINTS,), -1, dtype=torch.int64)
        pos[joints] = torch.arange(len(joints))
        pose_cols = (joints[:, None] * 3 + torch.arange(3)).flatten()
        cols = torch.cat([pose_cols, torch.arange(NP, n)])
        out.append(_Group(kps, len(joints), cols, (cols[:, None] * n + cols[None, :]).flatten(), in_part,
                          kin.block_k[in_part] - part.start, pos[kin.block_j[in_part]]))
    return out


def _add_collision_system(problem, ev, params, obstacles, A, g) -> None:
    pen, s, t = ev.contacts
    B = pen.shape[0]
    active = pen > 0
    if not active.any():
        return
    kin = problem.kinematics
    caps = problem.capsules[0]
    N = len(caps)
    n = A.shape[1]
    dt = A.dtype
    ends = ev.ends
    other = ends if obstacles is None else obstacles
    pts = ends.reshape(B, 2 * N, 3)
    owner = caps.joint.repeat_interleave(2)
    je = kin.joint_pose_jacobian(ev.state, params.pose, pts, owner).reshape(B, 2 * N, 3, NP)
    # end points are fixed in their joint's frame: they follow the joint's position when the shape changes
    jc = kin.joint_coeff_jacobian(ev.state)[:, owner]
    je = torch.cat([je, torch.eye(3, dtype=dt).expand(B, 2 * N, 3, 3), jc], -1)
    je = je.reshape(B, N, 2, 3, n)
    lam = problem.collision_weight
    # all active pairs of all persons at once: (R, 4) rows of (person a, other b, capsule i of a, j of b)
    idx = torch.nonzero(active)
    a_, b_, i, j = idx.unbind(1)
    sa, tb = s[a_, b_, i, j], t[a_, b_, i, j]
    is_self = b_ == a_
    pa = ends[a_, i, 0] + sa[:, None] * (ends[a_, i, 1] - ends[a_, i, 0])
    ob = torch.where(is_self[:, None, None], ends[a_, j], other[b_, j])
    pb = ob[:, 0] + tb[:, None] * (ob[:, 1] - ob[:, 0])
    nrm = (pa - pb) / (pa - pb).norm(dim=1, keepdim=True).clamp(min=1e-9)
    # d dist / d x for a's own moving capsule(s); the other person's capsule is an obstacle
    moving = (1 - sa)[:, None, None] * je[a_, i, 0] + sa[:, None, None] * je[a_, i, 1]
    if bool(is_self.any()):
        own_j = (1 - tb)[:, None, None] * je[a_, j, 0] + tb[:, None, None] * je[a_, j, 1]
        moving = moving - torch.where(is_self[:, None, None], own_j, torch.zeros_like(own_j))
    jp = -(nrm[:, :, None] * moving).sum(1)  # (R, n) d pen / d x
    p = pen[a_, b_, i, j]
    # rows padded per person (nonzero lists them sorted by a): one batched J^T J
    counts = torch.bincount(a_, minlength=B)
    rank = torch.arange(len(a_)) - (torch.cumsum(counts, 0) - counts)[a_]
    rows = jp.new_zeros(B, int(counts.max()), n)
    rows[a_, rank] = jp
    vals = jp.new_zeros(B, rows.shape[1])
    vals[a_, rank] = p
    A += (2 * lam) * (rows.transpose(1, 2) @ rows)
    g += (2 * lam) * (rows.transpose(1, 2) @ vals.unsqueeze(-1)).squeeze(-1)


def _fix_shape(A: torch.Tensor, g: torch.Tensor, problem: FitProblem) -> None:
    """Hold betas of persons with shape_free False: their rows/columns become identity, gradient 0."""
    if problem.shape_free is None:
        return
    fixed = ~problem.shape_free
    if not fixed.any():
        return
    S = problem.num_betas
    sl = slice(NP + 3, NP + 3 + S)
    A[fixed, sl, :] = 0
    A[fixed, :, sl] = 0
    A[fixed, sl, sl] = torch.eye(S, dtype=A.dtype)
    g[fixed, sl] = 0


@dataclass
class SolveInfo:
    """iterations (B,), converged (B,) bool, energy (B,) final, energy0 (B,) initial; posed: the
    final point's (keypoints (B, 135, 3), joints (B, 55, 3), local rotations (B, 55, 3, 3)) or None."""

    iterations: torch.Tensor
    converged: torch.Tensor
    energy: torch.Tensor
    energy0: torch.Tensor
    posed: tuple[torch.Tensor, ...] | None = None


def solve_lm(problem: FitProblem, params: FitParams, iterations: int = 4, damping: float = 1e-3,
             rel_tol: float = 1e-3) -> tuple[FitParams, SolveInfo]:
    """Levenberg-Marquardt over all persons of the frame in one batch: each iteration solves
    (A + lambda (diag A + eps)) dx = -g per person, accepts per person if the energy decreased
    (lambda / 3) or keeps the previous point (lambda * 5). Stops per person when the relative
    decrease falls under rel_tol. SolveInfo.posed holds the accepted point's keypoints (B, 135, 3),
    joints (B, 55, 3) and local rotations (B, 55, 3, 3) (no second forward pass needed)."""
    with torch.inference_mode():  # analytic Jacobians: no autograd bookkeeping on the hot path
        cur, info = _solve_lm(problem, params, iterations, damping, rel_tol)
    # plain tensors again (inference tensors may not enter a later autograd graph or in-place update)
    return cur.clone(), SolveInfo(info.iterations.clone(), info.converged.clone(), info.energy.clone(),
                                  info.energy0.clone(), posed=tuple(x.clone() for x in info.posed))


def _solve_lm(problem, params, iterations, damping, rel_tol):
    B = params.pose.shape[0]
    dt = params.pose.dtype
    # at the start point the others' capsules are where they are: no separate obstacle pass needed
    ev, A, g = gauss_newton_system(problem, params)
    # the others' capsules where they are at the current accepted point (a Jacobi sweep)
    cur_ends = None if ev.ends is None or B < 2 else ev.ends
    _fix_shape(A, g, problem)
    e0 = ev.energy
    cur = params
    cur_e = e0
    posed = (ev.state.keypoints, ev.state.joints, ev.state.rot_local)
    lam = torch.full((B,), damping, dtype=dt)
    done = torch.zeros(B, dtype=torch.bool)
    iters = torch.zeros(B, dtype=torch.int64)
    n = A.shape[1]
    eye = torch.eye(n, dtype=dt)
    for it in range(iterations):
        last = it == iterations - 1
        M = A.clone()
        d = torch.diagonal(M, dim1=1, dim2=2)
        d.add_(lam[:, None] * (d + 1e-6) + 1e-9)
        Lc, info = torch.linalg.cholesky_ex(M)
        ok = info == 0
        if not bool(ok.all()):
            Lc = torch.where(ok[:, None, None], Lc, eye)
        dx = torch.cholesky_solve(-g.unsqueeze(-1), Lc).squeeze(-1)
        dx = torch.where(ok[:, None] & ~done[:, None], dx, torch.zeros_like(dx))
        trial = FitParams.from_vector(cur.vector() + dx)
        obstacles = cur_ends
        if last:  # the final trial needs its energy only
            ev_t = evaluate(problem, trial, obstacles=obstacles)
            A_t, g_t = A, g
        else:
            ev_t, A_t, g_t = gauss_newton_system(problem, trial, obstacles=obstacles)
            _fix_shape(A_t, g_t, problem)
        finite = torch.isfinite(ev_t.energy) & torch.isfinite(g_t).all(1)
        better = finite & (ev_t.energy < cur_e) & ~done
        rel = (cur_e - ev_t.energy) / cur_e.abs().clamp(min=1e-12)
        iters = iters + (~done).long()
        cur = trial.select(better, cur)
        st = ev_t.state
        posed = tuple(torch.where(better.reshape((B,) + (1,) * (new.dim() - 1)), new, old)
                      for new, old in zip((st.keypoints, st.joints, st.rot_local), posed))
        if cur_ends is not None:
            cur_ends = torch.where(better[:, None, None, None], ev_t.ends, cur_ends)
        if not last:
            A = torch.where(better[:, None, None], A_t, A)
            g = torch.where(better[:, None], g_t, g)
        newly = better & (rel < rel_tol)
        cur_e = torch.where(better, ev_t.energy, cur_e)
        lam = torch.where(better, lam / 3, lam * 5).clamp(1e-7, 1e7)
        done = done | newly | (lam >= 1e7)
        if bool(done.all()):
            break
    return cur, SolveInfo(iters, done, cur_e, e0, posed=posed)


def solve_lbfgs(problem: FitProblem, params: FitParams, max_iter: int = 30) -> tuple[FitParams, SolveInfo]:
    """The paper's optimiser: torch.optim.LBFGS (lr 1.0, strong Wolfe line search) on the summed energy
    of all persons (collision between them evaluated jointly)."""
    x = params.vector().detach().clone().requires_grad_(True)
    opt = torch.optim.LBFGS([x], lr=1.0, max_iter=max_iter, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-9, tolerance_change=1e-12, history_size=20)
    with torch.no_grad():
        e0 = evaluate(problem, FitParams.from_vector(x)).energy
    evals = [0]

    def closure():
        opt.zero_grad()
        e = evaluate(problem, FitParams.from_vector(x)).energy.sum()
        e.backward()
        evals[0] += 1
        return e

    opt.step(closure)
    with torch.no_grad():
        out = FitParams.from_vector(x.detach())
        e = evaluate(problem, out).energy
    B = x.shape[0]
    state = opt.state[opt._params[0]]
    n_iter = int(state.get("n_iter", 0))
    return out, SolveInfo(torch.full((B,), n_iter), torch.full((B,), n_iter < max_iter), e, e0)


def with_stage(problem: FitProblem, keypoint_weight: torch.Tensor, prior_scale: float, collision_weight: float) -> FitProblem:
    """A copy of problem with one annealing stage's weights."""
    return replace(problem, keypoint_weight=keypoint_weight, priors=problem.priors.scaled(prior_scale),
                   collision_weight=collision_weight)
