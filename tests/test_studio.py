"""The synthetic capture studio on a synthetic SMPL-X-layout body (tools/make_synthetic_smplx.py)."""

import dataclasses

import numpy as np
import pytest

from streamcap.body import load_model
from streamcap.cameras.calibration import load_calibration
from streamcap.io.jsonl import read_keypoints_jsonl
from streamcap.io.openpose import read_openpose_folder
from streamcap.keypoints import wholebody135 as wb
from streamcap.io.synthetic_dataset import write_dataset
from streamcap.studio import FALSE_POSITIVE_LABEL, PRESETS, DetectorModel, make_rig, render_scene
from streamcap.studio.detector import synthesize_detections, visibility
from streamcap.studio.kinematics import J
from streamcap.studio.people import simulate_people
from conftest import load_tool



def _tool():
    return load_tool("make_synthetic_smplx")


@pytest.fixture(scope="module")
def body(tmp_path_factory):
    path = _tool().write_synthetic_smplx(tmp_path_factory.mktemp("smplx"), "npz")
    return load_model(path)


def _render(body, preset="walk", **kw):
    args = dict(num_people=2, num_views=4, num_frames=40, fps=30.0, seed=0, model=body)
    args.update(kw)
    return render_scene(preset, **args)


def _frame_arrays(capture):
    return [(cam, [d.keypoints for d in f.views[cam]]) for f in capture.frames for cam in capture.rig.names]


# ----------------------------------------------------------------------------- rig


def test_make_rig_cameras_look_at_the_capture_area():
    rig = make_rig(6, radius=5.0, height=2.5, image_size=(800, 600), seed=4)
    assert len(rig) == 6 and len(set(rig.names)) == 6
    for cam in rig:
        assert np.isclose(np.linalg.norm(cam.center[:2]), 5.0, rtol=0.15)
        assert np.isclose(cam.center[2], 2.5, atol=0.3)
        uv = cam.project(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]]))
        assert np.all(np.abs(uv[0] - [400, 300]) < 80)  # the target is near the image centre
        assert uv[1, 1] < uv[0, 1]  # z is up: a higher point is higher in the image
        assert np.allclose(cam.R @ cam.R.T, np.eye(3)) and np.isclose(np.linalg.det(cam.R), 1.0)
    assert not any(c.has_distortion for c in rig)
    assert all(c.has_distortion for c in make_rig(3, distortion=0.1, seed=1))
    dome = make_rig(4, layout="dome", seed=0)
    assert dome[1].center[2] - dome[0].center[2] > 0.7


@pytest.mark.parametrize("kw", [dict(num_views=1), dict(num_views=17), dict(num_views=4, layout="cube")])
def test_make_rig_rejects_bad_arguments(kw):
    with pytest.raises(ValueError, match="make_rig"):
        make_rig(**kw)


# ----------------------------------------------------------------------------- determinism and API


def test_same_seed_same_capture_and_different_seed_differs(body):
    a, b = _render(body, "crossing", seed=5, num_frames=20), _render(body, "crossing", seed=5, num_frames=20)
    c = _render(body, "crossing", seed=6, num_frames=20)
    for (ca, da), (cb, db) in zip(_frame_arrays(a), _frame_arrays(b)):
        assert ca == cb and len(da) == len(db)
        assert all(np.array_equal(x, y) for x, y in zip(da, db))
    assert [t.labels for t in a.truth] == [t.labels for t in b.truth]
    assert np.array_equal(a.keypoints3d(), b.keypoints3d())
    assert not np.allclose(a.keypoints3d(), c.keypoints3d())
    assert not np.allclose(a.rig[0].R, c.rig[0].R)


def test_capture_structure(body):
    cap = _render(body, "handshake", num_frames=12, fps=25.0)
    assert len(cap.frames) == len(cap.truth) == 12
    assert [f.timestamp_ns for f in cap.frames] == [round(i * 1e9 / 25) for i in range(12)]
    for frame, truth in zip(cap.frames, cap.truth):
        assert list(frame.views) == cap.rig.names
        for cam in cap.rig.names:
            assert len(truth.labels[cam]) == len(frame.views[cam])
            assert [d.source_index for d in frame.views[cam]] == list(range(len(frame.views[cam])))
        for pid, pt in truth.people.items():
            assert pt.keypoints3d.shape == (135, 4) and pt.visibility.shape == (len(cap.rig), 135)
            assert pt.params["body_pose"].shape == (63,) and pt.params["right_hand_pose"].shape == (45,)
            assert pt.params["betas"].shape == (body.num_betas,)
            assert pt.params["expression"].shape == (body.num_expression,)
    # betas are per person: constant over time, different between people
    betas = cap.people.params
    assert np.array_equal(betas[0]["betas"][0], betas[0]["betas"][-1])
    assert not np.allclose(betas[0]["betas"][0], betas[1]["betas"][0])


