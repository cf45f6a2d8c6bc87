"""The skinning engine on a synthetic file in the exact SMPL-X layout (tools/make_synthetic_smplx.py).

The reference here is the SMPL-X formulation written out independently: plain numpy, scipy
rotations, one joint at a time, textbook linear blend skinning on the raw file arrays.
"""


import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from streamcap.body import BodyModel, load_model, load_smplx_data
from streamcap.body.skeleton import JOINT_NAMES, PARENTS
from streamcap.keypoints import wholebody135
from conftest import load_tool



def _tool():
    return load_tool("make_synthetic_smplx")


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    """Synthetic SMPL-X written as npz, pkl and chumpy-style pkl; raw arrays for the reference."""
    tool = _tool()
    arrays = tool.make_synthetic_smplx_arrays(10, 10, seed=3)
    d = tmp_path_factory.mktemp("smplx")
    paths = {"npz": tool.write_synthetic_smplx(d / "npz", "npz", arrays=arrays),
             "pkl": tool.write_synthetic_smplx(d / "pkl", "pkl", arrays=arrays),
             "chumpy": tool.write_synthetic_smplx(d / "chumpy", "pkl", arrays=arrays, chumpy=True)}
    return arrays, paths


@pytest.fixture(scope="module")
def model64(synth):
    return load_model(synth[1]["npz"], dtype=torch.float64)


def _random_params(seed, batch, scale=0.4, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)

    def r(*shape, s=scale):
        return (torch.randn(*shape, generator=g) * s).to(dtype)

    return dict(betas=r(batch, 10, s=1.0), expression=r(batch, 10, s=1.0), global_orient=r(batch, 3),
                body_pose=r(batch, 63), left_hand_pose=r(batch, 45), right_hand_pose=r(batch, 45),
                jaw_pose=r(batch, 3, s=0.2), leye_pose=r(batch, 3, s=0.2), reye_pose=r(batch, 3, s=0.2),
                transl=r(batch, 3, s=1.0))


def _full_pose(p, i):
    keys = ("global_orient", "body_pose", "jaw_pose", "leye_pose", "reye_pose", "left_hand_pose", "right_hand_pose")
    return np.concatenate([p[k][i].numpy() for k in keys]).reshape(55, 3)


def reference_smplx(raw, betas, expression, full_pose, transl, n_shape_file=10):
    """Textbook SMPL-X: shape blend, regression, pose blend, per-joint FK, LBS. Returns (V,3), (55,3)."""
    sd = raw["shapedirs"].astype(np.float64)
    dirs = np.concatenate([sd[:, :, : len(betas)], sd[:, :, n_shape_file:n_shape_file + len(expression)]], axis=2)
    v_shaped = raw["v_template"] + dirs @ np.concatenate([betas, expression])
    joints_rest = raw["J_regressor"] @ v_shaped
    rmats = Rotation.from_rotvec(full_pose).as_matrix()
    pose_feature = (rmats[1:] - np.eye(3)).ravel()
    v_posed = v_shaped + (raw["posedirs"].astype(np.float64).reshape(-1, 486) @ pose_feature).reshape(-1, 3)
    parents = raw["kintree_table"][0].astype(np.int64)
    world = np.zeros((55, 4, 4))
    for j in range(55):
        local = np.eye(4)
        local[:3, :3] = rmats[j]
        local[:3, 3] = joints_rest[j] - (joints_rest[parents[j]] if j > 0 else 0.0)
        world[j] = local if j == 0 else world[parents[j]] @ local
    skin = world.copy()
    for j in range(55):
        skin[j, :3, 3] -= world[j, :3, :3] @ joints_rest[j]
    per_vertex = np.einsum("vj,jab->vab", raw["weights"], skin)
    verts = np.einsum("vab,vb->va", per_vertex[:, :3, :3], v_posed) + per_vertex[:, :3, 3]
    return verts + transl, world[:, :3, 3] + transl, world


