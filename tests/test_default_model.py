"""The embedded default body model (streamcap/body/data/default_model.npz, exported from anny)."""

import glob
import importlib
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from streamcap.body import load_model
from streamcap.body.default_model import load_default_model_data
from streamcap.body.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS
from streamcap.keypoints import wholebody135 as wb

J = {n: i for i, n in enumerate(JOINT_NAMES)}


@pytest.fixture(scope="module")
def data():
    return load_default_model_data()


@pytest.fixture(scope="module")
def model():
    return load_model("default", dtype=torch.float64)


def _height(vertices: torch.Tensor) -> float:
    return float(vertices[..., 1].max() - vertices[..., 1].min())


def test_layout_is_consistent(data):
    v = data.num_vertices
    assert data.v_template.shape == (v, 3) and data.faces.shape[1] == 3 and data.faces.max() < v
    assert data.shapedirs.shape[:2] == (v, 3) and data.num_betas >= 10
    assert data.exprdirs.shape[:2] == (v, 3) and data.num_expression >= 10
    assert len(data.extra["expression_labels"]) == data.num_expression
    assert data.J_regressor.shape == (NUM_JOINTS, v) and np.array_equal(data.parents, PARENTS)
    np.testing.assert_allclose(data.J_regressor.sum(1), 1.0, atol=1e-4)  # joints move with the mesh
    np.testing.assert_allclose(data.lbs_weights.sum(1), 1.0, atol=1e-5)
    assert (data.lbs_weights >= 0).all()
    assert data.keypoint_vertex_weights.shape == (135, v) and data.keypoint_joint_weights.shape == (135, NUM_JOINTS)
    assert data.keypoint_valid.all()
    rows = data.keypoint_vertex_weights.sum(1) + data.keypoint_joint_weights.sum(1)
    np.testing.assert_allclose(rows, 1.0, atol=1e-5)  # each keypoint is an affine blend
    assert "anny" in data.provenance and "CC0" in data.provenance


def test_loads_are_independent_copies(data):
    other = load_default_model_data()
    other.v_template[:] = 0.0
    assert np.abs(load_default_model_data().v_template).max() > 0.5


def test_every_joint_drives_some_skin_except_eyes(data):
    # soma has no eyeball mesh, so the eye joints skin nothing; every other joint must.
    skinned = (data.lbs_weights > 0.05).sum(0)
    for name in JOINT_NAMES:
        if name not in ("left_eye", "right_eye"):
            assert skinned[J[name]] > 0, name


def test_height_over_shape_space_is_human(model, data):
    base = model(betas=torch.zeros(1, data.num_betas))
    assert 1.55 < _height(base.vertices) < 1.85
    heights = []
    for k in range(10):
        for s in (-2.0, 2.0):
            b = torch.zeros(1, data.num_betas, dtype=torch.float64)
            b[0, k] = s
            heights.append(_height(model(betas=b).vertices))
    assert 1.4 < min(heights) and max(heights) < 2.0
    assert max(heights) - min(heights) > 0.2  # the shape space does vary stature


def test_left_is_left_and_model_faces_plus_z(model):
    out = model()
    j, k = out.joints[0], out.keypoints[0]
    for name in ("left_wrist", "left_hip", "left_shoulder", "left_eye", "left_index3"):
        assert j[J[name], 0] > 0.0 and j[J[name.replace("left", "right")], 0] < 0.0, name
    for name in ("left_big_toe", "left_ear", "left_hand_middle4"):
        assert k[wb.index(name), 0] > 0.0, name
    assert k[wb.index("nose"), 2] > j[J["head"], 2] + 0.05  # nose in front of the head joint
    assert k[wb.index("left_big_toe"), 2] > k[wb.index("left_heel"), 2] + 0.15
    assert j[J["head"], 1] > j[J["pelvis"], 1] > j[J["left_knee"], 1] > j[J["left_ankle"], 1]
    # T-pose rest: wrists level with the shoulders, far out to the side.
    assert abs(float(j[J["left_wrist"], 1] - j[J["left_shoulder"], 1])) < 0.05
    assert j[J["left_wrist"], 0] - j[J["left_shoulder"], 0] > 0.4


