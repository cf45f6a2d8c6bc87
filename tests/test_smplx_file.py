"""SMPL-X file loader: path resolution, env var, pkl variants, clear errors for bad files."""

import importlib
import pickle
import sys

import numpy as np
import pytest
import torch

import streamcap.body as body
from streamcap.body import SMPLXFileError, load_model, load_smplx_data
from streamcap.body.smplx_file import VERTEX_IDS
from conftest import load_tool



def _tool():
    return load_tool("make_synthetic_smplx")


@pytest.fixture(scope="module")
def arrays():
    return _tool().make_synthetic_smplx_arrays(10, 10, seed=0)


def _write(tmp_path, arrays, **changes):
    a = dict(arrays)
    for k, v in changes.items():
        if v is None:
            a.pop(k)
        else:
            a[k] = v
    return _tool().write_synthetic_smplx(tmp_path, "npz", arrays=a)


def test_folder_and_env_var(tmp_path, arrays, monkeypatch):
    path = _write(tmp_path, arrays)
    monkeypatch.setenv("STREAMCAP_SMPLX", str(tmp_path))
    from_env = load_smplx_data()
    from_dir = load_smplx_data(tmp_path)
    assert from_env.extra["source_path"] == from_dir.extra["source_path"] == str(path)
    np.testing.assert_array_equal(from_env.v_template, arrays["v_template"])


def test_keypoint_map_uses_standard_vertex_ids(arrays, tmp_path):
    data = load_smplx_data(_write(tmp_path, arrays))
    kvw = data.keypoint_vertex_weights
    assert kvw.shape == (135, 10475) and data.keypoint_joint_weights.shape == (135, 55)
    assert kvw[0, VERTEX_IDS["nose"]] == 1 and kvw[19, VERTEX_IDS["LBigToe"]] == 1
    # Each keypoint row is a convex combination (a joint, a vertex or a landmark blend), except
    # the 17 contour rows that the model fills from the dynamic contour.
    row_sums = kvw.sum(1) + data.keypoint_joint_weights.sum(1)
    np.testing.assert_allclose(row_sums[:67], 1)
    np.testing.assert_allclose(row_sums[67:84], 0)
    np.testing.assert_allclose(row_sums[84:], 1)
    assert data.dynamic_lmk_faces_idx.shape == (79, 17)


def test_missing_file_and_folder_say_where_smplx_comes_from(tmp_path, monkeypatch):
    with pytest.raises(SMPLXFileError, match=r"not found.*smpl-x\.is\.tue\.mpg\.de"):
        load_smplx_data(tmp_path / "nope.npz")
    with pytest.raises(SMPLXFileError, match=r"no SMPLX_NEUTRAL\.npz or \.pkl.*smpl-x\.is\.tue\.mpg\.de"):
        load_smplx_data(tmp_path)
    monkeypatch.delenv("STREAMCAP_SMPLX", raising=False)
    with pytest.raises(SMPLXFileError, match="STREAMCAP_SMPLX"):
        load_smplx_data()


def test_missing_key_is_named(tmp_path, arrays):
    with pytest.raises(SMPLXFileError, match=r"key 'posedirs' missing"):
        load_smplx_data(_write(tmp_path, arrays, posedirs=None))


def test_wrong_shape_is_named(tmp_path, arrays):
    with pytest.raises(SMPLXFileError, match=r"key 'weights' has shape \(10475, 54\), expected \(10475, 55\)"):
        load_smplx_data(_write(tmp_path, arrays, weights=arrays["weights"][:, :54]))
    with pytest.raises(SMPLXFileError, match=r"'shapedirs' has 5 components"):
        load_smplx_data(_write(tmp_path, arrays, shapedirs=arrays["shapedirs"][:, :, :5]))


def test_wrong_kinematic_tree_is_named(tmp_path, arrays):
    kt = arrays["kintree_table"].copy()
    kt[0, 18] = 15
    with pytest.raises(SMPLXFileError, match=r"kintree_table.*joints \[18\]"):
        load_smplx_data(_write(tmp_path, arrays, kintree_table=kt))


def test_garbage_file(tmp_path):
    p = tmp_path / "SMPLX_NEUTRAL.pkl"
    p.write_bytes(b"not a pickle")
    with pytest.raises(SMPLXFileError, match=r"SMPLX_NEUTRAL\.pkl: cannot read"):
        load_smplx_data(p)
    q = tmp_path / "SMPLX_NEUTRAL.pkl2"
    q.write_bytes(b"x")
    with pytest.raises(SMPLXFileError, match="expected an SMPL-X .npz or .pkl"):
        load_smplx_data(q)
    r = tmp_path / "list.pkl"
    r.write_bytes(pickle.dumps([1, 2]))
    with pytest.raises(SMPLXFileError, match="expected a dict of arrays"):
        load_smplx_data(r)


def test_pkl_with_sparse_regressor_and_chumpy_objects(tmp_path, arrays):
    tool = _tool()
    path = tool.write_synthetic_smplx(tmp_path, "pkl", arrays=arrays, chumpy=True)
    assert b"chumpy.ch" in path.read_bytes()[:20000] and b"scipy.sparse" in path.read_bytes()
    assert "chumpy" not in sys.modules
    data = load_smplx_data(path)
    np.testing.assert_array_equal(data.J_regressor, arrays["J_regressor"])
    np.testing.assert_array_equal(data.shapedirs, arrays["shapedirs"][:, :, :10])


def test_num_components_out_of_range(tmp_path, arrays):
    with pytest.raises(SMPLXFileError, match="asked for 11 betas"):
        load_smplx_data(_write(tmp_path, arrays), num_betas=11)


def test_load_model_default_spec():
    try:
        importlib.import_module("streamcap.body.default_model")
    except ImportError:
        with pytest.raises(RuntimeError, match="default body model is not available"):
            load_model("default")
    else:
        model = load_model("default", dtype=torch.float64)
        assert model().joints.shape == (1, 55, 3)


def test_load_model_path_gender(tmp_path, arrays):
    _tool().write_synthetic_smplx(tmp_path, "npz", arrays=arrays, gender="FEMALE")
    assert body.load_model(tmp_path, gender="female").data.name == "smplx-female"
