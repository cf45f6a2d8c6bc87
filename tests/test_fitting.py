"""Multi-view body fitting: energy terms, analytic Jacobians, both solvers, the per-track fitter."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from streamcap.body import load_model
from streamcap.body.collision import build_capsules, capsule_penetration, pose_capsules
from streamcap.body.priors import load_pose_prior
from streamcap.body.skeleton import JOINT_NAMES
from streamcap.cameras.triangulation import triangulate
from streamcap.engine.fit_stage import EngineFitter
from streamcap.fitting import (FitParams, FitProblem, FitterConfig,
                               KeypointKinematics, MultiPersonFitter, PersonObservation, PriorWeights, data_term,
                               evaluate, gauss_newton_system, geman_mcclure, part_weights, pose_smoothness_term,
                               prior_term, solve_lbfgs, solve_lm, temporal_shape_term)
from streamcap.fitting.energy_kernels import _project_point
from streamcap.fitting.solver import core_columns, damped_step
from streamcap.fitting.projection import RigTensors, project
from streamcap.results import FitStatus
from streamcap.studio import make_rig, render_scene

REPO = Path(__file__).resolve().parents[1]
D = torch.float64


@pytest.fixture(scope="module")
def model():
    return load_model("default", num_betas=10, num_expression=10)


@pytest.fixture(scope="module")
def kin(model):
    return KeypointKinematics(model)


@pytest.fixture(scope="module")
def capture(model):
    return render_scene("hug", num_people=2, num_views=8, num_frames=60, seed=0, model=model, detector="clean")


def _observations(capture, f):
    out = []
    for pid, kp2 in capture.labelled_keypoints2d(f).items():
        tri = triangulate(capture.rig, kp2, min_views=2, outlier_px=25.0, min_confidence=0.1)
        out.append(PersonObservation(pid, kp2, np.concatenate([tri.points, tri.confidence[:, None]], 1)))
    return out


def _random_params(kin, batch, seed, scale=0.3):
    g = torch.Generator().manual_seed(seed)
    pose = torch.randn(batch, 55, 3, generator=g, dtype=D) * scale
    pose[:, 0] = torch.tensor([np.pi / 2, 0, 0], dtype=D)  # y-up model upright in a z-up world
    transl = torch.randn(batch, 3, generator=g, dtype=D) * 0.3 + torch.tensor([0, 0, 1.0], dtype=D)
    return FitParams(pose, transl, torch.randn(batch, kin.num_coeffs, generator=g, dtype=D) * 0.5)


# ---------------------------------------------------------------- energy terms, hand-computed
def test_geman_mcclure_and_data_term_hand_computed():
    assert float(geman_mcclure(torch.tensor(100.0 ** 2), 100.0)) == pytest.approx(0.5)
    assert float(geman_mcclure(torch.tensor(0.0))) == 0.0
    uv = torch.zeros(1, 2, 135, 2, dtype=D)
    obs = torch.zeros(1, 2, 135, 3, dtype=D)
    obs[0, 0, 0] = torch.tensor([30.0, 40.0, 0.5])  # body point, |r| = 50 px, conf 0.5
    obs[0, 1, 30] = torch.tensor([100.0, 0.0, 1.0])  # hand point, |r| = 100 px
    obs[0, 1, 100] = torch.tensor([10.0, 0.0, 1.0])  # face point, weight 0 below
    valid = torch.ones(1, 2, 135, dtype=torch.bool)
    gamma = part_weights(1.0, 2.0, 0.0)
    expected = 0.5 * 1.0 * (2500 / (10000 + 2500)) + 1.0 * 2.0 * 0.5
    assert float(data_term(uv, valid, obs, gamma, sigma=100.0)[0]) == pytest.approx(expected)
    valid[0, 1, 30] = False  # behind the camera: no contribution
    assert float(data_term(uv, valid, obs, gamma)[0]) == pytest.approx(0.5 * 0.2)


def test_shape_smoothness_and_prior_terms_hand_computed():
    betas = torch.tensor([[3.0, 4.0]], dtype=D)
    e = temporal_shape_term(betas, torch.zeros(1, 2, dtype=D), mu=50.0, eps=0.01)
    assert float(e[0]) == pytest.approx(50 * (np.sqrt(25 + 1e-4) - 0.01))
    assert float(temporal_shape_term(betas, None)[0]) == 0.0
    pose = torch.zeros(1, 55, 3, dtype=D)
    ref = pose.clone()
    ref[0, 3, 1] = 0.2
    e = pose_smoothness_term(pose, torch.zeros(1, 3, dtype=D), ref, torch.ones(1, 3, dtype=D), 2.0, 3.0)
    assert float(e[0]) == pytest.approx(2.0 * 0.04 + 3.0 * 3)
    # the L2 parts of Eq. 11: hands at 0.1 rad (inside the joint limits) add lambda_h * 90 * 0.01
    w = PriorWeights(hands=0.5, betas=0.25, expression=0.0)
    hands = pose.clone()
    hands[0, 25:55] = 0.1
    z = torch.zeros(1, 10, dtype=D)
    d = prior_term(hands, z, z, w) - prior_term(pose, z, z, w)
    assert float(d[0]) == pytest.approx(0.5 * 90 * 0.01)
    d = prior_term(pose, torch.full((1, 10), 2.0, dtype=D), z, w) - prior_term(pose, z, z, w)
    assert float(d[0]) == pytest.approx(0.25 * 40)


@pytest.mark.parametrize("distortion", [0.05, 0.0])  # 0: the pinhole fast path
def test_projection_matches_rig_and_its_jacobian(distortion):
    rig = make_rig(4, distortion=distortion, seed=2)
    rt = RigTensors.from_rig(rig)
    assert rt.distorted == (distortion != 0)
    X = torch.tensor(np.random.default_rng(0).normal([0, 0, 1], 0.4, (1, 20, 3)), dtype=D)
    uv, valid = project(X, rt)
    assert valid.all()
    assert np.allclose(uv[0].numpy(), rig.project(X[0].numpy()), atol=1e-9)
    # the streaming solver's compiled projection: same pixels, and its Jacobian is autograd's of project
    auto = torch.autograd.functional.jacobian(lambda x: project(x, rt)[0], X, vectorize=True)  # (1,V,N,2,1,N,3)
    R, t, K, dist = (x.numpy() for x in (rt.R, rt.t, rt.K, rt.dist))
    jac = np.zeros((2, 3))
    for v in range(len(rt)):
        for n in range(20):
            u, w, ok = _project_point(X[0, n].numpy(), R[v], t[v], K[v], dist[v], jac)
            assert ok and np.allclose([u, w], uv[0, v, n].numpy(), atol=1e-9)
            assert np.allclose(jac, auto[0, v, n, :, 0, n].numpy(), atol=1e-6)
    assert not _project_point(np.array([0.0, 0.0, -5.0]) @ R[0] - t[0] @ R[0], R[0], t[0], K[0], dist[0], jac)[2]


# ---------------------------------------------------------------- kinematics
@pytest.fixture(scope="module")
def smplx_model(tmp_path_factory):
    name = "make_synthetic_smplx"
    spec = importlib.util.spec_from_file_location(name, REPO / "tools" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    path = mod.write_synthetic_smplx(tmp_path_factory.mktemp("smplx_fit"), "npz")
    return load_model(path, dtype=D)


@pytest.mark.parametrize("which", ["default", "smplx"])
def test_kinematics_equal_the_model_and_jacobians_are_exact(which, model, smplx_model):
    m = smplx_model if which == "smplx" else load_model("default", dtype=D, num_betas=10, num_expression=10)
    k = KeypointKinematics(m)
    p = _random_params(k, 2, seed=1)
    ref = m.forward_full_pose(p.coeffs, p.pose, p.transl, keypoints_only=True)
    st = k.forward(p.pose, p.transl, p.coeffs)  # nothing requires grad: the compiled kernel
    assert torch.allclose(st.keypoints, ref.keypoints, atol=1e-9)
    assert torch.allclose(st.joints, ref.joints, atol=1e-9)
    differentiable = k.forward(p.pose.clone().requires_grad_(True), p.transl, p.coeffs)  # the torch ops
    assert differentiable.keypoints.requires_grad
    for name in ("keypoints", "joints", "rot_world", "rot_local", "q", "a"):
        assert torch.allclose(getattr(differentiable, name).detach(), getattr(st, name), atol=1e-12), name
    k.has_posedirs = False  # the analytic pose Jacobian leaves out the pose blend shapes' derivative
    st = k.forward(p.pose, p.transl, p.coeffs)
    auto = torch.autograd.functional.jacobian(lambda x: k.forward(x, p.transl, p.coeffs).keypoints, p.pose, vectorize=True)
    auto = torch.stack([auto[b, :, :, b] for b in range(2)])
    assert torch.allclose(k.pose_jacobian(st), auto, atol=1e-9)
    auto = torch.autograd.functional.jacobian(lambda c: k.forward(p.pose, p.transl, c).keypoints, p.coeffs, vectorize=True)
    auto = torch.stack([auto[b, :, :, b] for b in range(2)])
    assert torch.allclose(k.coeff_jacobian(st), auto, atol=1e-9)


@pytest.mark.parametrize("mode", ["pinhole", "distorted", "target3d"])
def test_gauss_newton_gradient_is_the_energy_gradient(mode, kin, model, capture):
    """g of the normal equations equals autograd's gradient of Eq. 8 (default model: no pose blends),
    and the system's energy is evaluate's, for 2D detections through pinhole or distorted cameras
    and for the 3D initialisation's targets."""
    obs = torch.as_tensor(np.stack([o.keypoints2d for o in _observations(capture, 30)]))
    gt = [capture.truth[30].people[i].params for i in (0, 1)]
    p0 = _params_from_truth(gt, kin)
    g = torch.Generator().manual_seed(3)
    p0 = FitParams(p0.pose + 0.05 * torch.randn(p0.pose.shape, generator=g, dtype=D), p0.transl + 0.02, p0.coeffs + 0.1)
    caps = [build_capsules(model.data, np.zeros(10)) for _ in range(2)]
    ref = p0.clone()
    rig = RigTensors.from_rig(capture.rig)
    if mode == "distorted":
        rig = RigTensors(rig.K, rig.R, rig.t, torch.tensor([0.05, -0.02, 0.001, -0.002, 0.01], dtype=D).expand(len(rig), 5),
                         rig.names)
    target3d = None
    if mode == "target3d":
        gt3 = np.stack([capture.truth[30].people[i].keypoints3d for i in (0, 1)])
        target3d = torch.as_tensor(gt3 + np.random.default_rng(4).normal(0, 0.03, gt3.shape) * (gt3[..., 3:] > 0))
    prob = FitProblem(kin, rig, obs, part_weights(1, 2, 2), PriorWeights(), load_pose_prior(), target3d=target3d,
                      betas_ref=p0.coeffs[:, :10] - 0.2, pose_ref=ref.pose + 0.01, transl_ref=ref.transl,
                      smooth_pose=torch.tensor([0.1, 0.3], dtype=D), smooth_transl=1.0, capsules=caps, collision_weight=100.0,
                      self_collision=True)
    obstacles = torch.cat([pose_capsules(c, *_fk(kin, p0, b)) for b, c in enumerate(caps)]).detach()
    solve_lm(prob, p0, iterations=1)  # the LM path (inference mode) first: autograd must still work after it
    ev, A, grad = gauss_newton_system(prob, p0, obstacles=obstacles)
    assert float(ev.terms["collision"].sum()) > 0, "the test must exercise the collision term"
    x = p0.vector().clone().requires_grad_(True)
    ref = evaluate(prob, FitParams.from_vector(x), obstacles=obstacles)
    ref.energy.sum().backward()
    assert torch.allclose(grad, x.grad, rtol=1e-6, atol=1e-8 * float(x.grad.abs().max()))
    assert torch.all(torch.linalg.eigvalsh(A) > -1e-9)  # a Gauss-Newton matrix is positive semi-definite
    # the system's energy is evaluate's, term by term (the streaming solver accepts steps on it)
    only, _, _ = gauss_newton_system(prob, p0, obstacles=obstacles, energy_only=True)
    assert ref.terms.keys() == ev.terms.keys() == only.terms.keys()
    for name, value in ref.terms.items():
        assert float(value.detach().abs().max()) > 0, f"the test must exercise the {name} term"
        assert torch.allclose(ev.terms[name], value.detach(), rtol=1e-9, atol=1e-12), name
        assert torch.allclose(only.terms[name], value.detach(), rtol=1e-9, atol=1e-12), name


