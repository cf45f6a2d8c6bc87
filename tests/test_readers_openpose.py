"""OpenPose JSON folders: frame alignment, camera matching, rejection of bad files, writer, Pose2Sim demo."""

from __future__ import annotations

import json

import numpy as np
import pytest

from streamcap.frames import Detection2D
from streamcap.keypoints import wholebody135 as wb
from streamcap.io.openpose import (
    OpenPoseFormatError,
    frame_number,
    match_camera_folders,
    parse_openpose_json,
    read_openpose_folder,
    write_openpose_json,
)


def _person(rng, body_points=25, face=True, hands=True) -> dict:
    def pts(n):
        return np.column_stack([rng.uniform(0, 1000, (n, 2)), rng.uniform(0.1, 1, n)]).ravel().tolist()
    return {"person_id": [-1], "pose_keypoints_2d": pts(body_points),
            "face_keypoints_2d": pts(70) if face else [],
            "hand_left_keypoints_2d": pts(21) if hands else [], "hand_right_keypoints_2d": pts(21) if hands else []}


def test_frame_numbers_from_usual_file_names():
    assert frame_number("cam01.0042.json") == 42
    assert frame_number("000042_keypoints.json") == 42
    assert frame_number("video_000000000042_keypoints.json") == 42
    with pytest.raises(OpenPoseFormatError, match="frame number"):
        frame_number("keypoints.json")


def test_camera_folders_matched_by_name_conventions():
    cams = ["cam_01", "cam_02", "cam_10"]
    assert match_camera_folders(["cam10_json", "cam02_json", "cam01_json"], cams) == {
        "cam_01": "cam01_json", "cam_02": "cam02_json", "cam_10": "cam10_json"}
    assert match_camera_folders(["CAM-2", "Cam.1"], ["cam1", "cam_02"]) == {"cam1": "Cam.1", "cam_02": "CAM-2"}
    with pytest.warns(UserWarning, match="sorted order"):
        assert match_camera_folders(["b", "a"], ["0", "1"]) == {"0": "a", "1": "b"}
    with pytest.raises(ValueError, match=r"folders \['a', 'b'\] vs cameras \['0', '1', '2'\]"):
        match_camera_folders(["a", "b"], ["0", "1", "2"])


def test_parse_keeps_body_face_hands_and_drops_pupils(tmp_path, rng):
    person = _person(rng)
    path = tmp_path / "x_000001_keypoints.json"
    path.write_text(json.dumps({"version": 1.3, "people": [person, _person(rng, face=False, hands=False)]}))
    dets = parse_openpose_json(path, "body25")
    assert len(dets) == 2 and dets[0].source_index == 0
    kp = dets[0].keypoints
    np.testing.assert_allclose(kp[wb.BODY].ravel(), person["pose_keypoints_2d"])
    np.testing.assert_allclose(kp[wb.FACE].ravel(), person["face_keypoints_2d"][: 68 * 3])
    np.testing.assert_allclose(kp[wb.LEFT_HAND].ravel(), person["hand_left_keypoints_2d"])
    np.testing.assert_allclose(kp[wb.RIGHT_HAND].ravel(), person["hand_right_keypoints_2d"])
    assert np.all(dets[1].keypoints[25:, 2] == 0)


def _write_views(root, rng, frames, cams=("cam01_json", "cam02_json")):
    for cam in cams:
        (root / cam).mkdir(parents=True)
        for n in frames:
            (root / cam / f"{cam[:5]}.{n:04d}.json").write_text(json.dumps({"version": 1.3, "people": [_person(rng)]}))


def test_bad_files_reject_one_view_of_one_frame_and_are_counted(tmp_path, rng):
    _write_views(tmp_path, rng, range(6))
    cam1 = tmp_path / "cam01_json"
    (cam1 / "cam01.0001.json").write_text('{"people": [{"pose_keypoints_2d": [1, 2')
    short = _person(rng)
    short["pose_keypoints_2d"] = short["pose_keypoints_2d"][:-3]
    (cam1 / "cam01.0002.json").write_text(json.dumps({"people": [short]}))
    nan = _person(rng)
    nan["hand_left_keypoints_2d"][4] = float("nan")
    (cam1 / "cam01.0003.json").write_text(json.dumps({"people": [nan]}))  # Python writes a NaN literal
    neg = _person(rng)
    neg["pose_keypoints_2d"][2] = -0.5
    (tmp_path / "cam02_json" / "cam02.0003.json").write_text(json.dumps({"people": [neg]}))
    (tmp_path / "cam02_json" / "cam02.0005.json").unlink()
    (tmp_path / "cam02_json" / "cam02.0007.json").write_text(json.dumps({"people": [_person(rng)]}))

    seq = read_openpose_folder(tmp_path, ["cam_01", "cam_02"], layout="body25", fps=50)
    frames = list(seq)
    assert [f.index for f in frames] == [0, 1, 2, 3, 4, 5, 7]
    assert frames[6].timestamp_ns == 140_000_000
    assert seq.stats.missing == {"cam_01": 1, "cam_02": 1}
    assert seq.stats.rejected == {"cam_01": 3, "cam_02": 1}
    assert seq.stats.frames == 7 and seq.stats.views_read == 14 - 2 - 4
    by_index = {f.index: f for f in frames}
    expectations = {1: ("cam01.0001.json", "malformed JSON"), 2: ("pose_keypoints_2d", "expected 75 values"),
                    3: ("hand_left_keypoints_2d", "finite")}
    for n, (where, what) in expectations.items():
        assert by_index[n].views["cam_01"] == [] and len(by_index[n].views["cam_02"]) == (n != 3)
        assert any(where in r and what in r for r in by_index[n].rejected), by_index[n].rejected
    assert any("confidences >= 0" in r for r in by_index[3].rejected)
    assert any("no file for frame 5" in r for r in by_index[5].rejected)
    assert by_index[0].rejected == [] and by_index[0].num_detections == 2