def test_truth_keypoints_are_the_body_model_of_the_truth_params(body):
    import torch

    cap = _render(body, "hug", num_frames=6)
    pt = cap.truth[3].people[1]
    params = {k: torch.as_tensor(v[None]) for k, v in pt.params.items()}
    kp = body.forward(**params, keypoints_only=True).keypoints[0].double().numpy()
    assert np.allclose(kp, pt.keypoints3d[:, :3], atol=1e-4)


def test_bad_scene_arguments_are_named(body):
    with pytest.raises(ValueError, match="preset"):
        _render(body, "tango")
    with pytest.raises(ValueError, match="num_people"):
        _render(body, "walk", num_people=9)
    with pytest.raises(ValueError, match="detector"):
        _render(body, "walk", detector="perfect")


# ----------------------------------------------------------------------------- motion


@pytest.mark.parametrize("preset", PRESETS)
def test_motion_is_plausible_smooth_and_on_the_floor(body, preset):
    people = simulate_people(preset, 3, 150, 30.0, np.random.default_rng(1), body)
    joints = people.joints  # (P, F, 55, 3)
    kp = people.keypoints
    feet = kp[:, :, [wb.index(n) for n in ("left_heel", "right_heel", "left_big_toe", "right_big_toe")], 2]
    assert np.allclose(feet.min(axis=2), 0.0, atol=1e-4)  # someone always stands on the floor
    heights = kp[..., 2].max(axis=2)
    assert heights.min() > 1.3 and heights.max() < 2.1
    step = np.linalg.norm(np.diff(joints[:, :, :22], axis=1), axis=-1)
    assert step[:, :, 0].max() < 0.06  # the pelvis moves < 1.8 m/s
    assert step.max() < 0.2  # < 6 m/s for any body joint (a swinging foot reaches ~4 m/s): no jumps
    for side in ("left", "right"):
        for a, b, c, lo, hi in ((f"{side}_hip", f"{side}_knee", f"{side}_ankle", 0, 95),
                                (f"{side}_shoulder", f"{side}_elbow", f"{side}_wrist", 0, 150)):
            u = joints[:, :, J[b]] - joints[:, :, J[a]]
            v = joints[:, :, J[c]] - joints[:, :, J[b]]
            bend = np.degrees(np.arccos(np.clip(np.sum(u * v, -1) / np.linalg.norm(u, axis=-1)
                                                / np.linalg.norm(v, axis=-1), -1, 1)))
            assert lo <= bend.min() and bend.max() <= hi, (preset, b, bend.min(), bend.max())
    # knees bend forward: the knee is in front of the hip-ankle line
    fwd = np.cross(joints[:, :, J["left_hip"]] - joints[:, :, J["right_hip"]], [0, 0, 1])
    knee_off = joints[:, :, J["left_knee"]] - 0.5 * (joints[:, :, J["left_hip"]] + joints[:, :, J["left_ankle"]])
    assert np.sum(knee_off * fwd, -1).min() > -0.03
    # no gross interpenetration: pelvises of any two present people stay apart
    present = people.present
    for p in range(3):
        for q in range(p + 1, 3):
            both = present[p] & present[q]
            d = np.linalg.norm(joints[p, both, 0, :2] - joints[q, both, 0, :2], axis=-1)
            assert d.min() > 0.25, (preset, p, q, d.min())


def test_pair_preset_with_one_person_keeps_person_0_of_the_pair(body):
    pair = simulate_people("handshake", 2, 20, 30.0, np.random.default_rng(7), body)
    solo = simulate_people("handshake", 1, 20, 30.0, np.random.default_rng(7), body)
    assert solo.num_people == 1 and np.array_equal(solo.keypoints[0], pair.keypoints[0])
    cap = _render(body, "handshake", num_people=1, num_frames=3)
    assert all(set(lab) <= {0, FALSE_POSITIVE_LABEL} for t in cap.truth for lab in t.labels.values())