def test_damped_step_is_the_dense_solution(kin, model, capture):
    """The LM step's block elimination (fingers into the core) solves the same damped system as one
    dense solve, with free or held betas; coupled fingers take the dense path; a system that is not
    positive definite gives no step."""
    obs = torch.as_tensor(np.stack([o.keypoints2d for o in _observations(capture, 30)]))
    p0 = _params_from_truth([capture.truth[30].people[i].params for i in (0, 1)], kin)
    g = torch.Generator().manual_seed(5)
    p0 = FitParams(p0.pose + 0.05 * torch.randn(p0.pose.shape, generator=g, dtype=D), p0.transl + 0.02, p0.coeffs)
    caps = [build_capsules(model.data, np.zeros(10)) for _ in range(2)]
    prob = FitProblem(kin, RigTensors.from_rig(capture.rig), obs, part_weights(1, 2, 2), PriorWeights(), load_pose_prior(),
                      betas_ref=p0.coeffs[:, :10], capsules=caps, collision_weight=100.0,
                      shape_free=torch.tensor([True, False]))
    _, A, grad = gauss_newton_system(prob, p0)
    A, grad = A.numpy(), grad.numpy()
    n = A.shape[1]
    cores = core_columns(prob, 2, n)
    assert len(cores[1]) < len(cores[0])  # held betas leave the system
    lam = 1e-3
    for b in range(2):
        for system in ("as built", "fingers coupled"):
            Ab = A[b].copy()
            if system == "fingers coupled":  # left index finger with the right thumb: elimination must not apply
                Ab[80, 160] = Ab[160, 80] = 0.01 * Ab[80, 80]
            M = Ab + np.diag(lam * (np.diag(Ab) + 1e-6) + 1e-9)
            ref = -np.linalg.solve(M, grad[b])
            dx = np.zeros(n)
            damped_step(Ab, grad[b], lam, cores[b], dx)
            assert np.abs(ref).max() > 0
            np.testing.assert_allclose(dx, ref, rtol=0, atol=1e-9 * np.abs(ref).max())
    dx = np.zeros(n)
    damped_step(-np.eye(n), grad[0], lam, cores[0], dx)
    assert not dx.any()
    # fingers positive definite but the core's Schur complement not (the Cholesky's failure path),
    # with the fingers apart and coupled (the whole system's Cholesky)
    for coupled in (False, True):
        M = np.eye(n)
        M[0, 0] = -1.0
        if coupled:
            M[80, 160] = M[160, 80] = 0.01
        damped_step(M, grad[0], lam, cores[0], dx)
        assert not dx.any()
        M[0, 0] = 1.0  # the same system positive definite: a step
        damped_step(M, grad[0], lam, cores[0], dx)
        assert dx.any()
        dx[:] = 0.0


