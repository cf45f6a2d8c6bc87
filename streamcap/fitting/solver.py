"""The fitting problem of one frame (all persons in one batch) and its two solvers.

`FitProblem` holds what the energy needs (observations, weights, priors, references, collision
proxies); `evaluate(problem, params)` evaluates Eq. 8 per person from the pure terms of
`streamcap.fitting.energy` and `streamcap.body.collision` (autograd-differentiable: the paper
solver's L-BFGS uses it). `gauss_newton_system` computes the same energy and the Gauss-Newton
normal equations with analytic Jacobians (robust terms by IRLS weights, collision by its active
pairs) in compiled kernels (`streamcap.fitting.kinematics_kernels`, `energy_kernels`, `linalg_kernels`; tests check them against `evaluate` and
its autograd gradient); `solve_lm` is the streaming solver's damped Gauss-Newton
(Levenberg-Marquardt) over all persons at once, and `solve_lbfgs` the paper's optimiser
(torch.optim.LBFGS, lr 1, strong Wolfe).

Persons interact only through collision; inside one LM iteration each person sees the others'
capsules where they were at the start of the iteration (a Jacobi sweep), so every person's normal
equations stay independent; each is solved by eliminating the fingers' small blocks into the rest
and one Cholesky of that (`damped_step`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch

from streamcap.body.collision import Capsules, pairwise_penetration, pose_capsules_batch
from streamcap.body.priors import JOINT_LIMITS, GaussianMixturePrior
from streamcap.body.skeleton import NUM_JOINTS
from streamcap.fitting.energy import (BODY_POSE, HANDS, JAW_EYES, SHAPE_NORM_EPS, PriorWeights, data_term, geman_mcclure,
                                      pose_smoothness_term, prior_term, squared_norm, temporal_shape_term)
from streamcap.fitting.energy_kernels import DataTermInputs, collision_system, data_system, prior_system
from streamcap.fitting.kinematics_kernels import as_array
from streamcap.fitting.linalg_kernels import damped_solve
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
    smooth_pose: float | torch.Tensor = 0.0  # or (B,) per person
    smooth_transl: float | torch.Tensor = 0.0
    capsules: list[Capsules] | None = None
    collision_weight: float = 0.0
    self_collision: bool = True
    shape_free: torch.Tensor | None = None
    # the kernels' inputs derived from the fields above, made at the first Gauss-Newton system (the
    # solvers never change a problem; a changed copy comes from dataclasses.replace)
    _kernel_inputs: dict | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def num_betas(self) -> int:
        return self.kinematics.num_betas


@dataclass
class Evaluation:
    """energy (B,) and its terms (name -> (B,)), the kinematic state it came from, the posed capsules
    (B, N, 2, 3) and pairwise_penetration's (pen, s, t) when collision is on."""

    energy: torch.Tensor
    terms: dict[str, torch.Tensor]
    state: KinematicState
    ends: torch.Tensor | None
    contacts: tuple | None = None


def _collision(problem: FitProblem, ends: torch.Tensor, obstacles: torch.Tensor | None):
    """-> (energy (B,), pen, s, t) of `pairwise_penetration` (others' capsules from obstacles)."""
    pen, s, t = pairwise_penetration(ends, problem.capsules, obstacles, problem.self_collision)
    return problem.collision_weight * (pen * pen).flatten(1).sum(1), pen, s, t


def evaluate(problem: FitProblem, params: FitParams, obstacles: torch.Tensor | None = None) -> Evaluation:
    """Eq. 8 per person (B,) at params, differentiable (torch); obstacles: see `_collision`."""
    kin = problem.kinematics
    st = kin.forward(params.pose, params.transl, params.coeffs)
    kv = kin.keypoint_valid
    if problem.target3d is not None:
        w = problem.target3d[..., 3] * problem.keypoint_weight * kv
        r = st.keypoints - problem.target3d[..., :3].nan_to_num()
        data = (w * geman_mcclure(squared_norm(r), problem.sigma3d)).sum(1)
    else:
        uv, valid = project(st.keypoints, problem.rig)
        data = data_term(uv, valid & kv, problem.observed, problem.keypoint_weight, problem.sigma)
    S = problem.num_betas
    betas, expr = params.coeffs[:, :S], params.coeffs[:, S:]
    terms = {"data": data,
             "prior": prior_term(params.pose, betas, expr, problem.priors, problem.pose_prior),
             "shape": temporal_shape_term(betas, problem.betas_ref, problem.shape_mu),
             "smooth": pose_smoothness_term(params.pose, params.transl, problem.pose_ref, problem.transl_ref,
                                            problem.smooth_pose, problem.smooth_transl)}
    ends = contacts = None
    if problem.capsules is not None and problem.collision_weight > 0:
        ends = pose_capsules_batch(problem.capsules, st.rot_world, st.joints)
        terms["collision"], *contacts = _collision(problem, ends, obstacles)
    return Evaluation(sum(terms.values()), terms, st, ends, contacts)


