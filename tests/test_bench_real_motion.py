"""tools/bench_fit_real_motion.py: its scorer on constructed cases, the studio's parameter-driven
motion source, the BVH retargeting (needs ../shared/data/motion-prior, else skipped) and a tiny
end-to-end take (1 person, 4 views, a few frames) through the real tracker and fitter."""

import json

import numpy as np
import pytest
import torch

from conftest import SHARED_DATA, load_tool
from streamcap.studio import people_from_params, render_scene

MOTION = SHARED_DATA / "motion-prior"


def _bench():
    return load_tool("bench_fit_real_motion")


def _needs_motion():
    if not _bench().motion_available(MOTION):
        pytest.skip(f"real mocap clips not found at {MOTION} (../shared/data/motion-prior is beside the repo in CI only)")


@pytest.fixture(scope="module")
def truth_body(tmp_path_factory):
    return _bench().truth_model(tmp_path_factory.mktemp("truth"))


def _person(seed=0):
    rng = np.random.default_rng(seed)
    kp = np.ones((135, 4))
    kp[:, :3] = rng.normal(0, 0.4, (135, 3)) + [0.0, 0.0, 1.0]
    return kp


def test_scorer_exact_prediction_scores_zero():
    b = _bench()
    truth = {0: _person(0), 1: _person(1) + [2.0, 0, 0, 0]}
    sc = b.Scorer()
    sc.add(truth, {7: truth[0].copy(), 9: truth[1].copy()})
    r = sc.result()
    assert r["recall"] == 1.0 and r["precision"] == 1.0
    for g in ("body", *b.GROUPS):
        assert r[g] == pytest.approx(0.0, abs=1e-9)
    assert r["coverage"] == 1.0


def test_scorer_shifted_prediction_scores_the_shift():
    b = _bench()
    truth = {0: _person(0)}
    shift = np.array([0.03, -0.04, 0.0])  # 50 mm
    pred = truth[0].copy()
    pred[:, :3] += shift
    sc = b.Scorer()
    assert sc.add(truth, {3: pred}) == [(0, 3)]
    r = sc.result()
    for g in ("body", *b.GROUPS):
        assert r[g] == pytest.approx(50.0)


def test_scorer_missing_joints_false_positives_and_misses():
    b = _bench()
    truth = {0: _person(0), 1: _person(1) + [2.0, 0, 0, 0]}
    pred = truth[0].copy()
    pred[b.GROUPS["feet"], 3] = 0.0  # no feet: coverage drops, feet unscored
    far = _person(2) + [0.0, 5.0, 0.0, 0.0]  # nowhere near anyone: a false positive
    sc = b.Scorer()
    pairs = sc.add(truth, {4: pred, 5: far})
    assert pairs == [(0, 4)]
    r = sc.result()
    assert r["recall"] == 0.5 and r["precision"] == 0.5
    assert r["coverage"] == pytest.approx(19 / 25)
    assert np.isnan(r["feet"]) and r["body"] == pytest.approx(0.0, abs=1e-9)


def test_choose_window_prefers_tagged_frames_and_avoids_glitches():
    b = _bench()
    tag = np.zeros(100, bool)
    tag[40:60] = True
    bad = np.zeros(100, bool)
    assert 35 <= b.choose_window(tag, bad, 30) <= 40
    bad[45] = True  # every window over the tagged run now has a glitch frame
    s = b.choose_window(tag, bad, 30)
    assert s + 30 <= 45 or s > 45
    assert b.choose_window(tag, np.ones(100, bool), 30) is None
    assert list(np.nonzero(b.suspect_frames("3-5 9-9", 12))[0]) == [3, 4, 5, 9]


