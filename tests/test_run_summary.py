"""What a run says about itself: bodies by fit status, offline latency labelled queueing-inclusive
with per-stage times, the frame rate and where it came from, and the OpenPose keypoint layout
(detected from the keypoints, or a warning when the named one does not fit)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import shared_path
from engine_scene import cached_recording, capture
from streamcap.cameras.calibration import save_calibration
from streamcap.cli import main, summary_lines
from streamcap.engine.metrics import SessionMetrics
from streamcap.engine.stages import shin_lengths
from streamcap.io.openpose import detect_layout, read_openpose_folder, write_openpose_json
from streamcap.keypoints import wholebody135 as wb
from streamcap.keypoints.maps import layout_misfit
from streamcap.results import FrameTiming


def openpose_dataset(out: Path, layout: str, num_frames: int = 6, num_views: int = 4) -> tuple[Path, Path]:
    """The studio's detections written as OpenPose JSON in `layout` -> (pose dir, calibration)."""
    rig, frames = capture(num_frames, num_views, 0)
    pose = out / "pose"
    for fr in frames:
        for cam, dets in fr.views.items():
            (pose / cam).mkdir(parents=True, exist_ok=True)
            write_openpose_json(pose / cam / f"{cam}_{fr.index:06d}_keypoints.json", dets, layout=layout)
    calib = out / "calibration.toml"
    save_calibration(rig, calib, "pose2sim")
    return pose, calib


def json_files(pose: Path) -> list[Path]:
    return sorted(pose.glob("*/*.json"))


def run(capsys, *argv: str) -> tuple[str, str]:
    assert main(["run", *argv, "--quiet"]) == 0
    captured = capsys.readouterr()
    return captured.out, captured.err


@pytest.mark.parametrize("layout", ["body25", "body25b"])
def test_the_layout_is_detected_from_the_keypoints(tmp_path, layout):
    pose, _ = openpose_dataset(tmp_path, layout)
    found, misfit = detect_layout(json_files(pose))
    assert found == layout, misfit
    other = "body25b" if layout == "body25" else "body25"
    assert misfit[other] > 1.3 * misfit[layout]


def test_real_pose2sim_is_body25b_and_panoptic_body25():
    assert detect_layout(json_files(shared_path("pose2sim-demo", "single_person_balancing", "pose")))[0] == "body25b"
    assert detect_layout(json_files(shared_path("pose2sim-demo", "multi_person_SEMISYNTHETIC", "pose")))[0] == "body25b"
    assert detect_layout(json_files(shared_path("panoptic-pizza1-dev", "openpose")))[0] == "body25"


def test_layout_misfit_without_the_points_is_nan():
    assert np.isnan(layout_misfit(np.zeros((3, 25, 3)), "body25"))


def test_a_named_layout_the_keypoints_contradict_is_warned_about(tmp_path, caplog):
    pose, _ = openpose_dataset(tmp_path, "body25b", num_frames=3)
    with caplog.at_level(logging.WARNING, logger="streamcap.io.openpose"):
        seq = read_openpose_folder(pose, ["cam0", "cam1", "cam2", "cam3"], layout="body25")
    assert seq.layout == "body25" and "look like body25b" in seq.layout_note
    assert any("fit layout body25b, not body25" in r.getMessage() and "--layout body25b" in r.getMessage() for r in caplog.records)
    seq = read_openpose_folder(pose, ["cam0", "cam1", "cam2", "cam3"], layout="auto")
    assert seq.layout == "body25b" and "detected" in seq.layout_note


