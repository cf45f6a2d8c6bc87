"""Pose and shape priors (streamcap/body/priors.py) and the pose-prior learner's retargeting."""

import math
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from conftest import load_tool
from streamcap.body import priors
from streamcap.body.skeleton import JOINT_NAMES, PARENTS

J = {n: i for i, n in enumerate(JOINT_NAMES)}
REPO = Path(__file__).resolve().parents[1]
MOTION_PRIOR = Path(__file__).resolve().parents[2] / "shared/data/motion-prior"
# The last commit whose pose prior was learned from the DeepMimic (locomotion/athletics) clips.
OLD_PRIOR_COMMIT = "9c79dd5"


@pytest.fixture(scope="module")
def lp():
    return load_tool("learn_pose_prior")


def _pose(**joint_rotvecs) -> torch.Tensor:
    p = torch.zeros(1, 55, 3, dtype=torch.float64)
    for name, rv in joint_rotvecs.items():
        p[0, J[name]] = torch.tensor(rv, dtype=torch.float64)
    return p


# ------------------------------------------------------------------------------ joint limits

def test_joint_limits_zero_in_range_and_squared_excess_outside():
    assert priors.joint_limit_penalty(_pose()).item() == 0.0
    assert priors.joint_limit_penalty(_pose(left_knee=(1.5, 0, 0))).item() == 0.0
    # knee flexion limit is 2.85 rad: 3.25 exceeds it by 0.4; hyperextension -0.5 (limit -0.1) by 0.4 too.
    assert priors.JOINT_LIMITS[J["left_knee"], 0].tolist() == [-0.1, 2.85]
    assert priors.joint_limit_penalty(_pose(left_knee=(3.25, 0, 0))).item() == pytest.approx(0.16)
    assert priors.joint_limit_penalty(_pose(right_knee=(-0.5, 0, 0))).item() == pytest.approx(0.16)
    # two excesses add up.
    both = _pose(left_knee=(3.25, 0, 0), jaw=(0.8, 0, 0))  # jaw opens at most 0.6
    assert priors.joint_limit_penalty(both).item() == pytest.approx(0.16 + 0.04)


def test_right_limits_mirror_left():
    t = priors.JOINT_LIMITS
    for name in JOINT_NAMES:
        if name.startswith("left_"):
            l, r = t[J[name]], t[J[name.replace("left_", "right_")]]
            np.testing.assert_array_equal(r[0], l[0])
            np.testing.assert_array_equal(r[1:], -l[1:, ::-1])
    # left hip abduction (+z) up to 1.3, adduction (-z) to -0.65; the right hip abducts towards -z.
    assert priors.joint_limit_penalty(_pose(left_hip=(0, 0, 1.2))).item() == 0.0
    assert priors.joint_limit_penalty(_pose(right_hip=(0, 0, -1.2))).item() == 0.0
    assert priors.joint_limit_penalty(_pose(right_hip=(0, 0, 0.95))).item() == pytest.approx(0.09)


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
    p[1, J["left_knee"], 0] = 3.25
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
    assert "mocap.cs.cmu.edu" in p.provenance and "NSF EIA-0196217" in p.provenance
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


# ------------------------------------------------------------------------------ learner: BVH, retargeting

