"""Calibration readers and writers: real files, round trips, detection and malformed-file errors."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from streamcap.cameras import Camera, Rig
from streamcap.cameras.calibration import (
    FORMATS,
    CalibrationError,
    check_camera_names,
    detect_format,
    load_calibration,
    save_calibration,
)
from tests.conftest import shared_path

SUFFIX = {"easymocap": "", "pose2sim": ".toml", "fourdassoc": ".json", "panoptic": ".json", "voxelpose": ".json"}


def out_path(tmp_path: Path, fmt: str) -> Path:
    return tmp_path / f"calib_{fmt}{SUFFIX[fmt]}"


def synthetic_rig(rng: np.random.Generator, distortion: bool = True, names=("00_01", "00_02", "cam-3")) -> Rig:
    cams = []
    for name in names:
        R = cv2.Rodrigues(rng.normal(size=3))[0]
        K = np.array([[rng.uniform(800, 1500), 0, rng.uniform(300, 700)], [0, rng.uniform(800, 1500), rng.uniform(200, 500)], [0, 0, 1]])
        dist = np.r_[rng.normal(scale=0.1, size=2), rng.normal(scale=1e-3, size=2), rng.normal(scale=0.01)] if distortion else np.zeros(5)
        cams.append(Camera(name, K, dist, R, rng.normal(size=3) * 2, (1280, 720)))
    return Rig(tuple(cams))


def assert_same_rig(a: Rig, b: Rig, atol: float = 1e-9, size: bool = True) -> None:
    assert a.names == b.names
    for ca, cb in zip(a, b):
        for field in ("K", "dist", "R", "t"):
            np.testing.assert_allclose(getattr(cb, field), getattr(ca, field), atol=atol, rtol=0, err_msg=f"{ca.name}.{field}")
        if size:
            assert ca.size == cb.size


@pytest.mark.parametrize("fmt", FORMATS)
def test_synthetic_round_trip(tmp_path, rng, fmt):
    rig = synthetic_rig(rng, distortion=fmt != "fourdassoc")
    path = out_path(tmp_path, fmt)
    save_calibration(rig, path, fmt)
    assert detect_format(path) == fmt
    back = load_calibration(path)
    assert_same_rig(rig, back, size=fmt != "voxelpose")
    X = rng.normal(size=(50, 3))
    np.testing.assert_allclose(back.project(X), rig.project(X), atol=1e-6, equal_nan=True)


@pytest.mark.parametrize(
    "parts",
    [
        ("shelf-4dassoc", "calibration.json"),
        ("shelf-campus-voxelpose-mmpose", "shelf", "calibration_shelf.json"),
        ("shelf-campus-voxelpose-mmpose", "campus", "calibration_campus.json"),
        ("pose2sim-demo", "calibration", "Calib_qualisys.toml"),
    ],
)
def test_real_file_round_trips_in_its_format(tmp_path, parts):
    src = shared_path(*parts)
    fmt = detect_format(src)
    rig = load_calibration(src)
    path = out_path(tmp_path, fmt)
    save_calibration(rig, path, fmt)
    assert_same_rig(rig, load_calibration(path, fmt))


def test_lossy_writes_refused_unless_allowed(tmp_path, rng):
    rig = synthetic_rig(rng, distortion=True)
    with pytest.raises(CalibrationError, match="00_01.*distortion"):
        save_calibration(rig, tmp_path / "c.json", "fourdassoc")
    with pytest.warns(UserWarning, match="dropped"):
        save_calibration(rig, tmp_path / "c.json", "fourdassoc", allow_lossy=True)
    assert not any(c.has_distortion for c in load_calibration(tmp_path / "c.json"))


def test_shelf_4dassoc_and_voxelpose_describe_the_same_cameras():
    a = load_calibration(shared_path("shelf-4dassoc", "calibration.json"))
    b = load_calibration(shared_path("shelf-campus-voxelpose-mmpose", "shelf", "calibration_shelf.json"))
    assert detect_format(shared_path("shelf-4dassoc", "calibration.json")) == "fourdassoc"
    assert a.names == b.names == ["0", "1", "2", "3", "4"]
    for ca, cb in zip(a, b):
        assert ca.size == (1032, 776)
        # the two files print 6 to 8 significant digits
        np.testing.assert_allclose(cb.K, ca.K, rtol=1e-7, atol=1e-12)
        np.testing.assert_allclose(cb.R, ca.R, atol=1e-6)
        np.testing.assert_allclose(cb.t, ca.t, atol=1e-5)
        assert not ca.has_distortion and not cb.has_distortion
    X = np.array([[0.0, 0.0, 1.0], [1.0, -1.0, 0.5]])
    np.testing.assert_allclose(b.project(X), a.project(X), atol=0.05)


def test_pose2sim_toml_parses_and_matches_cv2(pose2sim_dir):
    path = pose2sim_dir / "calibration" / "Calib_qualisys.toml"
    rig = load_calibration(path)
    assert rig.names == ["cam_01", "cam_02", "cam_03", "cam_04"]
    import tomllib

    raw = tomllib.loads(path.read_text())
    X = np.random.default_rng(0).uniform([-1, -1, 0], [1, 1, 2], size=(20, 3))
    for cam in rig:
        c = raw[cam.name]
        assert cam.size == tuple(int(v) for v in c["size"])
        ref, _ = cv2.projectPoints(X, np.array(c["rotation"]), np.array(c["translation"]), np.array(c["matrix"]), np.array(c["distortions"]))
        np.testing.assert_allclose(cam.project(X), ref[:, 0], atol=1e-7)


def test_panoptic_centimetres_and_fields(tmp_path):
    R = cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0]
    data = {"calibDataSource": "test", "cameras": [{
        "name": "00_03", "type": "hd", "resolution": [1920, 1080], "panel": 0, "node": 3,
        "K": [[1500.0, 0.0, 960.0], [0.0, 1500.0, 540.0], [0.0, 0.0, 1.0]],
        "distCoef": [-0.2, 0.1, 0.001, -0.001, 0.02], "R": R.tolist(), "t": [[12.0], [-30.0], [250.0]],
    }]}
    path = tmp_path / "calibration_seq.json"
    path.write_text(json.dumps(data))
    cam = load_calibration(path)["00_03"]
    np.testing.assert_allclose(cam.t, [0.12, -0.30, 2.50])
    np.testing.assert_allclose(cam.dist, data["cameras"][0]["distCoef"])
    assert cam.size == (1920, 1080)


def test_easymocap_reads_rodrigues_only_and_ints_as_names(tmp_path):
    rvec = np.array([0.3, 0.2, -0.1])
    (tmp_path / "intri.yml").write_text(
        "%YAML:1.0\n---\nnames:\n  - 1\nK_1: !!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n"
        "  data: [1000.0, 0.0, 320.0, 0.0, 1000.0, 240.0, 0.0, 0.0, 1.0]\n"
        "dist_1: !!opencv-matrix\n  rows: 1\n  cols: 5\n  dt: d\n  data: [0.1, 0.0, 0.0, 0.0, 0.0]\n"
    )
    (tmp_path / "extri.yml").write_text(
        "%YAML:1.0\n---\nnames:\n  - 1\nR_1: !!opencv-matrix\n  rows: 3\n  cols: 1\n  dt: d\n"
        f"  data: [{rvec[0]}, {rvec[1]}, {rvec[2]}]\n"
        "T_1: !!opencv-matrix\n  rows: 3\n  cols: 1\n  dt: d\n  data: [0.5, 0.25, 3.0]\n"
    )
    rig = load_calibration(tmp_path / "intri.yml")
    assert rig.names == ["1"]
    np.testing.assert_allclose(rig["1"].R, cv2.Rodrigues(rvec)[0])
    np.testing.assert_allclose(rig["1"].t, [0.5, 0.25, 3.0])
    assert rig["1"].size == (0, 0)


# ------------------------------------------------------------ malformed files

def write_fourdassoc(path: Path, mutate) -> Path:
    cam = {"K": [1000.0, 0, 500, 0, 1000, 400, 0, 0, 1], "RT": [1.0, 0, 0, 0.1, 0, 1, 0, 0.2, 0, 0, 1, 3.0], "imgSize": [1032, 776]}
    data = {"0": dict(cam), "cam_b": dict(cam)}
    mutate(data["cam_b"])
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize(
    "mutate, field, what",
    [
        (lambda c: c.pop("RT"), "RT", "missing"),
        (lambda c: c.update(K=[1000.0, 0, 500, 0, 1000, 400, 0, 0]), "K", "shape"),
        (lambda c: c.update(RT=[2.0, 0, 0, 0.1, 0, 1, 0, 0.2, 0, 0, 1, 3.0]), "RT", "not a rotation"),
        (lambda c: c.update(RT=[-1.0, 0, 0, 0.1, 0, 1, 0, 0.2, 0, 0, 1, 3.0]), "RT", "det"),
        (lambda c: c.update(K=[-1000.0, 0, 500, 0, 1000, 400, 0, 0, 1]), "K", "positive"),
        (lambda c: c.update(K=[1000.0, 0, 500, 0, 1000, 400, 0, 0, 2]), "K", "last row"),
        (lambda c: c.update(imgSize=[1032.5, 776]), "imgSize", "integer"),
        (lambda c: c.update(RT=[1.0, 0, 0, float("nan"), 0, 1, 0, 0.2, 0, 0, 1, 3.0]), "RT", "finite"),
        (lambda c: c.update(K="identity"), "K", "expected numbers"),
    ],
)
def test_fourdassoc_malformed_names_file_camera_field(tmp_path, mutate, field, what):
    path = write_fourdassoc(tmp_path / "calibration.json", mutate)
    with pytest.raises(CalibrationError) as e:
        load_calibration(path)
    msg = str(e.value)
    assert str(path) in msg and "'cam_b'" in msg and f"field {field!r}" in msg and what in msg, msg


def test_pose2sim_malformed(tmp_path, pose2sim_dir):
    text = (pose2sim_dir / "calibration" / "Calib_qualisys.toml").read_text()
    bad = tmp_path / "calib.toml"
    bad.write_text(text.replace("fisheye = false", "fisheye = true", 1))
    with pytest.raises(CalibrationError, match=r"calib\.toml, camera 'cam_01', field 'fisheye'"):
        load_calibration(bad)
    lines = text.splitlines()
    i = next(i for i, line in enumerate(lines) if line.startswith("matrix") and i > 10)  # cam_02's matrix
    bad.write_text("\n".join(lines[:i] + lines[i + 1:]))
    with pytest.raises(CalibrationError, match=r"camera 'cam_02', field 'matrix': missing"):
        load_calibration(bad)
    bad.write_text(text.replace("distortions = [ -0.000729765625,", "distortions = [ 1.0, 2.0, -0.000729765625,", 1))
    with pytest.raises(CalibrationError, match=r"camera 'cam_03', field 'distortions'"):
        load_calibration(bad)
    bad.write_text(text.replace("[cam_01]", "[cam_01", 1))
    with pytest.raises(CalibrationError, match="not valid TOML"):
        load_calibration(bad)


def test_voxelpose_and_panoptic_malformed(tmp_path, rng):
    rig = synthetic_rig(rng)
    save_calibration(rig, tmp_path / "v.json", "voxelpose")
    data = json.loads((tmp_path / "v.json").read_text())
    data["cam-3"]["R"] = [[1.0, 0.0], [0.0, 1.0]]
    (tmp_path / "v.json").write_text(json.dumps(data))
    with pytest.raises(CalibrationError, match=r"v\.json, camera 'cam-3', field 'R': expected shape"):
        load_calibration(tmp_path / "v.json")
    save_calibration(rig, tmp_path / "p.json", "panoptic")
    data = json.loads((tmp_path / "p.json").read_text())
    del data["cameras"][1]["distCoef"]
    (tmp_path / "p.json").write_text(json.dumps(data))
    with pytest.raises(CalibrationError, match=r"p\.json, camera '00_02', field 'distCoef': missing"):
        load_calibration(tmp_path / "p.json")


def test_easymocap_malformed(tmp_path, rng):
    rig = synthetic_rig(rng)
    save_calibration(rig, tmp_path, "easymocap")
    extri = (tmp_path / "extri.yml").read_text()
    (tmp_path / "extri.yml").write_text(extri.replace("T_00_02:", "Tx_00_02:"))
    with pytest.raises(CalibrationError, match=r"extri\.yml, camera '00_02', field 'T_00_02': missing"):
        load_calibration(tmp_path)
    R = rig["cam-3"].R
    bad_rot = extri.replace(", ".join(repr(float(v)) for v in R.ravel()), ", ".join(repr(float(v)) for v in (2 * R).ravel()))
    assert bad_rot != extri
    (tmp_path / "extri.yml").write_text(bad_rot)
    with pytest.raises(CalibrationError, match=r"extri\.yml, camera 'cam-3', field 'Rot_cam-3': not a rotation"):
        load_calibration(tmp_path)
    (tmp_path / "extri.yml").unlink()
    with pytest.raises(CalibrationError, match="intri.yml and extri.yml"):
        load_calibration(tmp_path)


def test_detection_of_unknown_layouts(tmp_path):
    (tmp_path / "x.json").write_text(json.dumps({"0": {"focal": 1}}))
    with pytest.raises(CalibrationError, match="unknown layout"):
        load_calibration(tmp_path / "x.json")
    (tmp_path / "x.txt").write_text("")
    with pytest.raises(CalibrationError, match="unknown calibration type"):
        load_calibration(tmp_path / "x.txt")
    with pytest.raises(CalibrationError, match="not found"):
        load_calibration(tmp_path / "missing.json")


def test_duplicate_names_rejected(tmp_path, rng):
    rig = synthetic_rig(rng, distortion=False)
    save_calibration(rig, tmp_path / "p.json", "panoptic")
    data = json.loads((tmp_path / "p.json").read_text())
    data["cameras"][2]["name"] = "00_01"
    (tmp_path / "p.json").write_text(json.dumps(data))
    with pytest.raises(CalibrationError, match="duplicated"):
        load_calibration(tmp_path / "p.json")


def test_check_camera_names(rng):
    rig = synthetic_rig(rng)
    check_camera_names(rig, ["00_02", "cam-3"], "detections/")
    with pytest.raises(CalibrationError) as e:
        check_camera_names(rig, ["00_02", "cam_4"], "detections/")
    msg = str(e.value)
    assert "detections/" in msg and "'cam_4'" in msg and "'00_01'" in msg and "'00_02'" in msg


def test_convert_calibration_cli(tmp_path, rng, capsys):
    import importlib.util

    spec = importlib.util.spec_from_file_location("convert_calibration", Path(__file__).parents[1] / "tools" / "convert_calibration.py")
    cli = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cli)
    rig = synthetic_rig(rng)
    save_calibration(rig, tmp_path / "src.toml", "pose2sim")
    assert cli.main([str(tmp_path / "src.toml"), str(tmp_path / "emc"), "--to", "easymocap"]) == 0
    assert_same_rig(rig, load_calibration(tmp_path / "emc"))
    assert cli.main([str(tmp_path / "emc"), str(tmp_path / "d.json"), "--to", "fourdassoc"]) == 2
    assert "cannot hold distortion" in capsys.readouterr().err


def test_easymocap_rodrigues_must_agree_with_matrix(tmp_path, rng):
    rig = synthetic_rig(rng)
    save_calibration(rig, tmp_path, "easymocap")
    extri = (tmp_path / "extri.yml").read_text()
    rvec = cv2.Rodrigues(rig["00_01"].R)[0].ravel()
    old = ", ".join(repr(float(v)) for v in rvec)
    assert old in extri
    (tmp_path / "extri.yml").write_text(extri.replace(old, ", ".join(repr(float(v)) for v in rvec + 0.1)))
    with pytest.raises(CalibrationError, match=r"camera '00_01', field 'R_00_01': Rodrigues vector disagrees"):
        load_calibration(tmp_path)


# Pose2Sim .trc marker -> OpenPose BODY_25B index (README of the demo data)
TRC_TO_BODY25B = {"RHip": 12, "RKnee": 14, "RAnkle": 16, "RBigToe": 22, "RSmallToe": 23, "RHeel": 24, "LHip": 11,
                  "LKnee": 13, "LAnkle": 15, "LBigToe": 19, "LSmallToe": 20, "LHeel": 21, "Neck": 17, "Head": 18,
                  "Nose": 0, "RShoulder": 6, "RElbow": 8, "RWrist": 10, "LShoulder": 5, "LElbow": 7, "LWrist": 9}


def test_pose2sim_calibration_projects_trc_onto_detections(pose2sim_dir):
    """The TOML's cameras put Pose2Sim's own triangulation (.trc) back on the OpenPose detections."""
    trial = pose2sim_dir / "single_person_balancing"
    trc_path = trial / "pose-3d" / "S00_P00_T01_BalancingTrial_0-100.trc"
    markers = trc_path.read_text().splitlines()[3].split("\t")[2::3]
    trc = np.loadtxt(trc_path, skiprows=5, ndmin=2)
    xyz = trc[:, 2:].reshape(len(trc), -1, 3)
    world = xyz[..., [2, 0, 1]]  # Pose2Sim writes Y-up: world (Z-up) = (trc Z, trc X, trc Y)
    joints = [TRC_TO_BODY25B[m] for m in markers]
    rig = load_calibration(pose2sim_dir / "calibration" / "Calib_qualisys.toml")
    for cam in rig:
        folder = trial / "pose" / f"{cam.name.replace('_', '')}_json"
        files = sorted(folder.glob("*.json"))
        assert len(files) == len(trc)
        errors = []
        for f in range(0, len(files), 10):
            uv = cam.project(world[f])
            people = [np.array(p["pose_keypoints_2d"]).reshape(25, 3) for p in json.loads(files[f].read_text())["people"]]
            best = []
            for kp in people:
                seen = kp[joints, 2] > 0.3
                if seen.sum() >= 10:
                    best.append(np.median(np.linalg.norm(kp[joints, :2][seen] - uv[seen], axis=1)))
            errors.append(min(best))
        assert np.median(errors) < 25.0, (cam.name, errors)  # the data README measured 7.5-17.8 px