def test_hands_and_face_move(body):
    people = simulate_people("idle", 1, 90, 30.0, np.random.default_rng(2), body)
    params = people.params[0]
    for name, moves in (("left_hand_pose", 0.1), ("right_hand_pose", 0.1), ("jaw_pose", 0.05), ("expression", 0.1)):
        assert np.ptp(params[name], axis=0).max() > moves, name
    fingertip = people.keypoints[0, :, wb.index("right_hand_index4")] - people.keypoints[0, :, wb.index("right_wrist")]
    assert np.ptp(np.linalg.norm(fingertip, axis=-1)) > 0.01


def test_handshake_brings_the_right_hands_together(body):
    kp = simulate_people("handshake", 2, 150, 30.0, np.random.default_rng(3), body).keypoints
    rh = kp[:, :, wb.RIGHT_HAND]  # (2, F, 21, 3)
    gap = np.linalg.norm(rh[0][:, :, None] - rh[1][:, None], axis=-1).min(axis=(1, 2))
    assert gap.min() < 0.04
    assert gap[0] > 1.0  # they start apart
    f = int(np.argmin(gap))
    lh = kp[:, f, wb.LEFT_HAND]
    assert np.linalg.norm(lh[0][:, None] - lh[1][None], axis=-1).min() > 0.2  # only the right hands meet


def test_hug_puts_the_hands_on_the_partners_back(body):
    j = simulate_people("hug", 2, 150, 30.0, np.random.default_rng(4), body).joints[:, 90]  # mid-hug
    for me, other in ((0, 1), (1, 0)):
        left = j[other, J["left_hip"]] - j[other, J["right_hip"]]
        fwd = np.cross(left, [0, 0, 1])
        fwd /= np.linalg.norm(fwd)
        spine = j[other, J["spine2"]]
        for wrist in ("left_wrist", "right_wrist"):
            rel = j[me, J[wrist]] - spine
            assert rel @ fwd < -0.05  # behind the partner's back
            assert np.linalg.norm(rel[:2]) < 0.25
    chest = np.linalg.norm(j[0, J["spine3"], :2] - j[1, J["spine3"], :2])
    assert 0.18 < chest < 0.4  # close, but not inside each other


def test_reentry_person_leaves_every_view_and_comes_back(body):
    cap = _render(body, "reentry", num_frames=150, num_views=4)
    present = [0 in t.people for t in cap.truth]
    seen = [any(0 in labels for labels in t.labels.values()) for t in cap.truth]
    gone = [i for i, p in enumerate(present) if not p]
    assert gone and present[0] and present[-1]
    assert not any(seen[i] for i in gone)
    assert seen[0] and seen[-1]
    assert all(1 in t.people for t in cap.truth)


# ----------------------------------------------------------------------------- detections


def test_clean_detections_are_the_projections_of_visible_truth(body):
    cap = _render(body, "hug", num_frames=20, detector="clean", num_views=4)
    checked = 0
    for frame, truth in zip(cap.frames, cap.truth):
        for v, cam in enumerate(cap.rig):
            for det, pid in zip(frame.views[cam.name], truth.labels[cam.name]):
                assert pid != FALSE_POSITIVE_LABEL
                pt = truth.people[pid]
                seen = det.keypoints[:, 2] > 0
                assert np.array_equal(seen, pt.visibility[v])
                uv = cam.project(pt.keypoints3d[seen, :3])
                assert np.allclose(det.keypoints[seen, :2], uv, atol=1e-9)
                checked += seen.sum()
    assert checked > 1000