def test_writer_round_trips_through_reader(tmp_path, rng):
    kp = np.column_stack([rng.uniform(0, 1000, (135, 2)), rng.uniform(0.1, 1, 135)])
    no_face = kp.copy()
    no_face[wb.FACE] = 0
    for layout in ("body25", "body25b"):
        path = tmp_path / f"{layout}_000003_keypoints.json"
        write_openpose_json(path, [Detection2D(kp), no_face], layout=layout)
        data = json.loads(path.read_text())
        assert len(data["people"][0]["face_keypoints_2d"]) == 210 and data["people"][1]["face_keypoints_2d"] == []
        back = parse_openpose_json(path, layout)
        has = [i for i in range(135) if not (layout == "body25b" and wb.NAMES[i] in ("mid_hip",))]
        np.testing.assert_allclose(back[0].keypoints[has], kp[has])
        np.testing.assert_allclose(back[1].keypoints[has], no_face[has])


def test_pose2sim_demo_triangulates_the_real_subject(pose2sim_dir):
    from streamcap.cameras.calibration import load_calibration
    from streamcap.cameras.geometry import epipolar_distance
    from streamcap.cameras.triangulation import reprojection_error, triangulate

    rig = load_calibration(pose2sim_dir / "calibration" / "Calib_qualisys.toml")
    assert rig.names == ["cam_01", "cam_02", "cam_03", "cam_04"]
    seq = read_openpose_folder(pose2sim_dir / "single_person_balancing" / "pose", rig, layout="body25b")
    assert seq.folders["cam_03"].name == "cam03_json"
    frames = list(seq)
    assert len(frames) == 100 and seq.stats.num_missing == 0 and seq.stats.num_rejected == 0
    assert frames[60].timestamp_ns == 1_000_000_000  # 60 Hz default
    errors, points = [], []
    for frame in frames:
        views = [frame.views[c] for c in rig.names]
        # The subject is the only person in some view; elsewhere pick the epipolar-consistent one.
        refs = [(i, v[0].keypoints[:25]) for i, v in enumerate(views) if len(v) == 1]
        assert refs, f"frame {frame.index}: no view with a single person"

        def epipolar_cost(i, det):
            costs = []
            for j, ref in refs:
                ok = (det.keypoints[:25, 2] > 0.3) & (ref[:, 2] > 0.3)
                if j != i and ok.sum() >= 3:
                    costs.append(np.median(epipolar_distance(rig.cameras[i], det.keypoints[:25][ok, :2],
                                                             rig.cameras[j], ref[ok, :2])))
            return np.mean(costs) if costs else np.inf

        kp = np.zeros((4, 25, 3))
        for i, v in enumerate(views):
            if v:
                kp[i] = min(v, key=lambda d: epipolar_cost(i, d)).keypoints[:25]
        tri = triangulate(rig, kp, min_confidence=0.3)
        e = reprojection_error(rig, tri.points, kp)
        errors.extend(e[tri.inliers & np.isfinite(e)])
        points.append(tri.points)
    assert len(errors) > 4000
    assert np.median(errors) < 15.0, np.median(errors)

    # Reprojection cannot see a wrong layout (every view would be wrong alike), so the named joints are
    # compared with Pose2Sim's own triangulation of the same files (.trc, Y-up: world = (Z, X, Y)).
    trc = (pose2sim_dir / "single_person_balancing" / "pose-3d" / "S00_P00_T01_BalancingTrial_0-100.trc")
    lines = trc.read_text().splitlines()
    markers = lines[3].split("\t")[2::3]
    rows = np.array([[float(v) for v in line.split("\t")[2:]] for line in lines[5:] if line.strip()])
    reference = rows.reshape(len(rows), -1, 3)[:, :, [2, 0, 1]]
    ours = np.stack(points)
    trc_to_wb = {"Neck": "neck", "Nose": "nose"}
    for k, marker in enumerate(markers):
        if marker == "Head":
            continue
        side = {"L": "left_", "R": "right_"}[marker[0]] if marker not in trc_to_wb else ""
        name = trc_to_wb.get(marker) or side + {"Hip": "hip", "Knee": "knee", "Ankle": "ankle", "BigToe": "big_toe",
                                               "SmallToe": "small_toe", "Heel": "heel", "Shoulder": "shoulder",
                                               "Elbow": "elbow", "Wrist": "wrist"}[marker[1:]]
        d = np.linalg.norm(ours[:, wb.index(name)] - reference[:, k], axis=-1)
        assert np.nanmedian(d) < 0.05, (marker, np.nanmedian(d))