def test_face_points_follow_the_ibug_layout(model):
    f = model().keypoints[0, wb.FACE].numpy()
    # image-left (subject's right, -x) first: eye corners, brows, mouth corners, jaw.
    assert f[36, 0] < f[39, 0] < f[42, 0] < f[45, 0]
    assert f[17, 0] < f[21, 0] < f[22, 0] < f[26, 0]
    assert f[48, 0] < f[51, 0] < f[54, 0]
    assert f[0, 0] < f[8, 0] < f[16, 0]
    # top to bottom: brows, eyes, nose tip, mouth, chin.
    assert f[19, 1] > f[37, 1] > f[30, 1] > f[51, 1] > f[57, 1] > f[8, 1]
    assert f[8, 1] == f[:, 1].min()
    assert f[30, 2] == f[27:36, 2].max()  # nose tip is the most anterior nose point
    # Symmetric layout: mirror pairs have opposite x.
    for a, b in ((36, 45), (39, 42), (48, 54), (0, 16), (17, 26), (31, 35)):
        assert abs(f[a, 0] + f[b, 0]) < 0.006, (a, b)


def _winding_number(points: np.ndarray, verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Generalised winding number of points w.r.t. a triangle mesh (Jacobson et al. 2013)."""
    out = np.zeros(len(points))
    for i, p in enumerate(points):
        a, b, c = (verts[faces[:, k]] - p for k in range(3))
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        num = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", b, c) * la + np.einsum("ij,ij->i", c, a) * lb
        out[i] = np.arctan2(num, den).sum() / (2 * np.pi)
    return out


@pytest.mark.parametrize("posed", [False, True])
def test_keypoints_lie_on_or_inside_the_body(model, data, posed):
    rng = np.random.default_rng(3)
    kw = {}
    if posed:  # arms down, knees and elbows bent, a random shape
        body = torch.zeros(1, 21, 3, dtype=torch.float64)
        body[0, J["left_shoulder"] - 1, 2] = -1.2
        body[0, J["right_shoulder"] - 1, 2] = 1.2
        body[0, J["left_knee"] - 1, 0] = body[0, J["right_knee"] - 1, 0] = 0.8
        body[0, J["left_elbow"] - 1, 1] = -0.9
        kw = dict(body_pose=body.reshape(1, 63), betas=torch.from_numpy(rng.uniform(-1.5, 1.5, (1, data.num_betas))))
    out = model(**kw)
    verts, kp = out.vertices[0].numpy(), out.keypoints[0].numpy()
    surface = data.keypoint_vertex_weights.sum(1) > 0.5
    d = np.min(np.linalg.norm(kp[surface, None] - verts[None], axis=2), axis=1)
    assert d.max() < 0.012, [wb.NAMES[i] for i in np.flatnonzero(surface)[d >= 0.012]]
    inner = np.flatnonzero(~surface)
    wn = _winding_number(kp[inner], verts, data.faces)
    assert (wn > 0.5).all(), [wb.NAMES[i] for i in inner[wn <= 0.5]]


def _anny_ready() -> str | None:
    try:
        importlib.import_module("anny")
    except ImportError:
        return "anny is not installed (export-time dependency)"
    cache = Path(os.environ.get("ANNY_CACHE_DIR", Path.home() / ".cache" / "anny"))
    if not glob.glob(str(cache / "**" / "build_model_data_*"), recursive=True):
        return f"anny's model cache in {cache} is not built (the first build takes minutes)"
    return None


@pytest.mark.skipif(_anny_ready() is not None, reason=str(_anny_ready()))
def test_shape_space_reproduces_unseen_anny_meshes(data):
    import tools.export_default_model as export

    anny_model = export.load_anny()
    phen = export.sample_phenotypes(anny_model, 4, seed=123)  # not the export's seed
    verts_a, heads = export.anny_rest(anny_model, phen)
    weights = export.merged_weights(anny_model)
    rot = data.extra["anny_tpose_rotations"]
    verts, joints = export.lbs(verts_a, export.smplx_joints(anny_model, heads), rot, weights)
    errors = export.shape_errors_mm(data.v_template.astype(np.float64), data.shapedirs.astype(np.float64),
                                    verts, (10, data.num_betas))
    reported = data.extra["metrics"]["shape_error_heldout"]
    assert errors[data.num_betas]["mean_mm"] < 2 * reported[str(data.num_betas)]["mean_mm"] + 0.05
    assert errors[10]["mean_mm"] < 2 * reported["10"]["mean_mm"] + 0.1
    assert errors[data.num_betas]["max_mm"] < 15.0
    # Joints regressed from anny's vertices match anny's own bone heads.
    jerr = np.linalg.norm(np.einsum("jv,nvc->njc", data.J_regressor, verts) - joints, axis=2)
    assert jerr.mean() < 1e-3