def test_realistic_noise_is_larger_for_hands_and_confidence_lower_when_occluded(body):
    clean = _render(body, "walk", num_frames=25, detector="clean", occlusion=False)
    noisy = _render(body, "walk", num_frames=25, detector=dataclasses.replace(
        DetectorModel(), outlier_rate=0.0, swap_rate=0.0, false_positive_rate=0.0, occluded_drop=0.0))
    err = {"body": [], "hand": []}
    conf = {"occluded": [], "visible": []}
    for fc, fn, tn in zip(clean.frames, noisy.frames, noisy.truth):
        for v, cam in enumerate(noisy.rig.names):
            ref = {p: d.keypoints for p, d in zip(clean.truth[fn.index].labels[cam], fc.views[cam])}
            for p, d in zip(tn.labels[cam], fn.views[cam]):
                if p not in ref:
                    continue
                ok = (d.keypoints[:, 2] > 0) & (ref[p][:, 2] > 0)
                e = np.linalg.norm(d.keypoints[:, :2] - ref[p][:, :2], axis=1)
                err["body"].append(e[:25][ok[:25]])
                err["hand"].append(e[25:67][ok[25:67]])
                vis = tn.people[p].visibility[v]
                conf["occluded"].append(d.keypoints[ok & ~vis, 2])
                conf["visible"].append(d.keypoints[ok & vis, 2])
    body_err, hand_err = np.median(np.concatenate(err["body"])), np.median(np.concatenate(err["hand"]))
    assert 0.3 < body_err < 8.0
    assert hand_err > body_err
    assert np.mean(np.concatenate(conf["occluded"])) < 0.7 * np.mean(np.concatenate(conf["visible"]))


def test_occlusion_hides_points_behind_another_person(body):
    cap = _render(body, "idle", num_frames=1, num_views=2, rig=make_rig(2, radius=4.0, seed=0), detector="clean")
    kp, joints = cap.people.keypoints.copy(), cap.people.joints.copy()
    cam_front, cam_back = cap.rig[0], cap.rig[1]  # opposite each other on the ring
    # stand person 1 on the line from camera 0 to person 0, 1.2 m in front of person 0
    p0 = joints[0, 0, 0]
    towards = cam_front.center - p0
    towards[2] = 0
    towards /= np.linalg.norm(towards)
    shift = p0 + 1.2 * towards - joints[1, 0, 0]
    shift[2] = 0
    kp[1] += shift
    joints[1] += shift
    geo = visibility(cap.rig, kp, joints, cap.people.present, cap.people.keypoint_valid)
    torso = [wb.index(n) for n in ("mid_hip", "right_hip", "left_hip", "right_knee", "left_knee")]
    assert geo.occluded_other[0, 0, 0, torso].all()  # camera 0: person 0 hidden behind person 1
    assert not geo.occluded_other[1, 0, 0, torso].any()  # camera 1 sees person 0 in front
    assert not geo.occluded_other[0, 1, 0, torso].any()  # the front person is not hidden
    views, _ = synthesize_detections(cap.rig, geo, DetectorModel.clean(), np.random.default_rng(0))
    hidden = visibility(cap.rig, kp, joints, cap.people.present, cap.people.keypoint_valid, occlusion=False)
    assert hidden.occluded_other.sum() == 0 and hidden.occluded_self.sum() == 0
    kept = sum(int((d.keypoints[torso, 2] > 0).sum()) for d in views[0][cam_front.name])
    assert kept <= 5  # only person 1's points remain in camera 0
    assert cam_back.name in views[0]


def test_occlusion_preset_passes_one_person_in_front_of_the_other(body):
    people = simulate_people("occlusion", 2, 150, 30.0, np.random.default_rng(0), body)
    geo = visibility(make_rig(8, seed=0), people.keypoints, people.joints, people.present, people.keypoint_valid)
    hidden = geo.occluded_other[:, 0, :, :25].mean(axis=-1)  # (V, F) share of A's body points B hides
    assert (hidden > 0.3).sum(axis=1).max() >= 15  # for a while, in some cameras
    assert (hidden.max(axis=1) == 0).sum() >= 3  # the cameras on A's other side never lose A


def test_self_occlusion_hides_the_face_from_behind(body):
    cap = _render(body, "idle", num_people=1, num_frames=1, num_views=8, detector="clean")
    vis = cap.truth[0].people[0].visibility[:, wb.FACE]
    facing = vis.mean(axis=1)
    assert facing.max() > 0.8 and facing.min() < 0.1