# The motion-prior BVH skeleton (cgspeed Daz-friendly, README.txt): name, parent, offset, End Site.
DAZ = [
    ("hip", None, (0, 0, 0), None), ("abdomen", "hip", (0, 20.6881, -0.7315), None),
    ("chest", "abdomen", (0, 11.7043, -0.4877), None), ("neck", "chest", (0, 22.1894, -2.1946), None),
    ("head", "neck", (-0.2438, 7.0713, 1.2192), (0.2438, 8.0467, 8.0467)),
    ("rCollar", "chest", (-2.6822, 19.2634, -4.8768), None), ("rShldr", "rCollar", (-8.7782, -1.9507, 1.4630), None),
    ("rForeArm", "rShldr", (-28.1742, -1.7115, 0.4876), None),
    ("rHand", "rForeArm", (-22.5879, 0.7732, 7.0713), (-6.8652, 0.4263, 2.6988)),
    ("lCollar", "chest", (2.6822, 19.2634, -4.8768), None), ("lShldr", "lCollar", (8.7782, -1.9507, 1.4631), None),
    ("lForeArm", "lShldr", (28.1742, -1.7115, 0.4877), None),
    ("lHand", "lForeArm", (22.5879, 0.7732, 7.0714), (6.8652, 0.4263, 2.6988)),
    ("rButtock", "hip", (-8.7782, 4.3508, 1.2192), None), ("rThigh", "rButtock", (0, -1.7069, -2.1946), None),
    ("rShin", "rThigh", (0, -36.8199, 0.7315), None),
    ("rFoot", "rShin", (0.7315, -45.1104, -5.1206), (-1.1221, -3.6996, 12.1030)),
    ("lButtock", "hip", (8.7782, 4.3508, 1.2192), None), ("lThigh", "lButtock", (0, -1.7069, -2.1946), None),
    ("lShin", "lThigh", (0, -36.8199, 0.7315), None),
    ("lFoot", "lShin", (-0.7315, -45.1104, -5.1206), (1.1221, -3.6996, 12.1030)),
]


def _write_daz_bvh(path, motion):
    """A BVH file with the motion-prior skeleton; motion (F, 66) in file channel order."""
    lines = ["HIERARCHY"]

    def emit(name, depth):
        _, parent, off, end = next(j for j in DAZ if j[0] == name)
        t = "\t" * depth
        lines.append(f"{t}{'ROOT' if parent is None else 'JOINT'} {name}")
        lines.append(t + "{")
        lines.append(f"{t}\tOFFSET {off[0]:.4f} {off[1]:.4f} {off[2]:.4f}")
        ch = "6 Xposition Yposition Zposition Zrotation Yrotation Xrotation" if parent is None else "3 Zrotation Xrotation Yrotation"
        lines.append(f"{t}\tCHANNELS {ch}")
        for child in (j[0] for j in DAZ if j[1] == name):
            emit(child, depth + 1)
        if end is not None:
            lines.extend([f"{t}\tEnd Site", t + "\t{", f"{t}\t\tOFFSET {end[0]:.4f} {end[1]:.4f} {end[2]:.4f}", t + "\t}"])
        lines.append(t + "}")

    emit("hip", 0)
    lines += ["MOTION", f"Frames: {len(motion)}", "Frame Time: 0.0416667"]
    lines += [" ".join(f"{v:.4f}" for v in row) for row in motion]
    Path(path).write_text("\n".join(lines) + "\n")


def test_bvh_reader_channel_orders_and_forward_kinematics(tmp_path, lp):
    rng = np.random.default_rng(0)
    motion = rng.uniform(-80, 80, size=(4, 66))
    motion[:, :3] = rng.uniform(-50, 50, size=(4, 3))
    motion = np.round(motion, 4)  # as written
    _write_daz_bvh(tmp_path / "t.bvh", motion)
    bvh = lp.read_bvh(tmp_path / "t.bvh")
    assert bvh.names == [j[0] for j in DAZ] and bvh.motion.shape == (4, 66) and len(bvh.end_sites) == 5
    local, root_t = lp.bvh_local_rotations(bvh)
    # Column-vector products in channel order: ZYX -> Rz Ry Rx (root), ZXY -> Rz Rx Ry (joints);
    # scipy's upper-case (intrinsic) sequences are exactly those products.
    np.testing.assert_allclose(local[:, 0], Rotation.from_euler("ZYX", motion[:, 3:6], degrees=True).as_matrix(), atol=1e-6)
    li = bvh.names.index("lShin")
    col = 6 + 3 * (li - 1)
    np.testing.assert_allclose(local[:, li], Rotation.from_euler("ZXY", motion[:, col:col + 3], degrees=True).as_matrix(), atol=1e-6)
    # world = parent * T(offset) * R, written out by hand for the left toe (End Site).
    _, pos, ends = lp.bvh_forward_kinematics(bvh, local, root_t)
    chain = ["hip", "lButtock", "lThigh", "lShin", "lFoot"]
    for f in range(4):
        g, p = np.eye(3), motion[f, :3].copy()
        for name in chain:
            p = p + g @ np.array(next(j[2] for j in DAZ if j[0] == name))
            g = g @ local[f, bvh.names.index(name)]
        np.testing.assert_allclose(pos[f, bvh.names.index("lFoot")], p, atol=1e-6)
        np.testing.assert_allclose(ends[bvh.names.index("lFoot")][f], p + g @ np.array(DAZ[-1][3]), atol=1e-6)


