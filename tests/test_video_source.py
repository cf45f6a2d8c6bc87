"""Video sources: the `video:` source and `streamcap detect` on clips of the real Pose2Sim videos."""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import wait_until
from streamcap.cli import config_for_run, main
from streamcap.session import build_source
from streamcap.io.openpose import read_openpose_folder
from streamcap.io.sources import SourceError, video_source
from streamcap.keypoints import wholebody135 as wb

from tests.test_detect import models_or_skip


def write_clip(src, dst, frames: int, fps: float = 60) -> list[np.ndarray]:
    """The first `frames` frames of a real video as a new file; returns the frames as decoded from it."""
    cap = cv2.VideoCapture(str(src))
    ok, image = cap.read()
    h, w = image.shape[:2]
    writer = cv2.VideoWriter(str(dst), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for _ in range(frames):
        writer.write(image)
        ok, image = cap.read()
    writer.release()
    cap.release()
    back = cv2.VideoCapture(str(dst))
    decoded = [back.read()[1] for _ in range(frames)]
    back.release()
    return decoded


@pytest.fixture
def clips(pose2sim_dir, tmp_path):
    """cam01.mp4 (5 frames) and cam03.mp4 (3 frames: a shorter camera) in one folder."""
    models_or_skip()
    videos = pose2sim_dir / "single_person_balancing" / "videos"
    folder = tmp_path / "videos"
    folder.mkdir()
    decoded = {"cam01": write_clip(videos / "cam01.mp4", folder / "cam01.mp4", 5),
               "cam03": write_clip(videos / "cam03.mp4", folder / "cam03.mp4", 3)}
    return folder, decoded, pose2sim_dir / "calibration" / "Calib_qualisys.toml"


def test_video_source_pairs_videos_with_cameras_in_order_and_counts_a_shorter_video(clips):
    from streamcap.detect.detector import DetectorConfig, WholeBodyDetector

    folder, decoded, calibration = clips
    source = video_source(folder, calibration, cameras=["cam_01", "cam_03"], detector=DetectorConfig(face=False))
    frames = list(source._frames)
    assert list(source.rig.names) == ["cam_01", "cam_03"] and source.total == 5
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]
    assert frames[3].timestamp_ns == round(3 * 1e9 / 60)  # the videos' own frame rate
    reference = WholeBodyDetector(DetectorConfig(face=False))
    for f in frames:
        ours = f.views["cam_01"]
        expected = reference.detect(decoded["cam01"][f.index])
        assert len(ours) == len(expected) >= 1
        np.testing.assert_allclose(ours[0].keypoints, expected[0].keypoints)
        assert f.images["cam_01"].shape == decoded["cam01"][0].shape
    assert all(len(f.views["cam_03"]) >= 1 for f in frames[:3])
    assert [f.views["cam_03"] for f in frames[3:]] == [[], []]
    assert any("cam_03: video missing frame 3" in r for r in frames[3].rejected)
    assert source._frames.stats.missing == {"cam_01": 0, "cam_03": 2}


