"""Association kernels and matching: pair affinities, multi-way grouping, appearance descriptors."""

from __future__ import annotations

import numpy as np

from streamcap.association import (
    AssociationConfig,
    Associator,
    PartColorHistogram,
    cluster_views,
    gated_assignment,
    part_distance,
    reference_view_matching,
)
from streamcap.association.affinity import ray_pair_affinity, reprojection_affinity
from streamcap.frames import Detection2D, MultiViewFrame
from streamcap.keypoints.wholebody135 import NUM_KEYPOINTS
from test_tracking import person, ring_rig


def _detection(cam, joints, rng, noise=1.0):
    kp = np.zeros((NUM_KEYPOINTS, 3))
    kp[:25, :2] = cam.project(joints) + rng.normal(0, noise, (25, 2))
    kp[:25, 2] = 0.9
    return kp


def test_ray_pair_affinity_separates_people_and_ignores_same_view(rng):
    rig = ring_rig(3)
    a, b = person(np.array([0.0, 0.0])), person(np.array([0.9, -0.7]))
    kps = [_detection(cam, p, rng) for cam in rig.cameras for p in (a, b)]
    view = np.repeat(np.arange(3), 2)
    o, d = zip(*[rig[int(v)].rays(k[:25, :2]) for v, k in zip(view, kps)])
    aff = ray_pair_affinity(np.stack(o), np.stack(d), np.stack(kps)[:, :25, 2], view, 0.15, 4)
    who = np.tile([0, 1], 3)
    for i in range(6):
        for v in range(3):
            if v == view[i]:
                continue
            same, other = (np.flatnonzero((view == v) & (who == w))[0] for w in (who[i], 1 - who[i]))
            assert aff[i, same] > 0.9 and aff[i, same] > aff[i, other] + 0.2
    # a single view pair can be ambiguous (rays of different people cross), the average is not
    assert aff[who[:, None] != who[None, :]].mean() < 0.3
    assert aff[0, 1] == 0 and np.allclose(aff, aff.T) and np.all(np.diag(aff) == 0)


def test_reprojection_affinity_prefers_the_predicted_person(rng):
    cam = ring_rig(2)[0]
    a, b = person(np.array([0.0, 0.0])), person(np.array([0.6, 0.0]))
    dets = np.stack([_detection(cam, b, rng), _detection(cam, a, rng)])[:, :25]
    proj = np.stack([cam.project(a), cam.project(b)])[:, None].repeat(2, axis=1)  # (T=2, D=2, 25, 2)
    aff = reprojection_affinity(proj, np.ones((2, 2, 25), bool), dets, np.full(2, 400.0), 0.25, 4)
    assert aff[0, 1] > 0.9 and aff[1, 0] > 0.9 and aff[0, 0] < aff[0, 1] and aff[1, 1] < aff[1, 0]


def test_cluster_views_is_cycle_consistent_where_reference_matching_is_not():
    # detections: 0 (view 0), 1 (view 1), 2 (view 2), 3 (view 2). 0 matches 1 and 2, but 1 disagrees
    # with 2 and agrees with 3: a reference-view scheme glues 0-1-2 together, all-pairs linkage does not.
    view = np.array([0, 1, 2, 2])
    aff = np.zeros((4, 4))
    for i, j, v in ((0, 1, 0.9), (0, 2, 0.8), (1, 2, 0.0), (0, 3, 0.35), (1, 3, 0.9)):
        aff[i, j] = aff[j, i] = v
    ref = reference_view_matching(aff, view, 0.3)
    assert [0, 1, 2] in ref
    multi = cluster_views(aff, view, 0.3, 0.5)
    assert [0, 1, 2] not in multi
    for cl in multi:
        assert len(set(view[cl])) == len(cl)  # one detection per view per cluster
        if len(cl) > 1:
            assert min(aff[i, j] for i in cl for j in cl if i < j) > 0.3
    assert sorted(sum(multi, [])) == [0, 1, 2, 3]


def test_gated_assignment_drops_pairs_below_the_gate():
    aff = np.array([[0.9, 0.1], [0.2, 0.15]])
    assert gated_assignment(aff, 0.3) == [(0, 0)]
    assert gated_assignment(np.zeros((0, 3)), 0.3) == []