def _daz_motion(rng, n, spread_deg, trunk_deg):
    """Random joint rotations (collars and buttocks kept at zero, as in the data; abdomen and chest
    within trunk_deg per axis)."""
    motion = rng.uniform(-spread_deg, spread_deg, size=(n, 66))
    motion[:, 3:6] = rng.uniform(-180, 180, size=(n, 3))  # any global orientation
    names = [j[0] for j in DAZ]
    for name in ("rCollar", "lCollar", "rButtock", "lButtock", "abdomen", "chest"):
        col = 6 + 3 * (names.index(name) - 1)
        motion[:, col:col + 3] = rng.uniform(-trunk_deg, trunk_deg, size=(n, 3)) if name in ("abdomen", "chest") else 0.0
    return np.round(motion, 4)


def test_retarget_matches_bvh_bone_directions_on_synthetic_frames(tmp_path, lp):
    motion = np.concatenate([np.zeros((1, 66)), _daz_motion(np.random.default_rng(1), 40, 35.0, 15.0)])
    _write_daz_bvh(tmp_path / "t.bvh", motion)
    bvh = lp.read_bvh(tmp_path / "t.bvh")
    local, _ = lp.bvh_local_rotations(bvh)
    go, body = lp.retarget(bvh, local)
    assert go.shape == (41, 3) and body.shape == (41, 21, 3)
    err = lp.validate_retarget(bvh, local, go, body)
    for bone, e in err.items():
        if bone == "pelvis->neck":  # joint heights differ along the spine: only approximately equal
            assert np.median(e) < 5.0 and e.max() < 12.0, (bone, np.median(e), e.max())
        else:  # limbs: exact up to float32
            assert e.max() < 0.1, (bone, e.max())
    # The Daz T-pose is a T-pose for SMPL-X too: only the rest corrections remain (largest: the arm
    # twist of ARM_TWIST_DEG, undone at the wrist, the forearm's 17 deg, the ankle's 12 deg).
    rest = np.degrees(np.linalg.norm(body[0], axis=-1))
    assert rest.max() < abs(lp.ARM_TWIST_DEG) + 5 and np.delete(rest, [J[f"{s}_{j}"] - 1 for s in ("left", "right")
                                                                     for j in ("shoulder", "elbow", "wrist")]).max() < 15
    # Collars (not keyed in the data) and toes stay at zero.
    for name in ("left_collar", "right_collar", "left_foot", "right_foot"):
        np.testing.assert_allclose(body[:, J[name] - 1], 0.0, atol=1e-9)


def test_mirror_is_an_involution_and_swaps_sides(lp):
    x = np.random.default_rng(0).normal(size=(5, 21, 3))
    np.testing.assert_allclose(lp.mirror(lp.mirror(x)), x)
    m = lp.mirror(x)
    li, ri = J["left_hip"] - 1, J["right_hip"] - 1
    np.testing.assert_allclose(m[:, ri], x[:, li] * np.array([1, -1, -1]))
    assert PARENTS[J["left_hip"]] == PARENTS[J["right_hip"]]


def test_implausible_frames_flags_impossible_hinges(lp):
    ok = np.zeros((4, 21, 3))
    ok[:, J["left_knee"] - 1, 0] = 2.0  # deep knee flexion: fine
    ok[:, J["right_elbow"] - 1, 1] = 2.0  # right elbow flexion (+y on the right): fine
    bad = ok.copy()
    bad[1, J["left_knee"] - 1, 0] = -1.0  # knee bent forwards
    bad[2, J["right_elbow"] - 1, 1] = -1.5  # right elbow bent backwards
    bad[3, J["left_hip"] - 1, 0] = 2.5  # thigh swung up behind the pelvis
    assert not lp.implausible_frames(ok).any()
    assert lp.implausible_frames(bad).tolist() == [False, True, True, True]