def test_reprojection_quality_is_the_projected_error(model, capture):
    """The fitter's per-part reprojection error (compiled) is the mean pixel distance of the
    projected keypoints to the confident detections, as `project` gives it."""
    fitter = MultiPersonFitter(model, capture.rig, FitterConfig())
    obs = np.stack([o.keypoints2d for o in _observations(capture, 12)])
    obs[0, 2, :30, 2] = 0.05  # under min_confidence: not counted
    obs[1, :, 67:, 2] = 0.0  # no face seen
    kp = np.stack([capture.truth[12].people[i].keypoints3d[:, :3] for i in (0, 1)])
    kp = kp + np.random.default_rng(7).normal(0, 0.01, kp.shape)
    uv, valid = project(torch.as_tensor(kp), fitter.rig_t)
    err = np.linalg.norm(uv.numpy() - obs[..., :2], axis=-1)
    ok = valid.numpy() & (obs[..., 2] > fitter.config.min_confidence)
    got = fitter._reprojection(kp, obs)
    for b in range(2):
        for name, part in (("body", slice(0, 25)), ("hands", slice(25, 67)), ("face", slice(67, 135))):
            m = ok[b, :, part]
            value = got[b][f"reprojection_{name}_px"]
            if m.any():
                assert value == pytest.approx(err[b, :, part][m].mean(), rel=1e-9)
            else:
                assert np.isnan(value)
    assert np.isnan(got[1]["reprojection_face_px"]) and np.isfinite(got[0]["reprojection_body_px"])