# OpenPose BODY_25 / hand sources in SMPL-X terms, by name (SMPLify-X's correspondence).
_BODY = {"right_shoulder": "right_shoulder", "right_elbow": "right_elbow",
         "right_wrist": "right_wrist", "left_shoulder": "left_shoulder", "left_elbow": "left_elbow",
         "left_wrist": "left_wrist", "right_hip": "right_hip", "right_knee": "right_knee",
         "right_ankle": "right_ankle", "left_hip": "left_hip", "left_knee": "left_knee", "left_ankle": "left_ankle"}
_BODY_VERTS = {"nose": 9120, "right_eye": 9929, "left_eye": 9448, "right_ear": 616, "left_ear": 6,
               "left_big_toe": 5770, "left_small_toe": 5780, "left_heel": 8846, "right_big_toe": 8463,
               "right_small_toe": 8474, "right_heel": 8635}
_TIPS = {"left": {"thumb": 5361, "index": 4933, "middle": 5058, "ring": 5169, "pinky": 5286},
         "right": {"thumb": 8079, "index": 7669, "middle": 7794, "ring": 7905, "pinky": 8022}}


def reference_keypoints(raw, verts, joints, world):
    """wholebody135 from reference vertices/joints: named joints and vertices, 51 landmarks, contour."""
    kp = np.zeros((135, 3))
    for name, joint in _BODY.items():
        kp[wholebody135.index(name)] = joints[JOINT_NAMES.index(joint)]
    for name, vid in _BODY_VERTS.items():
        kp[wholebody135.index(name)] = verts[vid]
    # OpenPose's neck and mid hip: midpoints of the shoulders and of the hips (not SMPL-X's neck and pelvis joints)
    kp[wholebody135.index("neck")] = (joints[JOINT_NAMES.index("left_shoulder")] + joints[JOINT_NAMES.index("right_shoulder")]) / 2
    kp[wholebody135.index("mid_hip")] = (joints[JOINT_NAMES.index("left_hip")] + joints[JOINT_NAMES.index("right_hip")]) / 2
    for side in ("left", "right"):
        kp[wholebody135.index(f"{side}_hand_wrist")] = joints[JOINT_NAMES.index(f"{side}_wrist")]
        for finger in ("thumb", "index", "middle", "ring", "pinky"):
            for k in (1, 2, 3):
                kp[wholebody135.index(f"{side}_hand_{finger}{k}")] = joints[JOINT_NAMES.index(f"{side}_{finger}{k}")]
            kp[wholebody135.index(f"{side}_hand_{finger}4")] = verts[_TIPS[side][finger]]
    f = raw["f"].astype(np.int64)
    for i in range(51):
        kp[67 + 17 + i] = raw["lmk_bary_coords"][i] @ verts[f[raw["lmk_faces_idx"][i]]]
    neck_global = world[12, :3, :3]  # = R_pelvis R_spine1 R_spine2 R_spine3 R_neck
    yaw = -np.degrees(np.arctan2(-neck_global[2, 0], np.hypot(neck_global[0, 0], neck_global[1, 0])))
    y = int(np.round(min(yaw, 39.0)))
    b = 78 if y < -39 else (39 - y if y < 0 else y)
    for i in range(17):
        kp[67 + i] = raw["dynamic_lmk_bary_coords"][b, i] @ verts[f[raw["dynamic_lmk_faces_idx"][b, i]]]
    return kp