def gauss_newton_system(problem: FitProblem, params: FitParams, obstacles: torch.Tensor | None = None,
                        energy_only: bool = False):
    """-> (Evaluation, A (B, n, n), g (B, n)): `evaluate`'s energy (same terms, same numbers to
    rounding), its Gauss-Newton approximation of the Hessian and its exact gradient (pose-blend-shape
    derivatives aside), not differentiable: the data term and collision by the compiled kernels,
    the other terms in closed form. energy_only: the Evaluation only (A, g None)."""
    kin = problem.kinematics
    st = kin.forward(params.pose, params.transl, params.coeffs)
    B = params.pose.shape[0]
    L = params.coeffs.shape[1]
    n = NP + 3 + L
    k = _kernel_inputs(problem, B)
    data = np.zeros(B)
    A_np = g_np = None
    if energy_only:
        data_system(as_array(st.keypoints), np.zeros((0, 0, 3, 3)), np.zeros((0, 0, 3, L)), kin.block_ptr,
                    kin.kernel_entries[3], k["data"], False, data, np.zeros((0, 0, 0)), np.zeros((0, 0)))
    else:
        jac = kin.jacobians(st)
        A_np, g_np = np.zeros((B, n, n)), np.zeros((B, n))
        data_system(as_array(st.keypoints), jac.pose_blocks, jac.keypoint_coeff, kin.block_ptr, kin.kernel_entries[3],
                    k["data"], True, data, A_np, g_np)
    terms = {"data": data, **_prior_system(params, k["prior"], A_np, g_np)}
    ends = contacts = None
    if problem.capsules is not None and problem.collision_weight > 0:
        ends = pose_capsules_batch(problem.capsules, st.rot_world, st.joints)
        collision, *contacts = _collision(problem, ends, obstacles)
        terms["collision"] = as_array(collision)
        if not energy_only and bool(contacts[0].gt(0).any()):
            other = ends if obstacles is None else obstacles
            collision_system(*(as_array(x) for x in contacts), as_array(ends), as_array(other),
                             problem.capsules[0].joint.numpy(), as_array(st.joints), jac.axes, jac.joint_coeff,
                             kin.ancestors, float(problem.collision_weight), A_np, g_np)
    energy = torch.from_numpy(sum(terms.values()))  # summed in numpy (the same order as evaluate)
    ev = Evaluation(energy, {name: torch.from_numpy(v) for name, v in terms.items()}, st, ends, contacts)
    if energy_only:
        return ev, None, None
    _fix_shape(A_np, g_np, problem)
    return ev, torch.from_numpy(A_np), torch.from_numpy(g_np)


def _kernel_inputs(problem: FitProblem, B: int) -> dict[str, tuple]:
    """The data and prior kernels' arguments that depend on the problem only (cached on it)."""
    if problem._kernel_inputs is not None:
        return problem._kernel_inputs
    kin = problem.kinematics
    n = NP + 3 + kin.num_coeffs
    S = problem.num_betas
    weight = as_array(problem.keypoint_weight * kin.keypoint_valid)
    if problem.target3d is not None:
        target, observed, sigma = as_array(problem.target3d.nan_to_num()), np.zeros((0, 0, 0, 3)), problem.sigma3d
    else:
        target, observed, sigma = np.zeros((0, 0, 4)), as_array(problem.observed), problem.sigma
    rig = problem.rig
    # persons whose betas are held fixed: no data rows for them (_fix_shape makes them identity)
    coeff_start = np.zeros(B, dtype=np.int64)
    if problem.shape_free is not None:
        coeff_start[~problem.shape_free.numpy()] = S
    pr = problem.priors
    l2 = np.zeros(n)
    l2[HANDS.start * 3:HANDS.stop * 3] = pr.hands
    l2[JAW_EYES.start * 3:JAW_EYES.stop * 3] = pr.jaw_eyes
    l2[NP + 3:NP + 3 + S] = pr.betas
    l2[NP + 3 + S:] = pr.expression
    # a writeable copy: numba compiles read-only arrays as another type
    per_person = lambda w: np.array(np.broadcast_to(np.asarray(w, dtype=np.float64), (B,)))  # noqa: E731
    if problem.betas_ref is not None:
        betas_ref, mu = as_array(problem.betas_ref), per_person(problem.shape_mu)
    else:
        betas_ref, mu = np.zeros((0, S)), np.zeros(0)
    if problem.pose_ref is not None:
        pose_ref, transl_ref = as_array(problem.pose_ref).reshape(B, NP), as_array(problem.transl_ref)
    else:
        pose_ref, transl_ref = np.zeros((0, NP)), np.zeros((0, 3))
    problem._kernel_inputs = {
        "data": DataTermInputs(*(as_array(x) for x in (rig.R, rig.t, rig.K, rig.dist)), observed, target, weight, float(sigma),
                               coeff_start),
        "prior": (BODY_POSE.start * 3, *_prior_arrays(problem.pose_prior), float(pr.body_pose), JOINT_LIMITS_ARRAY,
                  float(pr.joint_limits), l2, betas_ref, mu, SHAPE_NORM_EPS, pose_ref, transl_ref,
                  per_person(problem.smooth_pose), per_person(problem.smooth_transl))}
    return problem._kernel_inputs