def test_detection_order_is_shuffled(body):
    cap = _render(body, "walk", num_frames=20, detector="clean")
    firsts = [t.labels[cam][0] for t in cap.truth for cam in cap.rig.names if t.labels[cam]]
    assert set(firsts) == {0, 1}
    unshuffled = _render(body, "walk", num_frames=10, detector=dataclasses.replace(DetectorModel.clean(), shuffle=False))
    assert all(t.labels[c] == sorted(t.labels[c]) for t in unshuffled.truth for c in unshuffled.rig.names)


def test_false_positives_exist_when_asked_and_are_labelled(body):
    model = dataclasses.replace(DetectorModel(), false_positive_rate=1.0)
    cap = _render(body, "walk", num_frames=30, detector=model)
    fps = [d for f, t in zip(cap.frames, cap.truth) for c in cap.rig.names
           for d, lab in zip(f.views[c], t.labels[c]) if lab == FALSE_POSITIVE_LABEL]
    assert 0.5 * 30 * 4 < len(fps) < 1.5 * 30 * 4
    assert all(3 <= (d.keypoints[:, 2] > 0).sum() <= 8 for d in fps)
    assert all(d.keypoints[25:, 2].max() == 0 for d in fps)  # partial bodies, no hands or face
    clean = _render(body, "walk", num_frames=10, detector="clean")
    assert all(lab != FALSE_POSITIVE_LABEL for t in clean.truth for c in clean.rig.names for lab in t.labels[c])


def test_boxes_descriptors_and_images(body):
    cap = _render(body, "crossing", num_frames=5, bboxes=True, descriptor_dim=16, images=True)
    f, t = cap.frames[2], cap.truth[2]
    same, other = [], []
    for cam in cap.rig:
        img = f.images[cam.name]
        assert img.shape == (cam.size[1], cam.size[0], 3) and img.dtype == np.uint8
        for d, p in zip(f.views[cam.name], t.labels[cam.name]):
            x0, y0, x1, y1 = d.bbox
            seen = d.keypoints[:25, 2] > 0.3
            x = d.keypoints[:25][seen, 0]
            inside = (x >= x0 - 5) & (x <= x1 + 5)
            assert inside.mean() > 0.9
            sim = cap.signatures @ d.descriptor / np.linalg.norm(cap.signatures, axis=1)
            same.append(sim[p])
            other.append(sim[1 - p])
        # the person's clothing colour is painted at its visible pelvis pixel (the pelvis joint; the
        # mid-hip keypoint is the hips' midpoint, where a hanging hand may be in front)
        for p, pt in t.people.items():
            v = cap.rig.index(cam.name)
            if pt.visibility[v, wb.index("mid_hip")]:
                x, y = cam.project(cap.people.joints[p, 2, 0]).astype(int)
                assert np.abs(img[y, x].astype(int) - cap.colors[p].astype(int)).sum(axis=1).min() < 30
    assert np.mean(same) > np.mean(other) + 0.5


def test_write_dataset_reads_back_through_the_real_readers(body, tmp_path):
    cap = _render(body, "handshake", num_frames=8, num_views=3)
    out = write_dataset(cap, tmp_path / "ds")
    rig = load_calibration(out / "calibration.toml")
    assert rig.names == cap.rig.names
    for a, b in zip(rig, cap.rig):
        assert np.allclose(a.K, b.K) and np.allclose(a.R, b.R) and np.allclose(a.t, b.t) and a.size == b.size
    frames = list(read_openpose_folder(out / "openpose", rig, fps=cap.fps))
    assert len(frames) == len(cap.frames)
    for got, want in zip(frames, cap.frames):
        assert got.index == want.index and got.timestamp_ns == want.timestamp_ns
        for cam in rig.names:
            assert len(got.views[cam]) == len(want.views[cam])
            for dg, dw in zip(got.views[cam], want.views[cam]):
                assert np.array_equal(dg.keypoints, dw.keypoints)
    gt = list(read_keypoints_jsonl(out / "gt" / "keypoints3d.jsonl"))
    assert [g.frame for g in gt] == [t.index for t in cap.truth]
    for g, t in zip(gt, cap.truth):
        assert set(g.people) == set(t.people)
        for pid, kp in g.people.items():
            assert np.allclose(kp[:, :3], t.people[pid].keypoints3d[:, :3], atol=1e-6)
    npz = np.load(out / "gt" / "truth.npz")
    assert npz["keypoints3d"].shape == (8, 2, 135, 4) and npz["body_pose"].shape == (2, 8, 63)