def test_synthetic_file_is_a_plausible_human(synth):
    raw, _ = synth
    v = raw["v_template"]
    assert v.shape == (10475, 3) and raw["f"].shape == (20908, 3) and raw["f"].max() < 10475
    height = v[:, 1].max() - v[:, 1].min()
    assert 1.6 < height < 1.9
    joints = raw["J_regressor"] @ v
    assert np.all(raw["kintree_table"][0, 1:] == PARENTS[1:])
    # Left is +x, feet lowest, head highest; named vertices sit by their joints.
    assert joints[JOINT_NAMES.index("left_wrist"), 0] > 0.5 > -0.5 > joints[JOINT_NAMES.index("right_wrist"), 0]
    for side, sign in (("left", 1), ("right", -1)):
        wrist = joints[JOINT_NAMES.index(f"{side}_wrist")]
        for vid in _TIPS[side].values():
            assert 0.05 < np.linalg.norm(v[vid] - wrist) < 0.25 and np.sign(v[vid, 0]) == sign
    ankle_l = joints[JOINT_NAMES.index("left_ankle")]
    for vid in (5770, 5780, 8846):
        assert np.linalg.norm(v[vid] - ankle_l) < 0.3 and v[vid, 1] < ankle_l[1]
    head = joints[JOINT_NAMES.index("head")]
    assert v[9120, 2] == v[np.linalg.norm(v - head, axis=1) < 0.2, 2].max()  # nose is the most forward
    assert v[6, 0] > 0.05 and v[616, 0] < -0.05  # ears on the sides


def test_zero_pose_gives_rest_mesh_plus_shape_blend(synth, model64):
    raw, _ = synth
    out = model64()
    np.testing.assert_allclose(out.vertices[0].numpy(), raw["v_template"], atol=1e-12)
    np.testing.assert_allclose(out.joints[0].numpy(), raw["J_regressor"] @ raw["v_template"], atol=1e-12)
    betas = torch.linspace(-2, 2, 10, dtype=torch.float64)[None]
    expr = torch.linspace(1, -1, 10, dtype=torch.float64)[None]
    out = model64(betas=betas, expression=expr)
    v_shaped = raw["v_template"] + raw["shapedirs"].astype(np.float64) @ np.concatenate([betas[0], expr[0]])
    np.testing.assert_allclose(out.vertices[0].numpy(), v_shaped, atol=1e-12)
    np.testing.assert_allclose(out.joints[0].numpy(), raw["J_regressor"] @ v_shaped, atol=1e-12)


def test_rotating_one_joint_moves_only_its_descendants(synth, model64):
    raw, _ = synth
    j = JOINT_NAMES.index("left_elbow")
    desc = {j}
    for i in range(55):
        if PARENTS[i] in desc:
            desc.add(i)
    body_pose = torch.zeros(1, 21, 3, dtype=torch.float64)
    body_pose[0, j - 1] = torch.tensor([0.3, -0.8, 0.5])
    rest, posed = model64(), model64(body_pose=body_pose)
    moved_j = (posed.joints - rest.joints).norm(dim=-1)[0].numpy() > 1e-9
    assert set(np.flatnonzero(moved_j)) == desc - {j}
    influenced = raw["weights"][:, sorted(desc)].sum(axis=1) > 0
    moved_v = (posed.vertices - rest.vertices).norm(dim=-1)[0].numpy() > 1e-9
    assert moved_v[influenced].mean() > 0.99
    assert not moved_v[~influenced].any()


def test_matches_reference_smplx_formulation(synth, model64):
    raw, _ = synth
    p = _random_params(11, 3)
    out = model64(**p)
    for i in range(3):
        verts, joints, world = reference_smplx(raw, p["betas"][i].numpy(), p["expression"][i].numpy(),
                                               _full_pose(p, i), p["transl"][i].numpy())
        np.testing.assert_allclose(out.vertices[i].numpy(), verts, atol=1e-10)
        np.testing.assert_allclose(out.joints[i].numpy(), joints, atol=1e-10)
        np.testing.assert_allclose(out.joint_transforms[i, :, :3, :3].numpy(), world[:, :3, :3], atol=1e-10)
        np.testing.assert_allclose(out.keypoints[i].numpy(), reference_keypoints(raw, verts, joints, world), atol=1e-10)
    assert out.keypoint_valid.all()