def test_summary_has_statuses_frame_rate_and_stage_times(tmp_path, capsys):
    pose, calib = openpose_dataset(tmp_path, "body25b")
    jsonl = tmp_path / "k.jsonl"
    out, _ = run(capsys, "--source", f"openpose:{pose}", "--calibration", str(calib), "--no-fit", "--fps", "60",
                 "--jsonl", str(jsonl))
    lines = [json.loads(line) for line in jsonl.read_text().splitlines()]
    bodies = sum(len(f["people"]) for f in lines)
    assert bodies > 0 and f"{bodies} body frames" in out
    assert f"body frames by status: triangulated {bodies}  (what each means: docs/OUTPUTS.md)" in out
    assert "layout body25b (detected from the keypoints" in out and "at 60 frames/s (source.fps)" in out
    assert all(f["timestamp_ns"] == round(f["frame"] * 1e9 / 60) for f in lines)
    assert "queueing included" in out
    stage_line = next(line for line in out.splitlines() if "per stage p50 ms" in line)
    for stage in ("sync", "associate", "track", "fit", "publish"):
        assert f" {stage} " in stage_line.split(";")[0]
    out, _ = run(capsys, "--source", f"openpose:{pose}", "--calibration", str(calib), "--no-fit")
    assert "at 30 frames/s (assumed: the data does not say; --fps / source.fps sets it)" in out


def test_the_frame_rate_comes_from_the_videos_and_the_recording(tmp_path, capsys):
    pose, calib = openpose_dataset(tmp_path, "body25", num_frames=4)
    videos = {}
    for cam in ("cam0", "cam1", "cam2", "cam3"):
        videos[cam] = tmp_path / f"{cam}.avi"
        writer = cv2.VideoWriter(str(videos[cam]), cv2.VideoWriter_fourcc(*"MJPG"), 50.0, (64, 48))
        for _ in range(4):
            writer.write(np.zeros((48, 64, 3), np.uint8))
        writer.release()
    toml = tmp_path / "p.toml"
    toml.write_text(f'[source]\nkind = "openpose"\npath = "{pose}"\ncalibration = "{calib}"\n[source.videos]\n'
                    + "".join(f'{c} = "{p}"\n' for c, p in videos.items()) + "[fit]\nenabled = false\n")
    out, _ = run(capsys, str(toml), "--jsonl", str(tmp_path / "k.jsonl"))
    assert "at 50 frames/s (the videos)" in out
    stamps = [json.loads(line)["timestamp_ns"] for line in (tmp_path / "k.jsonl").read_text().splitlines()]
    assert np.all(np.diff(stamps) == 20_000_000)
    assert main(["replay", str(cached_recording(45)), "--no-fit", "--quiet"]) == 0
    assert "at 30 frames/s (the recording's timestamps)" in capsys.readouterr().out


def test_body25b_data_read_as_body25_warns_that_nothing_was_fitted(capsys):
    root = shared_path("pose2sim-demo")
    out, err = run(capsys, "--source", f"openpose:{root / 'single_person_balancing' / 'pose'}",
                   "--calibration", str(root / "calibration" / "Calib_qualisys.toml"), "--layout", "body25", "--max-frames", "8")
    assert "WARNING: only 0 of" in out and "check the keypoint layout (--layout)" in out
    assert "rolled back" in out


def test_shins_no_human_has_are_warned_about():
    kp = np.zeros((135, 4))
    kp[wb.index("left_knee")] = [0, 0, 0.5, 1]
    kp[wb.index("left_ankle")] = [0, 0.3, 0.1, 0.8]
    kp[wb.index("right_knee")] = [0, 0, 0.5, 1]  # its ankle is missing
    assert shin_lengths(kp) == [pytest.approx(0.5)]

    def summary(shin_m: float) -> list[str]:
        m = SessionMetrics()
        for f in range(12):
            m.record(FrameTiming(received_ns=0), ["triangulated"], [shin_m])
        return summary_lines(m.summary(), "replay")

    assert not any("shin" in line for line in summary(0.42))
    assert any("median shin (knee to ankle) is 900 mm, no human's" in line for line in summary(0.9))
    assert any("is 1 mm" in line for line in summary(0.0009))  # a calibration in millimetres read as metres, or back