def _fk(kin, p, b):
    st = kin.forward(p.pose[b:b + 1], p.transl[b:b + 1], p.coeffs[b:b + 1])
    return st.rot_world, st.joints


def _params_from_truth(params: list[dict], kin) -> FitParams:
    pose, transl, coeffs = [], [], []
    for pr in params:
        pose.append(np.concatenate([pr["global_orient"], pr["body_pose"], pr["jaw_pose"], pr["leye_pose"], pr["reye_pose"],
                                    pr["left_hand_pose"], pr["right_hand_pose"]]).reshape(55, 3))
        transl.append(pr["transl"])
        coeffs.append(np.concatenate([pr["betas"][:10], pr["expression"][:kin.num_coeffs - 10]]))
    return FitParams(*(torch.as_tensor(np.stack(x), dtype=D) for x in (pose, transl, coeffs)))


# ---------------------------------------------------------------- solvers and fitter
def test_streaming_fit_recovers_exact_keypoints(model, capture):
    fitter = MultiPersonFitter(model, capture.rig, FitterConfig())
    for f in (0, 1):
        res = fitter.fit_frame(_observations(capture, f), capture.frames[f].timestamp_ns)
    for r in res:
        assert r.status == FitStatus.FITTED
        gt_joints = capture.people.joints[r.track_id, 1]
        err = np.linalg.norm(r.joints3d[:22] - gt_joints[:22], axis=1).mean()
        assert err < 0.005, f"body joint error {err * 1000:.1f} mm"
        assert r.quality["reprojection_body_px"] < 1.0
        q = r.local_rotations
        assert q.shape == (55, 4) and np.allclose(np.linalg.norm(q, axis=1), 1.0)
        assert set(r.params) >= {"global_orient", "body_pose", "left_hand_pose", "betas", "expression", "transl"}