def test_dynamic_contour_follows_head_yaw(synth, model64):
    """Turning the neck left and right picks different contour bins (same as the reference)."""
    raw, _ = synth
    contours = []
    for yaw in (-0.9, -0.3, 0.0, 0.4, 0.9):
        body_pose = torch.zeros(1, 21, 3, dtype=torch.float64)
        body_pose[0, 11] = torch.tensor([0.0, yaw, 0.0])  # neck (joint 12) about the vertical axis
        out = model64(body_pose=body_pose)
        p = {k: torch.zeros(1, n, dtype=torch.float64) for k, n in (("global_orient", 3), ("jaw_pose", 3),
             ("leye_pose", 3), ("reye_pose", 3), ("left_hand_pose", 45), ("right_hand_pose", 45))}
        p["body_pose"] = body_pose.reshape(1, 63)
        verts, joints, world = reference_smplx(raw, np.zeros(10), np.zeros(10), _full_pose(p, 0), np.zeros(3))
        ref = reference_keypoints(raw, verts, joints, world)
        np.testing.assert_allclose(out.keypoints[0, 67:84].numpy(), ref[67:84], atol=1e-10)
        contours.append(out.keypoints[0, 67:84].numpy())
    assert len({c.round(6).tobytes() for c in contours}) == 5


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-9), (torch.float32, 1e-5)])
def test_keypoints_only_equals_full(synth, dtype, tol):
    model = load_model(synth[1]["npz"], dtype=dtype)
    for seed in range(3):
        p = _random_params(seed, 4, scale=0.6, dtype=dtype)
        full, fast = model(**p), model(**p, keypoints_only=True)
        assert fast.vertices is None
        torch.testing.assert_close(fast.keypoints, full.keypoints, atol=tol, rtol=0)
        torch.testing.assert_close(fast.joints, full.joints, atol=tol, rtol=0)
    assert model.sub_index.numel() < 1000  # only the keypoints' vertices are skinned


def test_npz_and_pkl_give_identical_output(synth):
    p = _random_params(5, 2)
    outs = [load_model(path, dtype=torch.float64)(**p) for path in synth[1].values()]
    for o in outs[1:]:
        assert torch.equal(o.vertices, outs[0].vertices) and torch.equal(o.keypoints, outs[0].keypoints)


def test_batch_equals_singles(model64):
    p = _random_params(7, 5)
    batch = model64(**p)
    for i in range(5):
        single = model64(**{k: v[i:i + 1] for k, v in p.items()})
        torch.testing.assert_close(single.vertices[0], batch.vertices[i], atol=1e-12, rtol=0)
        torch.testing.assert_close(single.keypoints[0], batch.keypoints[i], atol=1e-12, rtol=0)


@pytest.mark.parametrize("keypoints_only", [False, True])
def test_gradients_flow_to_every_parameter_group(model64, keypoints_only):
    p = {k: v.clone().requires_grad_() for k, v in _random_params(9, 2).items()}
    out = model64(**p, keypoints_only=keypoints_only)
    target = out.keypoints if keypoints_only else out.vertices
    (target * torch.randn_like(target)).sum().backward()
    for name, v in p.items():
        assert v.grad is not None and torch.isfinite(v.grad).all(), name
        assert v.grad.abs().sum() > 0, name


def test_float32_close_to_float64(synth, model64):
    m32 = load_model(synth[1]["npz"], dtype=torch.float32)
    p = _random_params(2, 2)
    o32 = m32(**{k: v.float() for k, v in p.items()})
    assert o32.vertices.dtype == torch.float32
    torch.testing.assert_close(o32.vertices.double(), model64(**p).vertices, atol=2e-5, rtol=0)