def test_unreadable_video_is_an_error_naming_camera_and_file(clips):
    folder, _, calibration = clips
    video = folder / "cam03.mp4"
    video.write_bytes(video.read_bytes()[: video.stat().st_size * 6 // 10])  # truncated (a copy cut short)
    with pytest.raises(SourceError, match=r"camera 'cam_03'.*cam03\.mp4"):
        video_source(folder, calibration, cameras=["cam_01", "cam_03"])
    video.write_bytes(b"not a video")
    with pytest.raises(SourceError, match=r"camera 'cam_03'.*cam03\.mp4: cannot open"):
        video_source(folder, calibration, cameras=["cam_01", "cam_03"])
    with pytest.raises(SourceError, match=r"videos and calibration cameras differ in number: videos \['cam01', 'cam03'\]"):
        video_source(folder, calibration, cameras=["cam_01", "cam_02", "cam_03"])


def test_run_command_line_builds_the_video_source_with_detector_options(clips):
    folder, _, calibration = clips
    config = config_for_run(["--source", f"video:{folder}", "--calibration", str(calibration), "--cameras", "cam_01,cam_03",
                             "--body-only", "--redetect-every", "3"])
    assert config.source.kind == "video" and config.source.redetect_every == 3
    source = build_source(config)
    detector = source._frames._detectors["cam_01"]
    assert (detector.config.hands, detector.config.face, detector.config.redetect_every) == (False, False, 3)
    assert source.description == f"video:{folder} (cameras cam_01,cam_03)"


def test_detect_writes_openpose_folders_that_the_openpose_source_reads(clips, tmp_path, capsys):
    from streamcap.detect.detector import DetectorConfig, WholeBodyDetector

    folder, decoded, _ = clips
    out = tmp_path / "detections"
    assert main(["detect", str(folder / "cam01.mp4"), str(folder / "cam03.mp4"), "--out", str(out), "--body-only", "--quiet"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["cam01_json", "cam03_json"]
    assert len(list((out / "cam03_json").glob("*.json"))) == 3
    seq = read_openpose_folder(out, ["cam_01", "cam_03"], layout="body25", fps=60)
    frames = list(seq)
    assert len(frames) == 5 and seq.stats.missing == {"cam_01": 0, "cam_03": 2}
    expected = WholeBodyDetector(DetectorConfig(hands=False, face=False)).detect(decoded["cam01"][4])
    read = frames[4].views["cam_01"]
    assert len(read) == len(expected)
    body = wb.BODY
    np.testing.assert_allclose(read[0].keypoints[body], expected[0].keypoints[body], atol=1e-9)
    assert read[0].keypoints[wb.LEFT_HAND].max() == 0  # body only: hands written empty


def test_detect_on_a_missing_file_fails_with_one_line(tmp_path, capsys):
    assert main(["detect", str(tmp_path / "nope.mp4"), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.mp4" in err[0]


def test_frame_shifts_pair_unsynchronised_videos(clips):
    from streamcap.detect.detector import DetectorConfig, WholeBodyDetector
    from streamcap.io.video import VideoDetections

    folder, decoded, _ = clips
    body = DetectorConfig(hands=False, face=False)
    seq = VideoDetections({"cam_01": folder / "cam01.mp4", "cam_03": folder / "cam03.mp4"}, body,
                          frame_shifts={"cam_01": 1, "cam_03": -1})
    frames = list(seq)
    assert seq.total == 4 and len(frames) == 4  # cam_01 frames 1..4, cam_03 frames 0..2 from frame 1
    assert frames[0].views["cam_03"] == [] and "starts 1 frames later" in frames[0].rejected[0]
    expected = WholeBodyDetector(body).detect(decoded["cam03"][0])[0].keypoints
    np.testing.assert_allclose(frames[1].views["cam_03"][0].keypoints, expected)
    expected = WholeBodyDetector(body).detect(decoded["cam01"][1])[0].keypoints
    np.testing.assert_allclose(frames[0].views["cam_01"][0].keypoints, expected)


def test_the_video_pipeline_file_opens_the_demo_videos(pose2sim_dir, monkeypatch):
    models_or_skip()
    repo = Path(__file__).resolve().parents[1]
    if not (repo.parent / "shared" / "data" / "pose2sim-demo").is_dir():
        pytest.skip("pipelines/video.toml reads ../shared/data beside the repository, absent here")
    monkeypatch.chdir(repo)  # the pipeline's paths are relative to the repository root
    source = build_source(config_for_run([str(repo / "pipelines" / "video.toml")]))
    assert list(source.rig.names) == ["cam_01", "cam_02", "cam_03", "cam_04"] and source.total == 100
    assert {cam: p.name for cam, p in source._frames.videos.items()} == {
        "cam_01": "cam01.mp4", "cam_02": "cam02.mp4", "cam_03": "cam03.mp4", "cam_04": "cam04.mp4"}
    assert source._frames.fps == 60.0


def test_detector_flags_apply_over_a_pipeline_file():
    repo = Path(__file__).resolve().parents[1]
    config = config_for_run([str(repo / "pipelines" / "video.toml"), "--body-only", "--redetect-every", "5", "--hand-model", "lite"])
    src = config.source
    assert (src.hands, src.face, src.redetect_every, src.hand_model) == (False, False, 5, "lite")


def test_bad_detector_options_name_the_key(clips):
    from streamcap.engine.config import ConfigError

    folder, _, calibration = clips
    for option, message in (("source.redetect_every=0", "source.redetect_every: expected a number >= 1, got 0"),
                            ("source.body_every=0", "source.body_every: expected a number >= 1, got 0"),
                            ("source.hands=1", "source.hands: expected true or false, got 1"),
                            ("source.hand_model='tiny'", "source.hand_model: expected one of 'full', 'lite'")):
        with pytest.raises(ConfigError, match=message):
            config_for_run(["--source", f"video:{folder}", "--calibration", str(calibration), "--set", option])


def test_closing_a_source_read_part_way_stops_its_workers(clips):
    from streamcap.detect.detector import DetectorConfig

    folder, _, calibration = clips
    source = video_source(folder, calibration, cameras=["cam_01", "cam_03"], detector=DetectorConfig(hands=False, face=False))

    async def first_frame():
        async for item in source:
            await source.aclose()
            return item.frame

    frame = asyncio.run(first_frame())
    assert frame.index == 0 and frame.views["cam_01"]
    wait_until(lambda: not any(t.name.startswith("streamcap-video-") for t in threading.enumerate()),
               "the video source's worker threads to end", 20, 0.05)


def test_hands_face_every_reaches_the_detector_from_the_command_line(clips):
    folder, _, calibration = clips
    config = config_for_run(["--source", f"video:{folder}", "--calibration", str(calibration), "--cameras", "cam_01,cam_03",
                             "--hands-face-every", "3", "--body-every", "2"])
    source = build_source(config)
    assert source._frames._detectors["cam_01"].config.hands_face_every == 3
    assert source._frames._detectors["cam_01"].config.body_every == 2
    asyncio.run(source.aclose())