def test_a_birth_budget_fits_one_new_person_per_frame_and_the_other_later(model, capture):
    """max_births (a live engine's frame budget): with 1, of two people new in frame 0 one is fitted
    and the other is left to the engine (None); with 0 in frame 1 it waits again while the first
    is fitted warm; with 1 in frame 2 it is fitted like a birth."""
    fitter = MultiPersonFitter(model, capture.rig, FitterConfig())
    obs0 = _observations(capture, 0)
    first = fitter.fit_frame(obs0, capture.frames[0].timestamp_ns, max_births=1)
    assert sorted(r is None for r in first) == [False, True]
    deferred = next(o.track_id for o, r in zip(obs0, first) if r is None)
    assert next(r for r in first if r is not None).status == FitStatus.FITTED and deferred not in fitter.tracks
    waiting = fitter.fit_frame(_observations(capture, 1), capture.frames[1].timestamp_ns, max_births=0)
    assert [r is None for r in waiting] == [o.track_id == deferred for o in obs0]
    assert next(r for r in waiting if r is not None).status == FitStatus.FITTED and deferred not in fitter.tracks
    second = fitter.fit_frame(_observations(capture, 2), capture.frames[2].timestamp_ns, max_births=1)
    assert [r.status for r in second] == [FitStatus.FITTED, FitStatus.FITTED]
    late = next(r for r in second if r.track_id == deferred)
    err = np.linalg.norm(late.joints3d[:22] - capture.people.joints[deferred, 2][:22], axis=1).mean()
    assert err < 0.005, f"the deferred birth's body joint error {err * 1000:.1f} mm"


def test_paper_solver_lbfgs_reduces_the_energy(kin, capture):
    obs = torch.as_tensor(_observations(capture, 10)[0].keypoints2d[None])
    gt = _params_from_truth([capture.truth[10].people[0].params], kin)
    start = FitParams(gt.pose + 0.05, gt.transl + 0.03, gt.coeffs)
    prob = FitProblem(kin, RigTensors.from_rig(capture.rig), obs, part_weights(1, 0, 0), PriorWeights().scaled(0.1),
                      load_pose_prior())
    out, info = solve_lbfgs(prob, start, max_iter=15)
    assert float(info.energy[0]) < 0.2 * float(info.energy0[0])
    st0 = kin.forward(gt.pose, gt.transl, gt.coeffs)
    st = kin.forward(out.pose, out.transl, out.coeffs)
    assert float((st.joints - st0.joints)[0, :22].norm(dim=-1).mean()) < 0.03


