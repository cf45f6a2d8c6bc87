"""Collision proxies (streamcap.body.collision) on a synthetic file in the SMPL-X layout."""

from __future__ import annotations


import numpy as np
import pytest
import torch

from streamcap.body import load_model
from streamcap.body.collision import (_percentiles, build_capsules, capsule_penetration, collision_term, mesh_penetration,
                                      pairwise_penetration, pose_capsules, pose_capsules_batch, segment_distance)
from streamcap.body.skeleton import JOINT_NAMES
from streamcap.fitting.kinematics import KeypointKinematics
from conftest import load_tool



def _tool():
    return load_tool("make_synthetic_smplx")


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    path = _tool().write_synthetic_smplx(tmp_path_factory.mktemp("smplx_coll"), "npz")
    return load_model(path, dtype=torch.float64)


def _t(*xs):
    return [torch.tensor(x, dtype=torch.float64) for x in xs]


def test_segment_distance_hand_computed():
    # perpendicular skew segments: x axis [0,1] at z=0 and a vertical segment above x=0.5, 1 m away in y
    d, s, t = segment_distance(*_t([0, 0, 0], [1, 0, 0], [0.5, 1, -1], [0.5, 1, 1]))
    assert float(d) == pytest.approx(1.0) and float(s) == pytest.approx(0.5) and float(t) == pytest.approx(0.5)
    # parallel, offset along the axis beyond the end: closest are the end points (1,0,0)-(2,0.3,0)
    d, s, t = segment_distance(*_t([0, 0, 0], [1, 0, 0], [2, 0.3, 0], [3, 0.3, 0]))
    assert float(d) == pytest.approx(np.hypot(1.0, 0.3))
    # degenerate (point) segment
    d, _, _ = segment_distance(*_t([0, 0, 0], [0, 0, 0], [0, 0, 2], [1, 0, 2]))
    assert float(d) == pytest.approx(2.0)


def test_segment_distance_matches_dense_sampling(rng):
    a0, a1, b0, b1 = (rng.normal(size=(50, 3)) for _ in range(4))
    d, _, _ = segment_distance(*(torch.as_tensor(x) for x in (a0, a1, b0, b1)))
    u = np.linspace(0, 1, 201)
    pa = a0[:, None] + u[None, :, None] * (a1 - a0)[:, None]
    pb = b0[:, None] + u[None, :, None] * (b1 - b0)[:, None]
    brute = np.linalg.norm(pa[:, :, None] - pb[:, None, :], axis=-1).min((1, 2))
    assert np.all(d.numpy() <= brute + 1e-9)
    assert np.allclose(d.numpy(), brute, atol=2e-2)


def test_capsule_penetration_hand_computed():
    ends_a = torch.tensor([[[[0.0, 0, 0], [1, 0, 0]]]], dtype=torch.float64)
    ends_b = torch.tensor([[[[0.0, 0.15, 0], [1, 0.15, 0]], [[0.0, 1.0, 0], [1, 1.0, 0]]]], dtype=torch.float64)
    pen = capsule_penetration(ends_a, torch.tensor([0.1], dtype=torch.float64), ends_b,
                              torch.tensor([0.1, 0.1], dtype=torch.float64))
    assert pen.shape == (1, 1, 2)
    assert float(pen[0, 0, 0]) == pytest.approx(0.05) and float(pen[0, 0, 1]) == 0.0


def test_capsules_from_the_model(model):
    caps = build_capsules(model.data)
    names = list(caps.names)
    assert "left_knee" in names and "head" in names and "spine2" in names
    assert torch.all(caps.radius > 0.005) and torch.all(caps.radius < 0.25)
    length = (caps.ends[:, 1] - caps.ends[:, 0]).norm(dim=1)
    # the shin and forearm capsules are long and thin, along their bones
    k = names.index("left_knee")
    assert 0.2 < float(length[k]) < 0.5 and float(caps.radius[k]) < float(length[k]) / 2
    # neighbouring parts never count as self collisions
    i, j = names.index("left_knee"), names.index("left_hip")
    assert not caps.self_pairs[min(i, j), max(i, j)]
    # a bigger body (first shape component = stature for the synthetic file) gets longer capsules
    big = build_capsules(model.data, np.array([2.0] + [0.0] * 9))
    assert float((big.ends[k, 1] - big.ends[k, 0]).norm()) != pytest.approx(float(length[k]))