def _prior_system(params: FitParams, inputs: tuple, A: np.ndarray | None, g: np.ndarray | None) -> dict[str, np.ndarray]:
    """The priors (Eq. 11), temporal shape (Eq. 13) and smoothness terms -> {"prior", "shape",
    "smooth"}: (B,) energies as `prior_term`, `temporal_shape_term` and `pose_smoothness_term`;
    with A (B, n, n) and g (B, n), adds their Hessians and gradients (compiled kernel; inputs:
    `_kernel_inputs`' "prior")."""
    B = params.pose.shape[0]
    out = {name: np.zeros(B) for name in ("prior", "shape", "smooth")}
    prior_system(as_array(params.vector()), *inputs, out["prior"], out["shape"], out["smooth"],
                 np.zeros((0, 0, 0)) if A is None else A, np.zeros((0, 0)) if g is None else g)
    return out


JOINT_LIMITS_ARRAY = np.ascontiguousarray(np.asarray(JOINT_LIMITS, dtype=np.float64).reshape(NP, 2))  # per pose column
_PRIOR_CACHE: dict[int, tuple] = {}


def _prior_arrays(prior: GaussianMixturePrior) -> tuple[np.ndarray, ...]:
    """The pose prior as float64 numpy: means (K, D), precision Cholesky factors (K, D, D), each
    component's constant -log w - 0.5 log det P (K,) and precisions L L^T (K, D, D) (cached), in
    prior_system's argument order."""
    Lc = prior.precisions_cholesky
    hit = _PRIOR_CACHE.get(id(Lc))
    if hit is None or hit[0] is not Lc:
        chol = as_array(Lc)
        const = as_array(-torch.log(prior.weights.double()) - 0.5 * prior.log_det_precision.double())
        hit = (Lc, (as_array(prior.means), chol, const, np.ascontiguousarray(chol @ chol.transpose(0, 2, 1))))
        _PRIOR_CACHE[id(Lc)] = hit
    return hit[1]