def test_warm_start_converges_in_fewer_iterations_than_cold(model, kin, capture):
    fitter = MultiPersonFitter(model, capture.rig, FitterConfig())
    fitter.fit_frame(_observations(capture, 20), capture.frames[20].timestamp_ns)
    obs21 = _observations(capture, 21)
    warm = fitter._predict(fitter.tracks[obs21[0].track_id], None, capture.frames[21].timestamp_ns * 1e-9)
    cold = fitter._init_from_3d(obs21[0].keypoints3d)
    prob = FitProblem(kin, fitter.rig_t, torch.as_tensor(obs21[0].keypoints2d[None]), part_weights(1, 2, 2),
                      FitterConfig().priors, fitter.pose_prior)
    _, info_w = solve_lm(prob, warm, iterations=15, rel_tol=1e-4)
    _, info_c = solve_lm(prob, cold, iterations=15, rel_tol=1e-4)
    assert bool(info_w.converged[0])
    assert int(info_w.iterations[0]) < int(info_c.iterations[0])
    assert float(info_w.energy[0]) <= float(info_c.energy[0]) * 1.01


def test_pose_rate_brings_the_prediction_closer_to_the_next_fit(model, kin, capture):
    """The warm start carries the track's pose rate: it lands closer to the frame's solution."""
    fitter = MultiPersonFitter(model, capture.rig, FitterConfig(pose_velocity=1.0))
    errors = {1.0: [], 0.0: []}
    for f in range(30, 40):
        preds = {}
        for rate in errors:
            fitter.config.pose_velocity = rate
            for pid, tr in fitter.tracks.items():
                pred = fitter._predict(tr, None, capture.frames[f].timestamp_ns * 1e-9)
                preds[rate, pid] = kin.forward(pred.pose, pred.transl, pred.coeffs).joints[0, :22].numpy()
        fitter.config.pose_velocity = 1.0
        for r in fitter.fit_frame(_observations(capture, f), capture.frames[f].timestamp_ns):
            if f >= 32:  # the track has a pose rate
                for rate in errors:
                    errors[rate].append(np.linalg.norm(preds[rate, r.track_id] - r.joints3d[:22], axis=1).mean())
    with_rate, without = np.mean(errors[1.0]), np.mean(errors[0.0])
    assert with_rate < 0.8 * without, (with_rate, without)


def test_temporal_shape_term_reduces_frame_to_frame_shape_change(model):
    cap = render_scene("walk", num_people=1, num_views=4, num_frames=60, seed=4, model=model)  # noisy detector
    changes = {}
    for mu in (0.0, 50.0):
        cfg = FitterConfig(shape_mu=mu, shape_frames=1000)
        fitter = MultiPersonFitter(model, cap.rig, cfg)
        betas = []
        for f in range(0, 8):
            r = fitter.fit_frame(_observations(cap, f), cap.frames[f].timestamp_ns)[0]
            if r.status == FitStatus.FITTED:
                betas.append(r.params["betas"])
        b = np.stack(betas)
        changes[mu] = float(np.linalg.norm(np.diff(b, axis=0), axis=1).mean())
    assert changes[50.0] < 0.5 * changes[0.0], changes


def test_collision_separates_interpenetrating_people_keeping_reprojection(model, kin):
    """Two people whose detections put them 4 cm inside each other: the collision term pushes them
    apart at a small reprojection cost."""
    rig = make_rig(8, seed=1)
    rt = RigTensors.from_rig(rig)
    pose = torch.zeros(2, 55, 3, dtype=D)
    pose[:, 0] = torch.tensor([np.pi / 2, 0, 0], dtype=D)  # upright
    for b in range(2):
        pose[b, JOINT_NAMES.index("left_shoulder"), 2] = -1.2  # arms down
        pose[b, JOINT_NAMES.index("right_shoulder"), 2] = 1.2
    caps = [build_capsules(model.data, np.zeros(10)) for _ in range(2)]
    coeffs = torch.zeros(2, kin.num_coeffs, dtype=D)
    # side by side, hips and hands overlapping
    gap = None
    for dx in np.linspace(0.5, 0.2, 31):
        transl = torch.tensor([[0.0, 0, 1.0], [dx, 0, 1.0]], dtype=D)
        st = kin.forward(pose, transl, coeffs)
        ends = pose_capsules(caps[0], st.rot_world, st.joints)
        pen = float(capsule_penetration(ends[:1], caps[0].radius, ends[1:], caps[1].radius).max())
        if pen > 0.04:
            gap = transl
            break
    assert gap is not None
    st = kin.forward(pose, gap, coeffs)
    uv, _ = project(st.keypoints, rt)
    obs = torch.cat([uv, torch.ones_like(uv[..., :1])], -1)
    start = FitParams(pose.clone(), gap.clone(), coeffs.clone())
    result = {}
    for w in (0.0, 1000.0):
        prob = FitProblem(kin, rt, obs, part_weights(1, 2, 2), FitterConfig().priors, load_pose_prior(),
                          capsules=caps, collision_weight=w, self_collision=False)
        out, _ = solve_lm(prob, start, iterations=15)
        s = kin.forward(out.pose, out.transl, out.coeffs)
        ends = [pose_capsules(caps[b], s.rot_world[b:b + 1], s.joints[b:b + 1]) for b in range(2)]
        pen = float(capsule_penetration(ends[0], caps[0].radius, ends[1], caps[1].radius).max())
        uvf, _ = project(s.keypoints, rt)
        reproj = float((uvf - uv).norm(dim=-1).mean())
        result[w] = (pen, reproj)
    assert result[1000.0][0] < 0.5 * result[0.0][0], result
    assert result[1000.0][1] < 6.0, result


