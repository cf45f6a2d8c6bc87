"""streamcap calibrate: board calibration against synthetic renders with known truth, bad input,
refinement and floor from people, time offsets (estimated and applied in the OpenPose source)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from streamcap.calibrate import synthetic as S
from streamcap.calibrate.board import BoardDetector, BoardError, BoardSpec
from streamcap.calibrate.board_rig import calibrate_board_rig
from streamcap.calibrate.kernels import rotation_matrices
from streamcap.calibrate.people import body_observations, floor_from_feet, refine_from_people
from streamcap.calibrate.sync import estimate_offsets, estimate_offsets_refining
from streamcap.cameras import CalibrationError, check_capture_rig, load_calibration, save_calibration
from streamcap.cameras.camera import Camera, Rig
from streamcap.cameras.time_offsets import TimeOffset, load_time_offsets, save_time_offsets
from streamcap.cli import main
from streamcap.io.openpose import write_openpose_json
from streamcap.io.sources import openpose_source

SPEC = BoardSpec("charuco", (7, 5), 0.12, 0.09, "DICT_4X4_50")
BOARD_ARGS = ["--squares", "7x5", "--square", "0.12", "--marker", "0.09"]


@pytest.fixture(scope="module")
def take(tmp_path_factory):
    """4 cameras (640x480, each its own focal, principal point, distortion), 31 board poses rendered with blur, noise, occluders."""
    root = tmp_path_factory.mktemp("take")
    rig = S.ring_rig(4, radius=2.3)
    poses = S.board_poses(SPEC, rig, near_per_camera=5, shared=10, seed=1)
    folders = S.write_take(root, SPEC, rig, poses)
    return root, rig, poses, folders


@pytest.fixture(scope="module")
def take_views(take):
    root, rig, poses, folders = take
    det = BoardDetector(SPEC)
    views = {c: {} for c in rig.names}
    for c, folder in folders.items():
        for f in range(len(poses)):
            v = det.detect(cv2.imread(f"{folder}/{f:04d}.png", cv2.IMREAD_GRAYSCALE))
            if v is not None:
                views[c][f] = v
    return views


def test_board_cli_recovers_the_rig(take, take_views, tmp_path, capsys):
    root, rig, poses, folders = take
    out = tmp_path / "calib.toml"
    assert main(["calibrate", "board", *(f"{c}={p}" for c, p in folders.items()), *BOARD_ARGS, "--out", str(out)]) == 0
    est = load_calibration(out)
    assert est.names == rig.names
    # the rig itself (rigidly aligned onto the truth) and the world frame the floor board defines
    for align, position_mm, rotation_deg in ((True, 5.0, 0.2), (False, 10.0, 0.25)):
        for cam, e in S.rig_errors(est, rig, align=align).items():
            assert e["focal_pct"] < 0.5 and e["principal_px"] < 2.0, (cam, e)
            assert e["rotation_deg"] < rotation_deg and e["position_mm"] < position_mm, (align, cam, e)
    report = json.loads((tmp_path / "calib_report.json").read_text())
    assert report["floor_frame"] == 0 and set(report["cameras"]) == set(rig.names)
    # the bundle adjustment converged on a sparse Jacobian (a residual sees one camera and one board pose)
    solver = report["solver"]
    assert "termination condition is satisfied" in solver["status"], solver
    assert solver["jacobian_nonzeros"] <= 21 * solver["residuals"] < solver["residuals"] * solver["parameters"] / 5, solver
    assert all(0 < r["rms_px"] < 0.5 and r["views_used"] >= 4 for r in report["cameras"].values())
    # the bundle adjustment's RMS is within 1.2x of the detections' own error against the truth
    detection = np.concatenate([v.corners - S.true_corners(SPEC, rig[c], poses[f])[v.ids]
                                for c, vs in take_views.items() for f, v in vs.items()])
    assert report["rms_px"] <= 1.2 * np.sqrt((detection**2).sum(1).mean())
    png = cv2.imread(str(tmp_path / "calib_report.png"))
    assert png is not None and png.shape[1] >= 1000 and (png < 128).any()
    assert "RMS" in capsys.readouterr().out


def test_camera_that_never_sees_the_board_is_named_and_nothing_is_written(take, tmp_path, capsys):
    _, rig, _, folders = take
    blank = tmp_path / "cam05"
    blank.mkdir()
    for i in range(6):
        cv2.imwrite(str(blank / f"{i:04d}.png"), np.full((480, 640), 120, np.uint8))
    out = tmp_path / "calib.toml"
    rc = main(["calibrate", "board", *(f"{c}={p}" for c, p in folders.items()), f"cam05={blank}", *BOARD_ARGS, "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and "'cam05'" in err and "never detected in 6 frames" in err and "no ArUco marker" in err, err
    assert not out.exists() and not (tmp_path / "calib_report.png").exists()


def test_wrong_dictionary_and_mirrored_board_are_diagnosed(take):
    _, rig, poses, folders = take
    images = [cv2.imread(f"{folders['cam01']}/{f:04d}.png", cv2.IMREAD_GRAYSCALE) for f in range(1, 4)]
    wrong = BoardDetector(BoardSpec("charuco", (7, 5), 0.12, 0.09, "DICT_5X5_100"))
    assert all(wrong.detect(im) is None for im in images)
    assert "DICT_4X4_50 markers are seen" in wrong.diagnose(images)
    right = BoardDetector(SPEC)
    mirrored = [cv2.flip(im, 1) for im in images]
    assert all(right.detect(im) is None for im in mirrored)
    assert "mirrored" in right.diagnose(mirrored)


def test_board_seen_by_one_camera_only_and_too_few_views(take, take_views):
    _, rig, _, _ = take
    sizes = {c.name: c.size for c in rig}
    seen4 = set(take_views["cam04"])
    alone = {c: (v if c == "cam04" else {f: x for f, x in v.items() if f not in seen4}) for c, v in take_views.items()}
    with pytest.raises(CalibrationError, match=r"camera 'cam04': never sees the board at the same time as another camera"):
        calibrate_board_rig(SPEC, alone, sizes)
    few = {**take_views, "cam02": dict(list(take_views["cam02"].items())[:2])}
    with pytest.raises(CalibrationError, match=r"camera 'cam02': only 2 usable board views"):
        calibrate_board_rig(SPEC, few, sizes)
    with pytest.raises(CalibrationError, match="at least 2"):
        calibrate_board_rig(SPEC, {"cam01": take_views["cam01"]}, sizes)


def test_board_spec_that_does_not_fit_the_views(take, take_views):
    _, rig, _, _ = take
    wrong_marker = BoardSpec("charuco", (7, 5), 0.12, 0.05, "DICT_4X4_50")  # markers are 0.09 on the print
    views = {c: {} for c in rig.names}
    det = BoardDetector(wrong_marker)
    _, _, _, folders = take
    for c in rig.names:
        for f in range(1, 16):
            v = det.detect(cv2.imread(f"{folders[c]}/{f:04d}.png", cv2.IMREAD_GRAYSCALE))
            if v is not None:
                views[c][f] = v
    with pytest.raises(CalibrationError, match=r"camera 'cam0\d'"):
        calibrate_board_rig(wrong_marker, views, {c.name: c.size for c in rig})
    with pytest.raises(BoardError, match="180 degrees"):
        BoardSpec("checkerboard", (8, 6), 0.05)
    with pytest.raises(BoardError, match="millimetres"):
        BoardSpec("charuco", (7, 5), 40.0, 30.0)


def test_checkerboard_corner_order_is_the_same_from_every_side():
    """A checkerboard turned in the image (by quarter turns) gives the same corner ids at the same board points."""
    spec = BoardSpec("checkerboard", (9, 6), 0.05)
    cam = S.ring_rig(1)[0]
    det = BoardDetector(spec)
    centre = spec.outline().mean(0)
    ids_at = []
    for roll in (0.0, np.pi / 2, np.pi, 1.5 * np.pi, 0.3):
        R = S._facing(cam.center - np.array([0, 0, 0.7]), roll)
        pose = (R, np.array([0, 0, 0.7]) - R @ centre)
        image = S.render_view(spec, cam, pose, spec.image(48), S.camera_map(cam), np.random.default_rng(0), noise=1.0)
        v = det.detect(image)
        truth = S.true_corners(spec, cam, pose)
        ids_at.append(np.linalg.norm(v.corners - truth[v.ids], axis=1).max())
    assert max(ids_at) < 1.0, ids_at


def _perturbed(rig: Rig, seed: int) -> Rig:
    rng = np.random.default_rng(seed)
    return Rig(tuple(c if i == 0 else Camera(c.name, c.K, c.dist, rotation_matrices(rng.normal(0, 0.012, 3)) @ c.R,
                                             c.t + rng.normal(0, 0.03, 3), c.size) for i, c in enumerate(rig)))


def test_refinement_from_people_recovers_extrinsics_and_keeps_the_scale():
    rig = S.ring_rig(4, radius=2.3)
    frames = S.body_frames(rig, S.walking_body(80, 30.0, seed=2), 30.0, seed=3)
    start = _perturbed(rig, 5)
    result = refine_from_people(start, body_observations(start, frames))
    assert result.after_px["median"] < 0.5 * result.before_px["median"]
    assert result.after_px["median"] < 2.5  # 1.5 px noise per coordinate
    before = S.rig_errors(start, rig, align=True)
    after = S.rig_errors(result.rig, rig, align=True)
    for cam in rig.names[1:]:
        assert after[cam]["rotation_deg"] < 0.1 < before[cam]["rotation_deg"], (cam, before[cam], after[cam])

    def spread(r):
        c = np.stack([x.center for x in r])
        return np.sqrt(((c - c.mean(0)) ** 2).sum(1).mean())

    assert spread(result.rig) == pytest.approx(spread(start), rel=1e-9)


def test_floor_from_feet_puts_the_floor_at_z0_with_z_up():
    rig = S.ring_rig(4, radius=2.3)
    frames = S.body_frames(rig, S.walking_body(150, 30.0, seed=2), 30.0, seed=3)
    tilt = rotation_matrices(np.array([0.1, -0.05, 0.3]))
    shift = np.array([0.3, -0.2, 0.15])
    moved = Rig(tuple(Camera(c.name, c.K, c.dist, c.R @ tilt.T, c.t - c.R @ tilt.T @ shift, c.size) for c in rig))
    floored, info = floor_from_feet(moved, body_observations(moved, frames))
    for e, t in zip(floored, rig):
        assert abs(e.center[2] - t.center[2]) < 0.05  # measured: 0.7 deg tilt, 3.3 cm at the cameras 2.3 m out
        up_e, up_t = e.R[:, 2], t.R[:, 2]  # world Z in camera coordinates
        assert np.degrees(np.arccos(np.clip(up_e @ up_t, -1, 1))) < 1.0
    assert info["tilt_deg"] > 5
    standing = body_observations(moved, frames[:30])  # one second: a few steps along a line, no floor plane
    with pytest.raises(CalibrationError, match="does not fix a floor plane"):
        floor_from_feet(moved, standing)


def test_time_offsets_sub_frame_and_file_round_trip(tmp_path):
    rig = S.ring_rig(4, radius=2.3)
    truth = {"cam01": 0.0, "cam02": 2.4, "cam03": -5.7, "cam04": 11.3}
    frames = S.body_frames(rig, S.walking_body(300, 30.0, seed=4), 30.0, truth, seed=5)
    fine = estimate_offsets(frames, rig.names, rig=rig)
    coarse = estimate_offsets(frames, rig.names)
    for c, o in truth.items():
        assert abs(fine[c].offset_frames - o) < 0.15, (c, fine[c])
        assert abs(coarse[c].offset_frames - o) < 1.5, (c, coarse[c])
        assert fine[c].confidence > 0.5
    path = tmp_path / "offsets.toml"
    save_time_offsets(path, fine, "cam01", 30.0)
    loaded, fps = load_time_offsets(path)
    assert fps == 30.0 and loaded == {c: o.offset_frames for c, o in fine.items()}


def test_time_offsets_with_a_rough_calibration_refined_on_the_way():
    """A calibration 1-2 deg and 3 cm off: offsets from its epipolar geometry are off by up to a
    frame; refining its extrinsics from the roughly aligned people brings them to a tenth."""
    rig = S.ring_rig(4, radius=2.3)
    truth = {"cam01": 0.0, "cam02": 2.4, "cam03": -5.7, "cam04": 4.3}
    frames = S.body_frames(rig, S.walking_body(100, 30.0, seed=4), 30.0, truth, seed=5)
    rough = _perturbed(rig, 5)
    plain = estimate_offsets(frames, rig.names, rig=rough, max_lag=10)
    refined, refined_rig = estimate_offsets_refining(frames, rig.names, None, 10, rough)
    plain_error = max(abs(plain[c].offset_frames - o) for c, o in truth.items())
    refined_error = max(abs(refined[c].offset_frames - o) for c, o in truth.items())
    assert refined_error < 0.2 < plain_error, (plain, refined)
    assert all(refined[c].confidence > 0.5 for c in truth)
    before, after = S.rig_errors(rough, rig, align=True), S.rig_errors(refined_rig, rig, align=True)
    assert max(e["rotation_deg"] for e in after.values()) < max(e["rotation_deg"] for e in before.values())


def test_time_offsets_are_applied_by_the_openpose_source(tmp_path):
    rig = S.ring_rig(2)
    save_calibration(rig, tmp_path / "calib.toml", "pose2sim")
    for cam in rig.names:
        (tmp_path / "pose" / cam).mkdir(parents=True)
        for n in range(10):
            kp = np.zeros((135, 3))
            kp[:25] = [100.0 + n, 50.0, 0.9]  # x tells the file's own frame number
            write_openpose_json(tmp_path / "pose" / cam / f"{cam}_{n:012d}_keypoints.json", [kp])
    save_time_offsets(tmp_path / "offsets.toml", {"cam01": TimeOffset(0.0, 1.0), "cam02": TimeOffset(1.8, 0.9)}, "cam01", 30.0)
    src = openpose_source(tmp_path / "pose", tmp_path / "calib.toml", fps=60.0, time_offsets=tmp_path / "offsets.toml")
    frames = {f.index: f for f in src._frames}  # at 60 fps the 1.8-frame (30 fps) offset is 3.6 -> 4 frames
    assert frames[0].views["cam02"][0].keypoints[0, 0] == 104.0 and frames[0].views["cam01"][0].keypoints[0, 0] == 100.0
    assert frames[-4].views["cam01"] == [] and frames[-4].views["cam02"][0].keypoints[0, 0] == 100.0
    bad = tmp_path / "bad.toml"
    bad.write_text('[metadata]\nfps = 30.0\n[cameras.cam02]\noffset_frames = "x"\n')
    with pytest.raises(CalibrationError, match=r"camera 'cam02', field 'offset_frames'"):
        openpose_source(tmp_path / "pose", tmp_path / "calib.toml", time_offsets=bad)


def test_capture_rig_checks_and_absurd_focal_lengths(tmp_path):
    rig = S.ring_rig(3)
    with pytest.raises(CalibrationError, match="1 camera"):
        check_capture_rig(Rig(rig.cameras[:1]), "openpose:x")
    same = Rig((rig[0], Camera("copy", rig[0].K, rig[0].dist, rig[0].R, rig[0].t, rig[0].size), rig[2]))
    with pytest.raises(CalibrationError, match="'cam01' and 'copy' have the same pose"):
        check_capture_rig(same, "openpose:x")
    check_capture_rig(rig, "openpose:x")
    for f in (1e-300, 1e300):
        cam = Camera("cam_a", np.diag([f, f, 1.0]) + [[0, 0, 320], [0, 0, 240], [0, 0, 0]], np.zeros(5), np.eye(3), np.zeros(3), (640, 480))
        save_calibration(Rig((cam, rig[1])), tmp_path / "c.toml", "pose2sim")
        with pytest.raises(CalibrationError, match=r"camera 'cam_a', field 'matrix': focal lengths must be positive pixels"):
            load_calibration(tmp_path / "c.toml")
