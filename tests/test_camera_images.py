"""Camera images and overlays in recordings (`--mcap-images`): the real Pose2Sim demo's videos go
into the MCAP as JPEG with their calibration and annotations that match the recorded detections
and output; off by default; the encoder never holds up the pipeline."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import threading

import cv2
import numpy as np
import pytest

from streamcap.cameras.camera import Camera, Rig
from streamcap.cli import config_for_run
from streamcap.session import run_session
from streamcap.engine.config import ConfigError
from streamcap.io import recording as R
from streamcap.io.camera_images import (CameraImageRecorder, ImageFrame, ImageOptions, annotations_topic,
                                        calibration_topic)
from streamcap.io.convert import rig_from_proto
from streamcap.io.render import recorded_frames

FRAMES = 4


def _pose2sim_run(tmp_path, *flags: str):
    out = tmp_path / "p2s.mcap"
    run_session(config_for_run(["pipelines/openpose.toml", "--no-fit", "--max-frames", str(FRAMES), "--mcap", str(out),
                                "--set", "sinks.jsonl.path=''", "--set", "sinks.npz.path=''", *flags]), handle_signals=False)
    return out


def test_recorded_images_calibration_and_overlays_match_the_video_and_the_output(tmp_path, pose2sim_dir):
    out = _pose2sim_run(tmp_path, "--mcap-images", "--set", "sinks.mcap.image_fps=0", "--set", "sinks.mcap.image_width=480")
    videos = pose2sim_dir / "single_person_balancing" / "videos"
    with R.RecordingReader(out) as reader:
        info = reader.session_info()
        rig = rig_from_proto(info.rig)
        counts = reader.summary().message_counts
        calib = {c.name: next(reader.messages(calibration_topic(c.name))).message for c in rig}
        notes = {c.name: [m.message for m in reader.messages(annotations_topic(c.name))] for c in rig}
        frames = list(recorded_frames(reader, rig.names))
    assert len(frames) == FRAMES
    for k, cam in enumerate(rig):
        assert counts[R.camera_image_topic(cam.name)] == FRAMES  # image_fps 0: every frame
        scale = 480 / cam.size[0]
        cal = calib[cam.name]
        assert (cal.width, cal.height) == (480, round(cam.size[1] * scale)) and cal.distortion_model == "plumb_bob"
        np.testing.assert_allclose(np.reshape(cal.K, (3, 3))[:2], cam.K[:2] * scale)
        np.testing.assert_allclose(cal.D, cam.dist)
        # the stored image is the video's frame, resized
        cap = cv2.VideoCapture(str(videos / f"cam0{k + 1}.mp4"))
        for f, frame in enumerate(frames):
            ok, video = cap.read()
            assert ok
            stored = cv2.imdecode(np.frombuffer(frame.images[cam.name], np.uint8), cv2.IMREAD_COLOR)
            assert stored.shape == (cal.height, cal.width, 3)
            expected = cv2.resize(video, (cal.width, cal.height), interpolation=cv2.INTER_AREA)
            assert np.abs(stored.astype(int) - expected).mean() < 4.0  # JPEG quality 80
            # overlays: thin lines on the recorded detections, thick on the output reprojected
            ann = notes[cam.name][f]
            thin = [p for p in ann.points if p.thickness == 1.0]
            thick = [p for p in ann.points if p.thickness == 3.0]
            assert len(thin) == len(frame.detections[cam.name]) and len(thick) == len(frame.people)
            det_points = np.concatenate([kp[kp[:, 2] > 0, :2] * scale for kp in frame.detections[cam.name]])
            drawn = np.array([(p.x, p.y) for a in thin for p in a.points])
            assert np.min(np.linalg.norm(drawn[:, None] - det_points[None], axis=-1), axis=1).max() < 1e-3
            for person, line in zip(frame.people, thick):
                uv = cam.project(person.keypoints3d[:, :3]) * scale
                drawn = np.array([(p.x, p.y) for p in line.points])
                # the recording's keypoints are float32: a few thousandths of a pixel, more far outside the image
                err = np.nanmin(np.linalg.norm(drawn[:, None] - uv[None], axis=-1), axis=1)
                assert (err < 1e-5 * (1 + np.abs(drawn).max(axis=1)) + 0.01).all(), err.max()
        cap.release()
    assert {t.text for n in notes.values() for a in n for t in a.texts} == {str(p.track_id) for f in frames for p in f.people}
    # what Foxglove does: decode the camera topics from the file's own schemas, without streamcap
    script = textwrap.dedent(f"""
        import json, sys
        from mcap.reader import make_reader
        from mcap_protobuf.decoder import DecoderFactory
        seen = {{}}
        with open({str(out)!r}, "rb") as f:
            for schema, channel, message, m in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
                if channel.topic.startswith("/streamcap/camera/cam_01/"):
                    size = len(m.data) if hasattr(m, "data") else len(m.points) if hasattr(m, "points") else m.width
                    seen.setdefault(channel.topic, []).append([schema.name, m.timestamp.ToNanoseconds(), size])
        assert not any(n.startswith("streamcap") for n in sys.modules)
        print(json.dumps(seen))
    """)
    seen = json.loads(subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout)
    stamps = [f.timestamp_ns for f in frames]
    for kind, schema in (("image", "foxglove.CompressedImage"), ("annotations", "foxglove.ImageAnnotations")):
        got = seen[f"/streamcap/camera/cam_01/{kind}"]
        assert [g[:2] for g in got] == [[schema, t] for t in stamps] and all(g[2] > 0 for g in got)
    assert seen["/streamcap/camera/cam_01/calibration"][0][0] == "foxglove.CameraCalibration"


def test_images_are_off_by_default_and_options_are_checked(tmp_path, pose2sim_dir):
    out = _pose2sim_run(tmp_path)
    with R.RecordingReader(out) as reader:
        assert not [t for t in reader.summary().topics if t.startswith("/streamcap/camera/")]
    with pytest.raises(ConfigError, match="sinks.mcap.image_quality: expected a number >= 1 and <= 100, got 0"):
        config_for_run(["pipelines/openpose.toml", "--mcap-images", "--set", "sinks.mcap.image_quality=0"])
    assert config_for_run(["pipelines/openpose.toml", "--mcap-images"]).sinks.mcap.images is True


class _SlowDisk:
    """A RecordingWriter stand-in whose image writes wait until released (a disk that stalls)."""

    def __init__(self):
        self.entered = threading.Event()
        self.release = threading.Event()
        self.topics: list[str] = []

    def write(self, topic, message, log_time_ns):
        if topic.endswith("/image"):
            self.entered.set()
            assert self.release.wait(60)
        self.topics.append(topic)


def _rig() -> Rig:
    return Rig([Camera("c0", [[500, 0, 320], [0, 500, 240], [0, 0, 1]], np.zeros(5), np.eye(3), [0, 0, 3], (640, 480))])


def _frame(ts: int, image: np.ndarray) -> ImageFrame:
    kp = np.zeros((135, 3))
    return ImageFrame(timestamp_ns=ts, images={"c0": image}, detections={"c0": [kp]}, owner={}, people=[])


def test_a_stalled_encoder_drops_frames_and_never_blocks_the_pipeline():
    disk = _SlowDisk()
    rec = CameraImageRecorder(disk, _rig(), ImageOptions(fps=0, queue=1), start_ns=0)
    image = np.full((480, 640, 3), 128, np.uint8)
    rec.submit(_frame(0, image))
    assert disk.entered.wait(60)  # the worker holds frame 0, stuck in the write
    for ts in range(1, 10):
        rec.submit(_frame(ts, image))  # returns at once: one waits in the queue, the rest are dropped
    assert rec.dropped == 8
    disk.release.set()
    rec.close()
    assert rec.written == 2 and disk.topics.count("/streamcap/camera/c0/image") == 2
    assert disk.topics[0] == "/streamcap/camera/c0/calibration"


def test_the_image_rate_and_a_bad_image():
    disk = _SlowDisk()
    disk.release.set()
    rec = CameraImageRecorder(disk, _rig(), ImageOptions(fps=5), start_ns=0)
    period = 1_000_000_000 // 60
    kept = []
    for f in range(60):
        if rec.due(f * period):
            kept.append(f)
            rec.submit(_frame(f * period, np.zeros((480, 640, 3), np.uint8)))
    assert kept == [0, 12, 24, 36, 48]  # 5 of 60 frames per second
    rec.submit(_frame(61 * period, np.zeros((0, 0, 3), np.uint8)))  # an empty image: counted, the worker goes on
    rec.submit(_frame(75 * period, np.zeros((480, 640, 3), np.uint8)))
    rec.close()
    assert rec.failed == 1 and rec.written == 6 and disk.topics.count("/streamcap/camera/c0/image") == 6


def test_a_rotated_recording_keeps_images_and_calibrations_in_every_file(tmp_path, pose2sim_dir):
    """--mcap-images with --mcap-split: each file is complete on its own, calibrations included, and
    together the files hold every recorded image once (the image thread follows the rotation)."""
    out = _pose2sim_run(tmp_path, "--mcap-images", "--set", "sinks.mcap.image_fps=0", "--set", "sinks.mcap.image_width=160",
                        "--mcap-split", "0.03s")
    parts = sorted(tmp_path.glob("p2s-*.mcap"))
    assert len(parts) >= 2 and not out.exists()
    images, inputs = 0, 0
    for part in parts:
        with R.RecordingReader(part) as reader:
            assert not reader.truncated
            rig = rig_from_proto(reader.session_info().rig)
            counts = reader.summary().message_counts
            assert all(counts.get(calibration_topic(c.name), 0) >= 1 for c in rig), (part, counts)
            images += sum(counts.get(R.camera_image_topic(c.name), 0) for c in rig)
            inputs += counts.get(R.TOPIC_INPUT_FRAMES, 0)
    assert inputs == FRAMES and images == FRAMES * len(rig)