def _fix_shape(A: np.ndarray, g: np.ndarray, problem: FitProblem) -> None:
    """Hold betas of persons with shape_free False: their rows/columns of A (B, n, n) become
    identity, their gradient entries in g (B, n) 0."""
    if problem.shape_free is None:
        return
    S = problem.num_betas
    sl = slice(NP + 3, NP + 3 + S)
    held = np.flatnonzero(~problem.shape_free.numpy())
    if len(held):
        A[held, sl, :] = 0.0
        A[held, :, sl] = 0.0
        A[held, sl, sl] = np.eye(S)
        g[held, sl] = 0.0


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
    # the bookkeeping in numpy on the systems' arrays (a few dozen small ops per iteration; the
    # torch equivalents cost several times more), one LAPACK Cholesky per person
    B = params.pose.shape[0]
    # at the start point the others' capsules are where they are: no separate obstacle pass needed
    ev, A_t, g_t = gauss_newton_system(problem, params)
    A, g = A_t.numpy(), g_t.numpy()
    # the others' capsules where they are at the current accepted point (a Jacobi sweep)
    cur_ends = None if ev.ends is None or B < 2 else ev.ends
    e0 = ev.energy.numpy()
    cur_x = as_array(params.vector())
    cur_e = e0
    posed = tuple(x.numpy() for x in (ev.state.keypoints, ev.state.joints, ev.state.rot_local))
    lam = np.full(B, damping)
    done = np.zeros(B, dtype=bool)
    iters = np.zeros(B, dtype=np.int64)
    n = A.shape[1]
    cores = core_columns(problem, B, n)
    dx = np.zeros((B, n))
    for it in range(iterations):
        last = it == iterations - 1
        dx[:] = 0.0
        for b in np.flatnonzero(~done):
            damped_step(A[b], g[b], lam[b], cores[b], dx[b])
        trial_x = cur_x + dx
        trial = FitParams.from_vector(torch.from_numpy(trial_x))
        obstacles = cur_ends
        if last:  # the final trial needs its energy only
            ev_t, _, _ = gauss_newton_system(problem, trial, obstacles=obstacles, energy_only=True)
            finite_g = np.ones(B, dtype=bool)
        else:
            ev_t, A_t, g_t = gauss_newton_system(problem, trial, obstacles=obstacles)
            finite_g = np.isfinite(g_t.numpy()).all(1)
        e_t = ev_t.energy.numpy()
        better = np.isfinite(e_t) & finite_g & (e_t < cur_e) & ~done
        rel = (cur_e - e_t) / np.maximum(np.abs(cur_e), 1e-12)
        iters += ~done
        cur_x = np.where(better[:, None], trial_x, cur_x)
        st = ev_t.state
        posed = tuple(np.where(better.reshape((B,) + (1,) * (old.ndim - 1)), new.numpy(), old)
                      for new, old in zip((st.keypoints, st.joints, st.rot_local), posed))
        if cur_ends is not None:
            cur_ends = torch.where(torch.from_numpy(better)[:, None, None, None], ev_t.ends, cur_ends)
        newly = better & (rel < rel_tol)
        cur_e = np.where(better, e_t, cur_e)
        lam = np.clip(np.where(better, lam / 3, lam * 5), 1e-7, 1e7)
        done = done | newly | (lam >= 1e7)
        if not last:
            # the new systems, but the previous ones of persons rejected and still iterating (those
            # done need none): the fewest rows to copy
            keep = ~better & ~done
            if keep.any():
                A_t.numpy()[keep] = A[keep]
                g_t.numpy()[keep] = g[keep]
            A, g = A_t.numpy(), g_t.numpy()
        if done.all():
            break
    t = torch.from_numpy
    return FitParams.from_vector(t(cur_x)), SolveInfo(t(iters), t(done), t(cur_e), t(e0), posed=tuple(t(x) for x in posed))


# the fingers' pose columns (3 joints each, contiguous): no term couples two fingers (data: no
# keypoint hangs below two of them; priors and smoothness: per column; collision proxies: body parts)
_FINGER_SIZE = 9
_HAND_FINGERS = 5  # a hand's fingers couple with the same core columns (its arm chain, translation, shape)
_FINGER_STARTS = np.arange(HANDS.start * 3, HANDS.stop * 3, _FINGER_SIZE, dtype=np.int64)


def core_columns(problem: FitProblem, B: int, n: int) -> list[np.ndarray]:
    """Per person the columns of its system other than the hands' (betas held fixed left out too:
    `_fix_shape` made them identity rows with zero gradient, their step is 0)."""
    free, fixed = _core_columns(n, problem.num_betas)
    if problem.shape_free is None:
        return [free] * B
    return [free if f else fixed for f in problem.shape_free.tolist()]


_CORE_CACHE: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}


def _core_columns(n: int, num_betas: int) -> tuple[np.ndarray, np.ndarray]:
    """The core columns of an n-column system with free betas and with them held (cached)."""
    hit = _CORE_CACHE.get((n, num_betas))
    if hit is None:
        free = np.r_[0:HANDS.start * 3, HANDS.stop * 3:n].astype(np.int64)
        fixed = np.r_[0:HANDS.start * 3, HANDS.stop * 3:NP + 3, NP + 3 + num_betas:n].astype(np.int64)
        hit = _CORE_CACHE[(n, num_betas)] = (free, fixed)
    return hit


def damped_step(A: np.ndarray, g: np.ndarray, lam: float, core: np.ndarray, dx: np.ndarray) -> None:
    """Writes into dx (n,) the solution of (A + lam (diag A + 1e-6) + 1e-9) dx = -g (A (n, n)
    symmetric; dx left 0 where that is not positive definite). Block elimination: each finger's
    pose block (9 columns, coupled only with its arm chain, the translation and the shape) is
    factored on its own and eliminated into the core columns' Schur complement, which one Cholesky
    solves: the solution of one Cholesky of the whole (permuted) system with about a seventh of its
    flops, all in one compiled call (`damped_solve`). Falls back to the whole system if two fingers'
    block is not zero."""
    damped_solve(A, g, float(lam), core, _FINGER_STARTS, _FINGER_SIZE, _HAND_FINGERS, dx)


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