def test_torch_func_per_person_jacobian_matches_autograd(model64):
    """vmap over persons of jacrev over the pose, on the validated core (what a solver would use)."""
    g = torch.Generator().manual_seed(4)
    coeffs = torch.randn(3, 1, 20, generator=g, dtype=torch.float64)
    pose = torch.randn(3, 1, 55, 3, generator=g, dtype=torch.float64) * 0.3
    transl = torch.randn(3, 1, 3, generator=g, dtype=torch.float64)

    def kp(c, p, t):
        return model64.forward_full_pose(c, p, t, keypoints_only=True).keypoints

    jac = torch.func.vmap(torch.func.jacrev(kp, argnums=1))(coeffs, pose, transl)
    assert jac.shape == (3, 1, 135, 3, 1, 55, 3)
    # Checked through a random projection: w^T J must equal autograd's gradient of w . kp.
    w = torch.randn(1, 135, 3, generator=g, dtype=torch.float64)
    for i in range(3):
        p = pose[i].clone().requires_grad_()
        (grad,) = torch.autograd.grad((kp(coeffs[i], p, transl[i]) * w).sum(), p)
        torch.testing.assert_close(torch.einsum("bkc,bkcqjd->qjd", w, jac[i]), grad)
    assert jac.abs().sum() > 0
    torch.testing.assert_close(torch.func.vmap(kp)(coeffs, pose, transl)[:, 0], kp(coeffs[:, 0], pose[:, 0], transl[:, 0]))


def test_missing_params_are_zeros_and_shapes_are_checked(model64):
    zero = model64(body_pose=torch.zeros(2, 63, dtype=torch.float64))
    assert zero.vertices.shape == (2, 10475, 3) and zero.joints.shape == (2, 55, 3)
    assert zero.keypoints.shape == (2, 135, 3) and zero.joint_transforms.shape == (2, 55, 4, 4)
    torch.testing.assert_close(zero.vertices[1], model64().vertices[0])
    short = model64(betas=torch.ones(1, 3, dtype=torch.float64))
    padded = model64(betas=torch.cat([torch.ones(1, 3), torch.zeros(1, 7)], 1).double())
    torch.testing.assert_close(short.vertices, padded.vertices)
    with pytest.raises(ValueError, match=r"body_pose: expected shape \(1, 63\)"):
        model64(body_pose=torch.zeros(1, 60))
    with pytest.raises(ValueError, match="left_hand_pose"):
        model64(global_orient=torch.zeros(2, 3), left_hand_pose=torch.zeros(3, 45))
    with pytest.raises(ValueError, match="betas"):
        model64(betas=torch.zeros(1, 11))
    with pytest.raises(ValueError, match=r"global_orient: expected a batched array \(B, ...\), got shape \(3,\)"):
        model64(global_orient=torch.zeros(3))


def test_hand_pca_helper(synth, model64):
    raw, _ = synth
    coeffs = torch.randn(2, 6, dtype=torch.float64)
    pose = model64.hand_pca_to_pose("left", coeffs)
    np.testing.assert_allclose(pose.numpy(), coeffs.numpy() @ raw["hands_componentsl"][:6] + raw["hands_meanl"],
                               atol=1e-12)


def test_300_shape_100_expression_layout(tmp_path):
    """SMPL-X 1.1 layout: shapedirs columns 0..299 are shape, 300..399 expression."""
    tool = _tool()
    path = tool.write_synthetic_smplx(tmp_path, "npz", num_betas=300, num_expression=100, seed=1)
    raw = np.load(path)
    data = load_smplx_data(path)
    assert data.num_betas == 300 and data.num_expression == 100
    np.testing.assert_array_equal(data.exprdirs[..., 0], raw["shapedirs"][..., 300])
    small = load_smplx_data(path, num_betas=16, num_expression=12)
    assert small.num_betas == 16 and small.num_expression == 12
    np.testing.assert_array_equal(small.exprdirs[..., 0], raw["shapedirs"][..., 300])
    model = BodyModel(small, dtype=torch.float64)
    betas = torch.zeros(1, 16, dtype=torch.float64)
    betas[0, 15] = 1.0
    np.testing.assert_allclose(model(betas=betas).vertices[0].numpy(),
                               raw["v_template"] + raw["shapedirs"][..., 15], atol=1e-6)
