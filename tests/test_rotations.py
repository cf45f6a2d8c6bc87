"""Rotation conversions against scipy.spatial.transform, gradients at and near zero angle."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from streamcap.body import rotations as rot


def _rotvecs(rng, n=200):
    """Random rotation vectors covering zero, tiny, ordinary and near-pi angles."""
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-9, 1e-5, 1e-3], rng.uniform(0, np.pi - 1e-3, n - 6), [np.pi - 1e-4, 3.0]])
    return axes * angles[:, None]


def test_axis_angle_to_matrix_matches_scipy(rng):
    r = _rotvecs(rng)
    got = rot.axis_angle_to_matrix(torch.tensor(r)).numpy()
    np.testing.assert_allclose(got, Rotation.from_rotvec(r).as_matrix(), atol=1e-12)


def test_batched_shapes_and_float32(rng):
    r = torch.tensor(_rotvecs(rng, 24).reshape(2, 3, 4, 3), dtype=torch.float32)
    m = rot.axis_angle_to_matrix(r)
    assert m.shape == (2, 3, 4, 3, 3) and m.dtype == torch.float32
    np.testing.assert_allclose(m.numpy().reshape(-1, 3, 3),
                               Rotation.from_rotvec(r.numpy().reshape(-1, 3).astype(np.float64)).as_matrix(), atol=2e-6)


def test_matrix_to_quaternion_xyzw_matches_scipy(rng):
    r = _rotvecs(rng)
    mats = Rotation.from_rotvec(r).as_matrix()
    q = rot.matrix_to_quaternion(torch.tensor(mats)).numpy()
    ref = Rotation.from_matrix(mats).as_quat()  # scipy is (x, y, z, w)
    ref = np.where(ref[:, 3:4] < 0, -ref, ref)
    np.testing.assert_allclose(q, ref, atol=1e-9)


def test_quaternion_to_matrix_matches_scipy(rng):
    q = rng.normal(size=(100, 4))
    np.testing.assert_allclose(rot.quaternion_to_matrix(torch.tensor(q)).numpy(),
                               Rotation.from_quat(q).as_matrix(), atol=1e-12)


def test_matrix_to_axis_angle_round_trip(rng):
    r = _rotvecs(rng)[:-2]  # below pi, where the axis-angle is unique
    got = rot.matrix_to_axis_angle(torch.tensor(Rotation.from_rotvec(r).as_matrix())).numpy()
    np.testing.assert_allclose(got, r, atol=1e-7)
    np.testing.assert_allclose(rot.quaternion_to_axis_angle(rot.axis_angle_to_quaternion(torch.tensor(r))).numpy(),
                               r, atol=1e-9)


def test_rotation_6d_round_trip(rng):
    mats = torch.tensor(Rotation.from_rotvec(_rotvecs(rng)).as_matrix())
    back = rot.rotation_6d_to_matrix(rot.matrix_to_rotation_6d(mats))
    np.testing.assert_allclose(back.numpy(), mats.numpy(), atol=1e-12)


def test_gradient_at_zero_angle_is_the_skew_generator():
    zero = torch.zeros(3, dtype=torch.float64)
    jac = torch.autograd.functional.jacobian(rot.axis_angle_to_matrix, zero)  # (3, 3, 3)
    assert torch.isfinite(jac).all()
    for k in range(3):
        e = torch.zeros(3, dtype=torch.float64)
        e[k] = 1
        expected = torch.tensor(Rotation.from_rotvec(1e-7 * e.numpy()).as_matrix() - np.eye(3)) / 1e-7
        torch.testing.assert_close(jac[..., k], expected, atol=1e-6, rtol=0)


@pytest.mark.parametrize("scale", [1e-5, 1e-2, 1.0])
def test_gradcheck(scale):
    torch.manual_seed(0)
    x = (torch.randn(4, 3, dtype=torch.float64) * scale).requires_grad_()
    assert torch.autograd.gradcheck(rot.axis_angle_to_matrix, (x,))
    m = rot.axis_angle_to_matrix(x.detach()).requires_grad_()
    assert torch.autograd.gradcheck(rot.matrix_to_axis_angle, (m,))