def test_people_from_params_floor_and_consistency(truth_body):
    F = 5
    rng = np.random.default_rng(0)
    motion = {"betas": rng.normal(0, 1, 10), "global_orient": np.tile([np.pi / 2, 0.0, 0.0], (F, 1)),
              "body_pose": rng.normal(0, 0.2, (F, 63)), "transl": rng.normal(0, 0.3, (F, 3))}
    people = people_from_params(truth_body, [motion], with_vertices=True)
    assert people.keypoints.shape == (1, F, 135, 3) and people.present.all()
    np.testing.assert_allclose(people.vertices[0, :, :, 2].min(axis=1), 0.0, atol=1e-5)
    p = people.params[0]
    with torch.no_grad():
        again = truth_body.forward(**{k: torch.as_tensor(v) for k, v in p.items()}, keypoints_only=True)
    np.testing.assert_allclose(again.keypoints.numpy(), people.keypoints[0], atol=1e-4)
    cap = render_scene("custom", num_views=3, fps=24.0, seed=1, model=truth_body, motion=[motion])
    assert cap.num_people == 1 and len(cap.frames) == F and cap.fps == 24.0
    np.testing.assert_allclose(cap.truth[2].people[0].keypoints3d[:, :3], people.keypoints[0, 2], atol=1e-9)


def test_truth_body_is_not_the_fitted_body(truth_body):
    from streamcap.body import load_model

    fitted = load_model("default")
    with torch.no_grad():
        a = truth_body.forward(betas=torch.zeros(1, truth_body.num_betas), keypoints_only=True).keypoints[0, :25]
        b = fitted.forward(betas=torch.zeros(1, fitted.num_betas), keypoints_only=True).keypoints[0, :25]
    # same layout, different bodies: hips, shoulders, feet sit elsewhere (centimetres apart after centring)
    a, b = a - a[8], b - b[8]
    assert float((a - b).norm(dim=1).max()) > 0.05


def test_retargeted_clip_keeps_the_mocap_limb_directions(truth_body):
    _needs_motion()
    b = _bench()
    betas = np.zeros(10)
    rest = b.rest_joints_of(truth_body, betas)
    params, info = b.bvh_case_motion("23_03", "kneel", 24, rest, betas, 0.0, np.zeros(2), MOTION)
    assert info["frames"] == 24 and info["tagged_fraction"] > 0.5
    people = people_from_params(truth_body, [params])
    bvh, _, root, _, _ = b.load_clip(MOTION, "23_03")
    local, r = b.bvh_local_rotations(bvh)
    _, X, _ = b.bvh_world(bvh, local, r)
    X = X[info["start"]:info["start"] + 24] @ b.BVH_TO_WORLD.T
    k = {n: i for i, n in enumerate(bvh.names)}
    jt = people.joints[0]
    for a, c, ba, bc in (("left_shoulder", "left_elbow", "lShldr", "lForeArm"), ("right_knee", "right_ankle", "rShin", "rFoot"),
                         ("left_hip", "left_knee", "lThigh", "lShin")):
        ang = b._angle(jt[:, b.J[c]] - jt[:, b.J[a]], X[:, k[bc]] - X[:, k[ba]])
        assert ang.max() < 0.5, (a, c)


@pytest.mark.parametrize("motion", ["scripted", "real"])
def test_tiny_case_end_to_end(tmp_path, motion):
    if motion == "real":
        _needs_motion()
    b = _bench()
    out = tmp_path / "bench.json"
    assert b.main(["--cases", "kneel", "--views", "4", "--frames", "8", "--shapes", "1", "--clips", "1",
                   "--motion", motion, "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["config"]["motion"] == motion
    (row,) = res["rows"]
    assert row["case"] == "kneel" and row["views"] == 4 and row["takes"] == 1 and row["frames"] == 8
    # tracks confirm after a few frames: some of the person-frames are published and matched
    assert 0 < row["fit"]["recall"] <= 1 and row["fit"]["precision"] > 0
    assert row["oracle"]["recall"] > 0.5
    for variant in ("fit", "tri", "oracle", "fit_on_tri_joints"):
        assert np.isfinite(row[variant]["body"]) and row[variant]["body"] >= 0
    assert set(b.GROUPS) <= set(row["fit"])
    (take,) = res["takes"]
    assert len(take["betas"][0]) == 10 and take["people"] == 1