def test_degenerate_frames_are_predicted_and_never_nan(model, capture):
    fitter = MultiPersonFitter(model, capture.rig, FitterConfig())
    obs = _observations(capture, 5)
    fitter.fit_frame(obs, capture.frames[5].timestamp_ns)
    t6 = capture.frames[6].timestamp_ns
    one_view = obs[0].keypoints2d.copy()
    one_view[1:] = 0.0
    nan_frame = np.full_like(obs[1].keypoints2d, np.nan)
    res = fitter.fit_frame([PersonObservation(obs[0].track_id, one_view, obs[0].keypoints3d),
                            PersonObservation(obs[1].track_id, nan_frame, None)], t6)
    assert [r.status for r in res] == [FitStatus.PREDICTED, FitStatus.PREDICTED]
    # a handful of confident keypoints in every view is not enough either
    few = obs[0].keypoints2d.copy()
    few[:, 3:, 2] = 0.0
    # a brand-new person seen once, without a triangulation, cannot be fitted
    res += fitter.fit_frame([PersonObservation(obs[0].track_id, few, None),
                             PersonObservation(99, obs[1].keypoints2d, None)], t6)
    assert [r.status for r in res[2:]] == [FitStatus.PREDICTED, FitStatus.PREDICTED] and res[3].params == {}
    # garbage detections far from the body: rolled back to the prediction, not fitted
    garbage = obs[0].keypoints2d.copy()
    garbage[..., :2] = np.random.default_rng(0).uniform(0, 1280, garbage[..., :2].shape)
    res += fitter.fit_frame([PersonObservation(obs[0].track_id, garbage, obs[0].keypoints3d)], t6)
    assert res[-1].status in (FitStatus.ROLLED_BACK, FitStatus.PREDICTED)
    for r in res:
        assert np.isfinite(r.keypoints3d).all()
        for v in r.params.values():
            assert np.isfinite(v).all()
        if r.local_rotations is not None:
            assert np.isfinite(r.local_rotations).all() and np.isfinite(r.joints3d).all()
    # the track was not poisoned: the next good frame fits again
    nxt = fitter.fit_frame(_observations(capture, 7), capture.frames[7].timestamp_ns)
    assert all(r.status == FitStatus.FITTED for r in nxt)


def test_engine_fitter_produces_person_fits(model, capture):
    class Tracked:  # what the tracker hands the fit stage
        def __init__(self, o, names):
            self.track_id = o.track_id
            self.detections = {}
            self.keypoints3d = o.keypoints3d
            self.root_velocity = np.zeros(3)
            for v, name in enumerate(names):
                for i, lab in enumerate(capture.truth[0].labels[name]):
                    if lab == o.track_id:
                        self.detections[name] = i

    ef = EngineFitter("streaming", "default")
    ef._model = model
    ef.set_rig(capture.rig)
    people = [Tracked(o, capture.rig.names) for o in _observations(capture, 0)]
    fits = ef.fit(people, capture.frames[0])
    assert [f.status for f in fits] == [FitStatus.FITTED] * 2
    f = fits[0]
    assert f.keypoints3d.shape == (135, 4) and f.local_rotations.shape == (55, 4) and f.joints3d.shape == (55, 3)
    assert isinstance(f.quality["views_used"], int) and f.quality["views_used"] == 8
    assert isinstance(f.quality["converged"], bool)
    with pytest.raises(RuntimeError, match="set_rig"):
        EngineFitter().fit(people, capture.frames[0])