def test_reference_matching_option_runs_end_to_end(rng):
    rig = ring_rig(4)
    people = [person(np.array([0.0, 0.0])), person(np.array([0.9, -0.5]), 0.9)]
    views = {cam.name: [Detection2D(_detection(cam, p, rng)) for p in people[:: 1 if i % 2 else -1]] for i, cam in enumerate(rig.cameras)}
    frame = MultiViewFrame(0, 0, views)
    for matching in ("multiway", "reference"):
        out = Associator(rig, AssociationConfig(matching=matching)).associate(frame, [])
        assert len(out.groups) == 2 and not out.unassigned
        for g in out.groups:  # each group holds one person in all four views
            cams = [rig[v] for v in g]
            first = views[cams[0].name][g[0]].keypoints[:25, :2]
            target = 0 if np.abs(first - rig[0].project(people[0])).mean() < 5 else 1
            for v, i in g.items():
                assert np.abs(views[rig[v].name][i].keypoints[:25, :2] - rig[v].project(people[target])).mean() < 5


def test_validation_relabels_a_detection_its_other_views_disagree_with():
    """Paper Eq. 7: temporal evidence in view 0 is misleading (it prefers the swap), the other views
    agree on the true owners; the validated assignment must follow the other views."""
    view = np.array([0, 0, 1, 1, 2, 2])
    truth = np.array([0, 1, 0, 1, 0, 1])  # track owning each detection
    temporal = np.where(truth[None, :] == np.arange(2)[:, None], 0.9, 0.1)
    temporal[:, :2] = [[0.5, 0.6], [0.6, 0.5]]
    pair = np.where(truth[:, None] == truth[None, :], 0.9, 0.05) * (view[:, None] != view[None, :])
    initial = np.full(6, -1)
    for v in range(3):
        sel = np.flatnonzero(view == v)
        for t, d in gated_assignment(temporal[:, sel], 0.25):
            initial[sel[d]] = t
    assert list(initial[:2]) == [1, 0]  # temporal alone swaps view 0
    validated = Associator(ring_rig(3))._validate(initial, temporal, pair, view)
    assert list(validated) == list(truth)


def test_part_color_histogram_tells_clothing_apart():
    rig = ring_rig(1)
    cam = rig[0]
    img_red = np.zeros((960, 1280, 3), np.uint8)
    img_red[:] = (40, 40, 200)  # BGR red shirt everywhere
    img_blue = img_red.copy()
    img_blue[:] = (200, 60, 30)
    kp = np.zeros((NUM_KEYPOINTS, 3))
    kp[:25, :2] = cam.project(person(np.zeros(2)))
    kp[:25, 2] = 0.9
    ex = PartColorHistogram()
    red, blue = ex(img_red, kp[None]), ex(img_blue, kp[None])
    assert red.shape == (1, ex.size)
    d_same = part_distance(red, red, ex.part_size)[0, 0]
    d_diff = part_distance(red, blue, ex.part_size)[0, 0]
    assert d_same < 1e-6 and d_diff > 0.9
    # a detection whose limbs are all missing has no descriptor
    empty = np.zeros((1, NUM_KEYPOINTS, 3))
    assert np.isnan(ex(img_red, empty)).all()
    assert np.isnan(part_distance(red, ex(img_red, empty), ex.part_size)[0, 0])


def test_per_view_assignment_equals_independent_hungarians(rng):
    from streamcap.association import per_view_assignment

    for trial in range(20):
        T, V = rng.integers(1, 5), rng.integers(1, 6)
        view = rng.integers(0, V, rng.integers(1, 15))
        aff = rng.uniform(0, 1, (T, len(view)))
        joint = per_view_assignment(aff, view, V, 0.3)
        total_joint = sum(aff[t, d] for d, t in enumerate(joint) if t >= 0)
        total_sep = 0.0
        for v in range(V):
            sel = np.flatnonzero(view == v)
            pairs = gated_assignment(aff[:, sel], 0.3)
            total_sep += sum(aff[t, sel[d]] for t, d in pairs)
            owners = joint[sel][joint[sel] >= 0]
            assert len(set(owners.tolist())) == len(owners)  # one detection per person per view
        assert np.all(aff[joint[joint >= 0], np.flatnonzero(joint >= 0)] >= 0.3)
        assert np.isclose(total_joint, total_sep)