def test_gmm_em_recovers_a_known_mixture_deterministically(lp):
    rng = np.random.default_rng(3)
    means = np.array([[0.0, 0.0, 0.0], [3.0, -2.0, 1.0]])
    x = np.concatenate([rng.normal(means[0], 0.3, size=(3000, 3)), rng.normal(means[1], [0.5, 0.2, 0.4], size=(1000, 3))])
    w, mu, cov = lp.fit_gmm(x, 2, np.full(3, 1e-4), seed=0)
    order = np.argsort(-w)
    np.testing.assert_allclose(w[order], [0.75, 0.25], atol=0.02)
    np.testing.assert_allclose(mu[order], means, atol=0.05)
    np.testing.assert_allclose(np.sqrt(np.diagonal(cov[order], axis1=1, axis2=2)), [[0.3] * 3, [0.5, 0.2, 0.4]], rtol=0.1)
    w2, mu2, _ = lp.fit_gmm(x, 2, np.full(3, 1e-4), seed=0)
    np.testing.assert_array_equal(mu, mu2)
    # The npz arrays reproduce the mixture: gmm_cost from them is the max-mixture NLL shifted to 0.
    arr = lp.prior_arrays(w, mu, cov)
    g = priors.GaussianMixturePrior(**{k: torch.from_numpy(v).double() for k, v in arr.items()})
    pts = torch.tensor(x[:5])
    ref = lp.gmm_cost_np(x[:5], arr)
    np.testing.assert_allclose(priors.gmm_cost(pts, g).numpy(), ref, rtol=1e-4, atol=1e-4)


def test_suggest_limits_only_widens_with_slack_and_mirrors(lp):
    table = np.array(priors.JOINT_LIMITS)
    rng = np.random.default_rng(0)
    body = np.zeros((2000, 21, 3))
    body[:, J["left_knee"] - 1, 0] = rng.uniform(0.2, 1.0, 2000)  # inside: unchanged
    body[:, J["left_hip"] - 1, 0] = rng.uniform(-3.0, -1.0, 2000)  # beyond the flexion limit
    body[:, J["left_knee"] - 1, 2] = rng.uniform(-0.5, 0.5, 2000)  # off-axis knee: never widened
    clips = [lp.Clip(f"c{i}", cat, np.zeros((2000, 3)), body, None, None, np.arange(2000))
             for i, cat in enumerate(lp.CATEGORIES)]
    new = lp.suggest_limits(clips, table)
    assert (new[..., 0] <= table[..., 0]).all() and (new[..., 1] >= table[..., 1]).all()
    changed = np.argwhere(~np.isclose(new, table))
    hip_l, hip_r = J["left_hip"], J["right_hip"]
    assert {tuple(c) for c in changed} == {(hip_l, 0, 0), (hip_r, 0, 0)}
    lo = np.percentile(np.concatenate([body, lp.mirror(body)])[:, hip_l - 1, 0], 0.5)
    assert lo - 0.15 - 1e-9 <= new[hip_l, 0, 0] <= lo - 0.1
    assert new[hip_r, 0, 0] == new[hip_l, 0, 0]


# ------------------------------------------------------------------------------ learner: the real data

needs_data = pytest.mark.skipif(not (MOTION_PRIOR / "index.csv").exists(),
                                reason=f"motion-prior data not found at {MOTION_PRIOR} (shared CMU mocap folder)")


def _rows(lp):
    return {r["clip_id"]: r for r in lp.read_index(MOTION_PRIOR)}