def test_posed_capsules_follow_their_joint(model):
    caps = build_capsules(model.data)
    kin = KeypointKinematics(model)
    L = kin.num_coeffs
    pose = torch.zeros(2, 55, 3, dtype=torch.float64)
    pose[1, JOINT_NAMES.index("left_elbow"), 1] = -1.2  # bend the left elbow
    st = kin.forward(pose, torch.zeros(2, 3, dtype=torch.float64), torch.zeros(2, L, dtype=torch.float64))
    ends = pose_capsules(caps, st.rot_world, st.joints)
    assert torch.allclose(pose_capsules_batch([caps, caps], st.rot_world, st.joints), ends)
    moved = (ends[1] - ends[0]).norm(dim=-1).max(dim=-1).values
    names = list(caps.names)
    assert float(moved[names.index("left_elbow")]) > 0.05  # the forearm swings
    assert float(moved[names.index("left_shoulder")]) < 1e-9  # the upper arm does not
    assert float(moved[names.index("right_elbow")]) < 1e-9


def test_collision_term_between_and_within_people(model):
    caps = build_capsules(model.data)
    kin = KeypointKinematics(model)
    L = kin.num_coeffs
    pose = torch.zeros(2, 55, 3, dtype=torch.float64)
    near = torch.tensor([[0.0, 0, 0], [0.15, 0, 0]], dtype=torch.float64)
    far = torch.tensor([[0.0, 0, 0], [3.0, 0, 0]], dtype=torch.float64)
    coeffs = torch.zeros(2, L, dtype=torch.float64)
    e_near = collision_term(pose_capsules(caps, *_fk(kin, pose, near, coeffs)), caps, self_collision=False)
    e_far = collision_term(pose_capsules(caps, *_fk(kin, pose, far, coeffs)), caps, self_collision=False)
    assert torch.all(e_near > 0) and torch.allclose(e_far, torch.zeros(2, dtype=torch.float64))
    assert torch.allclose(e_near[0], e_near[1])  # symmetric pair
    # within one person: at rest no excluded-free pair overlaps; crossing the left forearm through the torso does
    rest = collision_term(pose_capsules(caps, *_fk(kin, pose[:1], far[:1], coeffs[:1])), caps)
    assert float(rest[0]) == 0.0
    bent = pose[:1].clone()
    bent[0, JOINT_NAMES.index("left_shoulder")] = torch.tensor([0.0, 0.0, -1.3], dtype=torch.float64)  # arm down
    bent[0, JOINT_NAMES.index("left_elbow")] = torch.tensor([0.0, 0.0, -2.0], dtype=torch.float64)  # hand into the belly
    e_self = collision_term(pose_capsules(caps, *_fk(kin, bent, far[:1], coeffs[:1])), caps)
    assert float(e_self[0]) > 0


def test_pairwise_penetration_is_every_capsule_pair(model):
    """The compiled contacts (bounding-sphere culling) give every pair's depth as capsule_penetration
    does, between three people in contact and against obstacles."""
    caps = [build_capsules(model.data) for _ in range(3)]
    kin = KeypointKinematics(model)
    g = torch.Generator().manual_seed(2)
    pose = 0.4 * torch.randn(3, 55, 3, generator=g, dtype=torch.float64)
    transl = torch.tensor([[0.0, 0, 0], [0.12, 0.05, 0], [0.0, 0.2, 0.05]], dtype=torch.float64)
    st = kin.forward(pose, transl, torch.zeros(3, kin.num_coeffs, dtype=torch.float64))
    ends = pose_capsules_batch(caps, st.rot_world, st.joints)
    obstacles = ends + 0.03
    radius = caps[0].radius
    for other in (None, obstacles):
        pen, _, _ = pairwise_penetration(ends, caps, other, self_collision=False)
        ref_other = ends if other is None else other
        for a in range(3):
            for b in range(3):
                ref = torch.zeros(len(radius), len(radius), dtype=torch.float64) if a == b else \
                    capsule_penetration(ends[a:a + 1], radius, ref_other[b:b + 1], radius)[0]
                assert torch.allclose(pen[a, b], ref, atol=1e-12)
        assert float(pen.gt(0).sum()) > 5, "the test needs contacts"
        assert float(pen.eq(0).sum()) > 0.5 * pen.numel(), "and pairs apart"


def _fk(kin, pose, transl, coeffs):
    st = kin.forward(pose, transl, coeffs)
    return st.rot_world, st.joints


def test_mesh_penetration_metric(model):
    with torch.no_grad():
        v = model(betas=torch.zeros(1, 10, dtype=torch.float64)).vertices[0].numpy()
    faces = model.faces.numpy()
    overlap = mesh_penetration(v, v + np.array([0.1, 0.0, 0.0]), faces)
    apart = mesh_penetration(v, v + np.array([3.0, 0.0, 0.0]), faces)
    assert overlap["inside_fraction"] > 0.01 and 0 < overlap["max_depth_m"] < 0.3
    assert apart == {"inside_fraction": 0.0, "max_depth_m": 0.0, "mean_depth_m": 0.0}


def test_capsule_percentiles_are_numpys(rng):
    for n in (8, 9, 100, 1007, 3925):
        a = rng.normal(size=n)
        for q in ([70], [5, 95], [0, 100], [50]):
            assert np.array_equal(_percentiles(a, q), np.percentile(a, q))
