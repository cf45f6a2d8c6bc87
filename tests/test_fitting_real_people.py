"""What makes the fit hold on real people: OpenPose's torso keypoints, the closed-form birth pose,
evidence and confidence of every output keypoint, the disagreement status, restarts, snapshot mode,
and on real ground truth (Panoptic pizza1, skipped without ../shared) the fit beating its own
triangulation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import load_tool, ring_rig, shared_path
from streamcap.body import load_model
from streamcap.cameras.triangulation import triangulate
from streamcap.fitting import FitterConfig, MultiPersonFitter, PersonObservation
from streamcap.fitting.initialise import pose_from_skeleton
from streamcap.keypoints import evidence as ev
from streamcap.keypoints import wholebody135 as wb
from streamcap.results import FitStatus

D = torch.float64
LIMB_KEYPOINTS = [wb.index(n) for n in ("right_shoulder", "right_elbow", "right_wrist", "left_shoulder", "left_elbow",
                                         "left_wrist", "right_hip", "right_knee", "right_ankle", "left_hip", "left_knee",
                                         "left_ankle")]
UPRIGHT = np.array([np.pi / 2, 0.0, 0.0])  # the y-up model standing in a z-up world


@pytest.fixture(scope="module")
def model():
    return load_model("default", num_betas=10, num_expression=10, dtype=D)


def _pose(seated=False, kneel=False, overhead=False, lying=False, seed=0):
    """(55, 3) a pose with bent limbs (spine straight: the closed form gives the trunk to the pelvis)."""
    rng = np.random.default_rng(seed)
    pose = np.zeros((55, 3))
    pose[0] = UPRIGHT if not lying else np.array([0.0, 0.0, 0.0])  # lying: the model's y axis along the floor
    pose[0] += rng.normal(0, 0.2, 3)
    for hip, knee in ((1, 4), (2, 5)):
        pose[hip] = [-1.6 if seated else -0.3 * rng.random(), 0.0, 0.1 * rng.normal()]
        pose[knee] = [2.4 if kneel else (1.6 if seated else 0.8 * rng.random()), 0.0, 0.0]
    pose[16] = [0.0, -0.6 * rng.random(), 1.5 if overhead else 0.4 * rng.normal()]
    pose[17] = [0.0, 0.6 * rng.random(), -1.5 if overhead else 0.4 * rng.normal()]
    pose[18] = [0.0, -1.8 * rng.random(), 0.0]  # left elbow flexes about -y, the right one about +y
    pose[19] = [0.0, 1.8 * rng.random(), 0.0]
    return pose


def _keypoints(model, pose, transl=(0.3, -0.2, 1.0), betas=None):
    betas = torch.zeros(1, 10, dtype=D) if betas is None else betas
    out = model.forward(betas=betas, global_orient=torch.tensor(pose[None, 0]), body_pose=torch.tensor(pose[None, 1:22].reshape(1, -1)),
                        transl=torch.tensor(np.array([transl]), dtype=D), keypoints_only=True)
    return out.keypoints[0].numpy(), out.joints[0].numpy()


@pytest.mark.parametrize("kind", ["random", "seated", "kneel", "overhead", "lying"])
def test_pose_from_skeleton_recovers_the_limbs(model, kind):
    rest = model.forward(betas=torch.zeros(1, 10, dtype=D), keypoints_only=True)
    rest_k, rest_j = rest.keypoints[0].numpy(), rest.joints[0].numpy()
    pose = _pose(seated=kind == "seated", kneel=kind == "kneel", overhead=kind == "overhead", lying=kind == "lying", seed=3)
    kp, _ = _keypoints(model, pose)
    skeleton = np.concatenate([kp, np.ones((135, 1))], 1)
    skeleton[wb.FACE, 3] = 0.0  # triangulations rarely hold the face; nothing below needs it
    est, pelvis = pose_from_skeleton(rest_j, rest_k, skeleton)
    again, _ = _keypoints(model, est, transl=pelvis - rest_j[0])
    err = np.linalg.norm(again[LIMB_KEYPOINTS] - kp[LIMB_KEYPOINTS], axis=1)
    assert err.max() < 1e-3, f"{kind}: limb keypoints off by {np.round(err * 1000, 1)} mm"
    # a limb the skeleton lacks keeps the rest pose relative to its parent: no garbage
    partial = skeleton.copy()
    partial[[wb.index("left_elbow"), wb.index("left_wrist")], 3] = 0.0
    est, _ = pose_from_skeleton(rest_j, rest_k, partial)
    assert np.allclose(est[18], 0.0) and np.isfinite(est).all()
    # no hips: nothing to anchor the pelvis
    no_hips = skeleton.copy()
    no_hips[[wb.index("left_hip"), wb.index("right_hip")], 3] = 0.0
    assert pose_from_skeleton(rest_j, rest_k, no_hips) is None


def test_neck_and_mid_hip_are_openpose_midpoints(model):
    for betas in (torch.zeros(1, 10, dtype=D), torch.linspace(-2, 2, 10, dtype=D)[None]):
        kp, _ = _keypoints(model, _pose(seed=1), betas=betas)
        np.testing.assert_allclose(kp[wb.index("neck")], (kp[wb.index("left_shoulder")] + kp[wb.index("right_shoulder")]) / 2, atol=1e-9)
        np.testing.assert_allclose(kp[wb.index("mid_hip")], (kp[wb.index("left_hip")] + kp[wb.index("right_hip")]) / 2, atol=1e-9)


def _observe(rig, kp, seen=slice(0, 25)):
    """Project keypoints into every view; only `seen` keypoints detected (confidence 0.9)."""
    uv = rig.project(kp)
    obs = np.zeros((len(rig), 135, 3))
    obs[:, seen, :2] = uv[:, seen]
    obs[:, seen, 2] = 0.9
    return obs


def _tri(rig, obs):
    t = triangulate(rig, obs, min_views=2, outlier_px=25.0, min_confidence=0.1)
    return np.concatenate([t.points, t.confidence[:, None]], 1), t.inliers.sum(0)


def test_a_seated_person_is_fitted_from_its_skeleton(model):
    rig = ring_rig(6)
    pose = _pose(seated=True, seed=5)
    kp, joints = _keypoints(model, pose, transl=(0.0, 0.0, 0.6))
    obs = _observe(rig, kp)
    tri, views = _tri(rig, obs)
    fitter = MultiPersonFitter(load_model("default", num_betas=10, num_expression=10), rig, FitterConfig())
    r = fitter.fit_frame([PersonObservation(0, obs, tri, None, views)], 0)[0]
    assert r.status == FitStatus.FITTED
    err = np.linalg.norm(r.keypoints3d[LIMB_KEYPOINTS, :3] - kp[LIMB_KEYPOINTS], axis=1)
    assert err.max() < 0.03, f"seated limbs off by {np.round(err * 1000)} mm"


def test_every_keypoint_says_what_it_rests_on(model):
    rig = ring_rig(4)
    kp, _ = _keypoints(model, _pose(seed=2))
    obs = _observe(rig, kp)
    face = np.arange(wb.FACE.start, wb.FACE.stop)
    obs[0, face, :2] = rig.project(kp)[0, face]
    obs[0, face, 2] = 0.7  # the face in one view only
    obs[1, wb.index("nose"), 2] = 0.5  # the nose in two views with different confidences
    obs[2:, wb.index("nose"), 2] = 0.0
    obs[0, wb.index("nose"), 2] = 0.9
    tri, views = _tri(rig, obs)
    fitter = MultiPersonFitter(load_model("default", num_betas=10, num_expression=10), rig, FitterConfig())
    r = fitter.fit_frame([PersonObservation(0, obs, tri, None, views)], 0)[0]
    e, conf = r.keypoint_evidence, r.keypoints3d[:, 3]
    body = np.arange(25)
    assert (e[body] == ev.MEASURED).all() and np.allclose(conf[1:25], 0.9)
    assert conf[wb.index("nose")] == pytest.approx(0.7)  # the mean of its two views
    hands = np.r_[wb.LEFT_HAND, wb.RIGHT_HAND]
    assert (e[hands] == ev.MODEL).all() and (conf[hands] == 0).all() and np.isfinite(r.keypoints3d[hands, :3]).all()
    assert (e[face] == ev.MODEL).all() and (conf[face] == 0).all()
    # the next frame misses the left arm: the track carries it (PREDICTED, half its confidence)
    obs2 = obs.copy()
    arm = [wb.index("left_elbow"), wb.index("left_wrist")]
    obs2[:, arm, 2] = 0.0
    tri2, views2 = _tri(rig, obs2)
    r2 = fitter.fit_frame([PersonObservation(0, obs2, tri2, None, views2)], int(1e9 / 30))[0]
    assert (r2.keypoint_evidence[arm] == ev.PREDICTED).all() and np.allclose(r2.keypoints3d[arm, 3], 0.45)
    assert (r2.keypoint_evidence[hands] == ev.MODEL).all()


def test_a_fit_that_contradicts_a_three_view_joint_is_flagged(model):
    rig = ring_rig(6)
    kp, _ = _keypoints(model, _pose(seed=4))
    obs = _observe(rig, kp)
    tri, views = _tri(rig, obs)
    wrist = wb.index("right_wrist")
    bad = tri.copy()
    bad[wrist, :3] += [0.0, 0.4, 0.0]  # a triangulation the 2D detections do not support
    fitter = MultiPersonFitter(load_model("default", num_betas=10, num_expression=10), rig, FitterConfig())
    r = fitter.fit_frame([PersonObservation(0, obs, bad, None, views)], 0)[0]
    assert r.status == FitStatus.INCONSISTENT and r.quality["disagreement_m"] > 0.3
    # the same triangulation from two views only does not qualify: fitted
    two = views.copy()
    two[wrist] = 2
    fitter.reset()
    r = fitter.fit_frame([PersonObservation(0, obs, bad, None, two)], 0)[0]
    assert r.status == FitStatus.FITTED
    fitter.reset()
    r = fitter.fit_frame([PersonObservation(0, obs, tri, None, views)], 0)[0]
    assert r.status == FitStatus.FITTED and r.quality["disagreement_m"] < 0.02


def test_a_warm_start_far_from_the_skeleton_restarts(model):
    """Frames that are not a video (another person under the same id): the fit follows the data."""
    rig = ring_rig(6)
    fitter = MultiPersonFitter(load_model("default", num_betas=10, num_expression=10), rig, FitterConfig())
    results = []
    for f, (kind, transl) in enumerate((("random", (0.0, 0.0, 1.0)), ("seated", (0.3, 0.2, 0.6)))):
        kp, _ = _keypoints(model, _pose(seated=kind == "seated", seed=10 + f), transl=transl)
        obs = _observe(rig, kp)
        tri, views = _tri(rig, obs)
        r = fitter.fit_frame([PersonObservation(7, obs, tri, None, views)], int(f * 1e9 / 30))[0]
        results.append((r, kp))
    r, kp = results[1]
    assert r.status == FitStatus.FITTED
    err = np.linalg.norm(r.keypoints3d[LIMB_KEYPOINTS, :3] - kp[LIMB_KEYPOINTS], axis=1)
    assert err.max() < 0.03, f"after the jump: {np.round(err * 1000)} mm"


def test_independent_frames_keep_nothing(model):
    rig = ring_rig(4)
    fitter = MultiPersonFitter(load_model("default", num_betas=10, num_expression=10), rig, FitterConfig(independent_frames=True))
    kp, _ = _keypoints(model, _pose(seed=6))
    obs = _observe(rig, kp)
    tri, views = _tri(rig, obs)
    first = fitter.fit_frame([PersonObservation(0, obs, tri, None, views)], 0)[0]
    second = fitter.fit_frame([PersonObservation(0, obs, tri, None, views)], int(1e9 / 30))[0]
    # the same frame twice is fitted the same way twice (no warm start, no smoothing towards the first)
    np.testing.assert_allclose(second.keypoints3d, first.keypoints3d, atol=1e-9)
    assert second.quality["iterations"] == first.quality["iterations"] > fitter.config.iterations  # a birth, not a warm step


@pytest.mark.parametrize("cameras", ["", "00_06,00_12,00_23"])
@pytest.mark.parametrize("mode", ["--independent-frames", "tracked"])
def test_fit_beats_its_triangulation_on_real_people(tmp_path, cameras, mode):
    """Panoptic pizza1 (real GT), all 100 snapshots, the CLI's pipeline: fitted body MPJPE over measured
    joints <= the triangulation's, each well under the issue's bounds."""
    root = shared_path("panoptic-pizza1-dev")
    bench = load_tool("bench_realdata")
    gt = bench.read_pizza_gt(root / "gt.jsonl")
    flags = ["--source", f"openpose:{root / 'openpose'}", "--calibration", str(root / "calibration" / "Calib.toml"),
             ] + ([mode] if mode != "tracked" else []) + (["--cameras", cameras] if cameras else [])
    scores = {}
    for fit in (False, True):
        out = tmp_path / f"{fit}.jsonl"
        bench.run_flags(flags + ([] if fit else ["--no-fit"]), out)
        pred = bench.read_jsonl(out)
        scores[fit] = bench.score_snapshot_frames(pred, gt)
    tri, fitted = scores[False]["mpjpe_measured_mm"], scores[True]["mpjpe_measured_mm"]
    assert fitted <= tri, (tri, fitted)
    if cameras:  # 3 views: the tracked mode misses the ~8 % of people one camera sees alone; snapshot mode places them
        recall = 0.95 if mode == "--independent-frames" else 0.88
        assert tri <= 35 and scores[True]["recall"] >= recall and scores[True]["precision"] >= 0.95
    else:
        assert tri <= 25 and scores[True]["recall"] >= 0.98 and scores[True]["precision"] >= 0.98


def test_landmark_offsets_learn_where_this_detector_puts_a_keypoint(model):
    """Detections whose shoulders and ears sit 3 cm from the model's (another definition, a jacket):
    the track learns the offsets, its published keypoints follow the detections, and the body
    underneath is not bent to reach them."""
    rig = ring_rig(6)
    moved = [wb.index(n) for n in ("right_shoulder", "left_shoulder", "right_ear", "left_ear")]
    offset_local = np.array([[0.0, 0.03, 0.0], [0.0, 0.03, 0.0], [0.0, 0.0, 0.03], [0.0, 0.0, 0.03]])  # up, and forward
    joint_of = {moved[0]: 17, moved[1]: 16, moved[2]: 15, moved[3]: 15}
    errors = {}
    for learn in (False, True):
        fitter = MultiPersonFitter(load_model("default", num_betas=10, num_expression=10), rig,
                                   FitterConfig(landmark_offsets=learn))
        for f in range(45):
            pose = _pose(seed=21)
            pose[16, 2] += 0.3 * np.sin(f / 7)  # arms and trunk move: the offsets turn with their joints
            pose[0, 2] += 0.2 * np.sin(f / 11)
            betas = torch.zeros(1, 10, dtype=D)
            out = model.forward(betas=betas, global_orient=torch.tensor(pose[None, 0]),
                                body_pose=torch.tensor(pose[None, 1:22].reshape(1, -1)), transl=torch.tensor([[0.0, 0.0, 1.0]], dtype=D),
                                keypoints_only=True)
            kp, rot = out.keypoints[0].numpy().copy(), out.joint_transforms[0, :, :3, :3].numpy()
            for k, d in zip(moved, offset_local):
                kp[k] += rot[joint_of[k]] @ d
            obs = _observe(rig, kp)
            tri, views = _tri(rig, obs)
            r = fitter.fit_frame([PersonObservation(0, obs, tri, None, views)], int(f * 1e9 / 30))[0]
        errors[learn] = (np.linalg.norm(r.keypoints3d[moved, :3] - kp[moved], axis=1).max(),
                         np.linalg.norm(r.joints3d[[1, 2, 4, 5, 18, 19]] - out.joints[0].numpy()[[1, 2, 4, 5, 18, 19]], axis=1).max())
    assert errors[False][0] > 0.012 and errors[True][0] < 0.006, errors
    assert errors[True][1] <= errors[False][1] + 0.002, errors  # hips, knees, elbows: no worse for it