@needs_data
@pytest.mark.parametrize("clip_id", ["13_03", "13_29"])  # sit on a high stool; squats
def test_motion_prior_sit_and_squat_retarget_matches_bvh(lp, clip_id):
    rows = _rows(lp)
    clip = lp.load_clip(MOTION_PRIOR, rows[clip_id], frames=slice(0, None, 6))
    assert len(clip.body_pose) > 50
    err = lp.validate_retarget(clip.bvh, clip.local, clip.global_orient, clip.body_pose)
    for bone, e in err.items():
        if bone == "pelvis->neck":
            assert np.median(e) < 5.0 and np.percentile(e, 95) < 12.0, (bone, np.median(e), np.percentile(e, 95))
        else:
            assert np.percentile(e, 95) < 0.5, (bone, np.percentile(e, 95))
    # These clips do bend the knees and hips a lot, and the retarget gives SMPL-X flexion signs.
    knee = clip.body_pose[:, [J["left_knee"] - 1, J["right_knee"] - 1], 0]
    hip = clip.body_pose[:, [J["left_hip"] - 1, J["right_hip"] - 1], 0]
    assert knee.max() > 1.5 and np.median(knee) > 0 and hip.min() < -1.2
    # The reader's forward kinematics reproduces index.csv's own knee-flexion maximum (whole clip).
    full = lp.read_bvh(MOTION_PRIOR / rows[clip_id]["file"])
    _, pos, _ = lp.bvh_forward_kinematics(full, lp.bvh_local_rotations(full)[0])
    n = full.names.index
    flex = max(float(np.max(lp._angles_deg(pos[:, n(f"{s}Shin")] - pos[:, n(f"{s}Thigh")],
                                           pos[:, n(f"{s}Foot")] - pos[:, n(f"{s}Shin")]))) for s in "lr")
    assert flex == pytest.approx(float(rows[clip_id]["knee_flexion_max_deg"]), abs=0.1)


@needs_data
def test_motion_prior_elbows_and_knees_retarget_to_smplx_hinges(lp):
    rows = _rows(lp)
    body = np.concatenate([lp.load_clip(MOTION_PRIOR, rows[c], frames=slice(0, None, 4)).body_pose
                           for c in ("13_01", "14_06", "15_07", "139_28")])
    for joint, axis in (("left_elbow", (0, -1, 0)), ("right_elbow", (0, 1, 0)), ("left_knee", (1, 0, 0)), ("right_knee", (1, 0, 0))):
        v = body[:, J[joint] - 1]
        v = v[np.linalg.norm(v, axis=1) > 0.5]  # flexed
        mean_dir = (v / np.linalg.norm(v, axis=1, keepdims=True)).mean(0)
        angle = np.degrees(np.arccos(mean_dir @ np.array(axis) / np.linalg.norm(mean_dir)))
        assert angle < 6.0, (joint, mean_dir, angle)


@needs_data
def test_shipped_prior_covers_sitting_and_crouching_better_than_the_old_locomotion_prior(lp, tmp_path):
    old = tmp_path / "old_prior.npz"
    try:
        blob = subprocess.run(["git", "show", f"{OLD_PRIOR_COMMIT}:streamcap/body/data/pose_prior.npz"], cwd=REPO,
                              capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip(f"the old (DeepMimic) prior of commit {OLD_PRIOR_COMMIT} is not in this checkout's git history")
    old.write_bytes(blob)
    old_prior, new_prior = priors.load_pose_prior(old), priors.load_pose_prior()
    assert "DeepMimic" in old_prior.provenance
    rows = _rows(lp)
    for clip_id in ("13_02", "14_28", "136_10", "13_30", "23_03"):  # seated, squatting, crouched walking, kneeling
        x = torch.tensor(lp.load_clip(MOTION_PRIOR, rows[clip_id], frames=slice(0, None, 5)).body_pose.reshape(-1, 63))
        c_old = priors.gmm_cost(x, old_prior).median().item()
        c_new = priors.gmm_cost(x, new_prior).median().item()
        assert c_new < 0.6 * c_old and c_old - c_new > 20, (clip_id, c_old, c_new)


@needs_data
def test_shipped_joint_limits_contain_the_real_data(lp):
    clips = [lp.load_clip(MOTION_PRIOR, r) for r in lp.read_index(MOTION_PRIOR)
             if r["subject"] not in lp.EXCLUDED_SUBJECTS]
    table = np.array(priors.JOINT_LIMITS)
    np.testing.assert_allclose(lp.suggest_limits(clips, table), table, atol=1e-9)
