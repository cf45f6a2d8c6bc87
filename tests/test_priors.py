"""Pose and shape priors (streamcap/body/priors.py) and the pose-prior learner's retargeting."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from streamcap.body import priors
from streamcap.body.rotations import axis_angle_to_matrix
from streamcap.body.skeleton import JOINT_NAMES, PARENTS

J = {n: i for i, n in enumerate(JOINT_NAMES)}


def _pose(**joint_rotvecs) -> torch.Tensor:
    p = torch.zeros(1, 55, 3, dtype=torch.float64)
    for name, rv in joint_rotvecs.items():
        p[0, J[name]] = torch.tensor(rv, dtype=torch.float64)
    return p


# ------------------------------------------------------------------------------ joint limits

def test_joint_limits_zero_in_range_and_squared_excess_outside():
    assert priors.joint_limit_penalty(_pose()).item() == 0.0
    assert priors.joint_limit_penalty(_pose(left_knee=(1.5, 0, 0))).item() == 0.0
    # knee flexion limit is 2.6 rad: 3.0 exceeds it by 0.4; hyperextension -0.5 by 0.4 too.
    assert priors.joint_limit_penalty(_pose(left_knee=(3.0, 0, 0))).item() == pytest.approx(0.16)
    assert priors.joint_limit_penalty(_pose(right_knee=(-0.5, 0, 0))).item() == pytest.approx(0.16)
    # two excesses add up.
    both = _pose(left_knee=(3.0, 0, 0), jaw=(0.8, 0, 0))  # jaw opens at most 0.6
    assert priors.joint_limit_penalty(both).item() == pytest.approx(0.16 + 0.04)


def test_right_limits_mirror_left():
    t = priors.JOINT_LIMITS
    for name in JOINT_NAMES:
        if name.startswith("left_"):
            l, r = t[J[name]], t[J[name.replace("left_", "right_")]]
            np.testing.assert_array_equal(r[0], l[0])
            np.testing.assert_array_equal(r[1:], -l[1:, ::-1])
    # left hip abduction (+z) up to 1.0, right hip abducts towards -z.
    assert priors.joint_limit_penalty(_pose(left_hip=(0, 0, 0.9))).item() == 0.0
    assert priors.joint_limit_penalty(_pose(right_hip=(0, 0, -0.9))).item() == 0.0
    assert priors.joint_limit_penalty(_pose(right_hip=(0, 0, 0.9))).item() == pytest.approx(0.09)


def _fk_child_offset(joint: str, child: str, rotvec) -> np.ndarray:
    """Direction of a child bone after rotating `joint` (world-aligned rest frames)."""
    from streamcap.body.default_model import load_default_model_data

    d = load_default_model_data()
    joints = d.J_regressor @ d.v_template
    bone = joints[J[child]] - joints[J[joint]]
    return Rotation.from_rotvec(rotvec).apply(bone)


def test_limit_signs_match_anatomy():
    # Sign rules the table is written in: flexion directions on the actual skeleton.
    knee = _fk_child_offset("left_knee", "left_ankle", (1.0, 0, 0))
    assert knee[2] < -0.2  # +x knee rotation swings the shank backwards (flexion)
    hip = _fk_child_offset("left_hip", "left_knee", (-1.0, 0, 0))
    assert hip[2] > 0.2  # -x hip rotation swings the thigh forwards (flexion)
    elbow = _fk_child_offset("left_elbow", "left_wrist", (0, -1.0, 0))
    assert elbow[2] > 0.1  # -y left elbow rotation brings the forearm forwards (flexion)
    # ... and the table allows those directions while penalising the opposite ones.
    assert priors.joint_limit_penalty(_pose(left_knee=(1.0, 0, 0), left_hip=(-1.0, 0, 0), left_elbow=(0, -1.0, 0))).item() == 0
    assert priors.joint_limit_penalty(_pose(left_elbow=(0, 1.0, 0))).item() > 0.5


def test_joint_limit_penalty_is_batched_differentiable_and_checks_shape():
    p = torch.zeros(3, 55, 3, dtype=torch.float64)
    p[1, J["left_knee"], 0] = 3.0
    p.requires_grad_(True)
    cost = priors.joint_limit_penalty(p)
    assert cost.shape == (3,) and cost[0] == 0 and cost[2] == 0 and cost[1] > 0
    cost.sum().backward()
    assert p.grad[1, J["left_knee"], 0].item() == pytest.approx(2 * 0.4)
    with pytest.raises(ValueError, match=r"\(B, 55, 3\)"):
        priors.joint_limit_penalty(torch.zeros(2, 21, 3))


def test_l2_prior():
    x = torch.tensor([[1.0, 2.0], [0.0, 0.0]])
    np.testing.assert_allclose(priors.l2_prior(x).numpy(), [5.0, 0.0])
    np.testing.assert_allclose(priors.l2_prior(x, mean=torch.tensor([1.0, 0.0]), sigma=2.0).numpy(), [1.0, 0.25])
    assert priors.l2_prior(torch.ones(2, 15, 3)).tolist() == [45.0, 45.0]


# ------------------------------------------------------------------------------ GMM pose prior

def _gmm(weights, means, precision_diags):
    d = len(means[0])
    chol = torch.stack([torch.diag(torch.tensor(p, dtype=torch.float64).sqrt()) for p in precision_diags])
    return priors.GaussianMixturePrior(
        weights=torch.tensor(weights, dtype=torch.float64), means=torch.tensor(means, dtype=torch.float64).reshape(-1, d),
        precisions_cholesky=chol, log_det_precision=torch.tensor([float(np.log(p).sum()) for p in precision_diags]))


def test_gmm_cost_single_gaussian_is_half_mahalanobis():
    g = _gmm([1.0], [[1.0, -1.0]], [[4.0, 1.0]])
    x = torch.tensor([[1.0, -1.0], [2.0, 1.0]], dtype=torch.float64)
    # 0.5 * (4 * 1^2 + 1 * 2^2) = 4
    np.testing.assert_allclose(priors.gmm_cost(x, g).numpy(), [0.0, 4.0])


def test_gmm_cost_two_components_by_hand():
    g = _gmm([0.75, 0.25], [[0.0], [3.0]], [[1.0], [4.0]])
    c0, c1 = -math.log(0.75), -math.log(0.25) - 0.5 * math.log(4.0)
    base = min(c0, c1)
    for x in (0.0, 1.4, 3.0, -2.0):
        expected = min(0.5 * x * x + c0, 0.5 * 4 * (x - 3) ** 2 + c1) - base
        assert priors.gmm_cost(torch.tensor([[x]], dtype=torch.float64), g).item() == pytest.approx(expected)


def test_shipped_body_pose_prior():
    p = priors.load_pose_prior()
    k = p.weights.shape[0]
    assert p.means.shape == (k, 63) and abs(float(p.weights.sum()) - 1) < 1e-4
    assert "DeepMimic" in p.provenance and "pybullet" in p.provenance
    best = int(torch.argmax(torch.log(p.weights) + 0.5 * p.log_det_precision))
    mode = p.means[best : best + 1]
    assert priors.body_pose_prior(mode).item() == pytest.approx(0.0, abs=1e-3)
    # An anatomically impossible variant of a relaxed standing pose costs far more (likelihood
    # ratio > e^20).
    natural = torch.zeros(1, 21, 3)
    natural[0, J["left_shoulder"] - 1, 2], natural[0, J["right_shoulder"] - 1, 2] = -1.3, 1.3
    natural[0, J["left_knee"] - 1, 0] = natural[0, J["right_knee"] - 1, 0] = 0.2
    broken = natural.clone()
    broken[0, J["left_knee"] - 1, 0] = broken[0, J["right_knee"] - 1, 0] = -1.5  # knees bent forwards
    broken[0, J["left_elbow"] - 1, 1] = 1.5  # elbow bent backwards
    c_nat, c_broken = priors.body_pose_prior(torch.cat([natural, broken]).reshape(2, 63)).tolist()
    assert c_broken > c_nat + 20
    # Grows away from the mode along any direction.
    d = torch.randn(1, 63, generator=torch.Generator().manual_seed(0))
    costs = [priors.body_pose_prior(mode + t * d).item() for t in (0.5, 1.0, 2.0)]
    assert costs[0] < costs[1] < costs[2]
    with pytest.raises(ValueError, match=r"\(B, 63\)"):
        priors.body_pose_prior(torch.zeros(1, 21, 3))


def test_load_pose_prior_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.npz"):
        priors.load_pose_prior(tmp_path / "nope.npz")
    bad = tmp_path / "bad.npz"
    np.savez(bad, weights=np.ones(2), means=np.zeros((2, 63)))
    with pytest.raises(ValueError, match="precisions_cholesky"):
        priors.load_pose_prior(bad)


# ------------------------------------------------------------------------------ VPoser

# human_body_prior V02_05 checkpoint keys under `vp_model.` (PyTorch Lightning `state_dict`).
VPOSER_V2_KEYS = {
    *(f"encoder_net.{i}.{p}" for i in (1, 4) for p in ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")),
    *(f"encoder_net.{i}.{p}" for i in (2, 6, 7) for p in ("weight", "bias")),
    *(f"encoder_net.8.{h}.{p}" for h in ("mu", "logvar") for p in ("weight", "bias")),
    *(f"decoder_net.{i}.{p}" for i in (0, 3, 5) for p in ("weight", "bias")),
}


def _random_vposer_checkpoint(path):
    torch.manual_seed(0)
    ref = priors.VPoser()
    for m in ref.modules():  # non-trivial batch-norm statistics
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
    state = {f"vp_model.{k}": v for k, v in ref.state_dict().items()}
    torch.save({"epoch": 13, "state_dict": state}, path)
    return state


def test_vposer_module_has_the_v2_key_layout():
    sd = priors.VPoser().state_dict()
    assert set(sd) == VPOSER_V2_KEYS
    assert sd["decoder_net.0.weight"].shape == (512, 32) and sd["decoder_net.5.weight"].shape == (126, 512)
    assert sd["encoder_net.2.weight"].shape == (512, 63) and sd["encoder_net.8.mu.weight"].shape == (32, 512)


def test_vposer_decoder_matches_a_hand_written_forward(tmp_path):
    ckpt = tmp_path / "V02_05_epoch=13.ckpt"
    state = _random_vposer_checkpoint(ckpt)
    vp = priors.load_vposer(ckpt)
    z = torch.randn(4, 32, generator=torch.Generator().manual_seed(1))
    pose = vp.decode(z)
    assert pose.shape == (4, 63)

    def w(k):
        return state[f"vp_model.decoder_net.{k}"].numpy().astype(np.float64)

    h = z.numpy().astype(np.float64) @ w("0.weight").T + w("0.bias")
    h = np.where(h > 0, h, 0.01 * h)
    h = h @ w("3.weight").T + w("3.bias")
    h = np.where(h > 0, h, 0.01 * h)
    out = (h @ w("5.weight").T + w("5.bias")).reshape(-1, 3, 2)  # VPoser: view(-1, 3, 2), Gram-Schmidt on columns
    b1 = out[..., 0] / np.linalg.norm(out[..., 0], axis=-1, keepdims=True)
    b2 = out[..., 1] - (b1 * out[..., 1]).sum(-1, keepdims=True) * b1
    b2 /= np.linalg.norm(b2, axis=-1, keepdims=True)
    rot = np.stack([b1, b2, np.cross(b1, b2)], axis=-1)
    expected = Rotation.from_matrix(rot).as_rotvec().reshape(4, 63)
    np.testing.assert_allclose(pose.detach().numpy(), expected, atol=1e-4)
    # The latent prior and the pose-space prior are finite and differentiable.
    bp = pose.detach().clone().requires_grad_(True)
    cost = priors.vposer_prior(vp, bp)
    cost.sum().backward()
    assert cost.shape == (4,) and torch.isfinite(bp.grad).all() and bp.grad.abs().sum() > 0


def test_load_vposer_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="smpl-x"):
        priors.load_vposer(tmp_path / "missing.ckpt")
    bad = tmp_path / "bad.ckpt"
    torch.save({"state_dict": {"vp_model.encoder_net.2.weight": torch.zeros(512, 63)}}, bad)
    with pytest.raises(ValueError, match="decoder_net.0.weight"):
        priors.load_vposer(bad)


# ------------------------------------------------------------------------------ retargeting

def _dm_rest_frame() -> np.ndarray:
    import tools.learn_pose_prior as lp

    f = np.zeros(lp.FRAME_LENGTH)
    for i, kind in lp.DM_LAYOUT.values():
        if kind == "q":
            f[i] = 1.0  # w of an identity quaternion
    return f


def test_deepmimic_rest_pose_retargets_to_arms_down():
    import tools.learn_pose_prior as lp

    pose = lp.retarget_frame(_dm_rest_frame())
    expected = np.zeros((21, 3))
    expected[J["left_shoulder"] - 1] = (0, 0, -np.pi / 2)  # T-pose arm lowered to the side
    expected[J["right_shoulder"] - 1] = (0, 0, np.pi / 2)
    np.testing.assert_allclose(pose, expected, atol=1e-9)


def test_deepmimic_knee_and_elbow_flexion_map_to_smplx_flexion():
    import tools.learn_pose_prior as lp

    f = _dm_rest_frame()
    f[lp.DM_LAYOUT["left_knee"][0]] = -1.0  # DeepMimic knees flex with negative angles about z
    f[lp.DM_LAYOUT["left_elbow"][0]] = 1.0
    pose = lp.retarget_frame(f)
    np.testing.assert_allclose(pose[J["left_knee"] - 1], (1.0, 0, 0), atol=1e-9)
    # Forearm direction after the retargeted shoulder + elbow: forwards (+z), i.e. flexed.
    r_sh = axis_angle_to_matrix(torch.tensor(pose[J["left_shoulder"] - 1]))
    r_el = axis_angle_to_matrix(torch.tensor(pose[J["left_elbow"] - 1]))
    forearm = (r_sh @ r_el @ torch.tensor([1.0, 0, 0], dtype=torch.float64)).numpy()
    assert forearm[2] > 0.8
    assert priors.joint_limit_penalty(torch.cat([torch.zeros(1, 3), torch.tensor(pose).reshape(1, 63),
                                                 torch.zeros(1, 99)], 1).reshape(1, 55, 3)).item() == 0.0


def test_mirror_is_an_involution_and_swaps_sides():
    import tools.learn_pose_prior as lp

    x = np.random.default_rng(0).normal(size=(5, 21, 3))
    np.testing.assert_allclose(lp.mirror(lp.mirror(x)), x)
    m = lp.mirror(x)
    li, ri = J["left_hip"] - 1, J["right_hip"] - 1
    np.testing.assert_allclose(m[:, ri], x[:, li] * np.array([1, -1, -1]))
    assert PARENTS[J["left_hip"]] == PARENTS[J["right_hip"]]
