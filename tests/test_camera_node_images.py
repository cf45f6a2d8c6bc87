"""Camera nodes that send images (`streamcap camera --send-images`): real videos -> camera nodes ->
the engine over Zenoh on loopback -> an MCAP with each camera's JPEG as the node sent it, its
calibration, and annotations on the detections the node sent with that very image."""

from __future__ import annotations

import asyncio
import threading

import cv2
import numpy as np
import zenoh
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

from conftest import free_port
from streamcap.cameras.camera import Camera
from streamcap.cli import main
from streamcap.session import run_session_async
from streamcap.io import recording as R
from streamcap.io.camera_images import annotations_topic, calibration_topic, compressed_image, jpeg_size
from streamcap.io.camera_node import run_camera_node
from streamcap.io.convert import frame_from_proto, rig_from_proto
from streamcap.io.render import recorded_frames
from streamcap.io.schema import pb
from streamcap.io.zenoh_images import encode_jpeg
from streamcap.io.zenoh_transport import wait_until, zenoh_config

from tests.test_detect import models_or_skip

CAMERAS = ("cam_01", "cam_03")
WIDTH = 320
WINDOW_NS = 2 * 200_000_000 // 3  # the engine's: 2 x a third of the 5 fps frame period


def _write_clip_at(src, dst, frames: int, fps: float, size: tuple[int, int]) -> None:
    cap = cv2.VideoCapture(str(src))
    writer = cv2.VideoWriter(str(dst), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    for _ in range(frames):
        writer.write(cv2.resize(cap.read()[1], size, interpolation=cv2.INTER_AREA))
    writer.release()
    cap.release()


def test_a_live_recording_keeps_the_images_camera_nodes_send_with_their_detections(pose2sim_dir, tmp_path):
    models_or_skip()
    videos = pose2sim_dir / "single_person_balancing" / "videos"
    for cam in CAMERAS:  # at the calibration's size (the demo's videos are 8 px narrower), real time on a busy machine
        _write_clip_at(videos / f"cam0{cam[-1]}.mp4", tmp_path / f"{cam}.mp4", 4, fps=2, size=(1088, 1920))
    endpoint, watch_endpoint = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "live.mcap"
    config = {
        "session": {"id": "img"},
        "source": {"kind": "zenoh", "calibration": str(pose2sim_dir / "calibration" / "Calib_qualisys.toml"),
                   "cameras": list(CAMERAS), "fps": 5.0, "idle_timeout_s": 6.0},
        "engine": {"policy": "live"},
        "fit": {"enabled": False},
        "sinks": {"zenoh": {"enabled": True, "listen": [endpoint]},
                  "mcap": {"path": str(out), "images": True, "image_fps": 0, "image_width": WIDTH}},
    }
    sent_images: dict[tuple[str, int], bytes] = {}
    sent_detections: dict[tuple[str, int], list[np.ndarray]] = {}
    lock = threading.Lock()

    def on_image(sample):
        msg = CompressedImage.FromString(sample.payload.to_bytes())
        with lock:
            sent_images[(msg.frame_id, msg.timestamp.ToNanoseconds())] = bytes(msg.data)

    def on_input(sample):
        frame = frame_from_proto(pb.MultiViewFrame.FromString(sample.payload.to_bytes()))
        for cam, dets in frame.views.items():
            with lock:
                sent_detections[(cam, frame.timestamp_ns)] = [d.keypoints for d in dets]

    def nodes():
        # the test's own peer, which the nodes also connect to (peers do not route for each other)
        with zenoh.open(zenoh_config(listen=[watch_endpoint], connect=[endpoint])) as watcher:
            # the nodes start once the engine subscribes to their keypoints and images (a node
            # would take the test's subscribers for the engine's)
            probes = [watcher.declare_publisher(f"streamcap/img/{kind}/cam_01") for kind in ("input", "image")]
            assert wait_until(lambda: all(p.matching_status.matching for p in probes), 60)
            for p in probes:
                p.undeclare()
            subs = [watcher.declare_subscriber("streamcap/img/image/*", on_image),
                    watcher.declare_subscriber("streamcap/img/input/*", on_input)]
            workers = [threading.Thread(target=run_camera_node, args=(str(tmp_path / f"{cam}.mp4"), cam, "img"),
                                        kwargs=dict(connect=[endpoint, watch_endpoint], loop=True, max_frames=4, wait_s=60,
                                                    send_images_fps=100.0, image_width=WIDTH)) for cam in CAMERAS]
            for w in workers:
                w.start()
            for w in workers:
                w.join(120)
            assert wait_until(lambda: len(sent_images) >= 2 * len(CAMERAS), 20)
            with zenoh.open(zenoh_config(connect=[endpoint])) as rogue:  # a malformed image is counted, not recorded
                rogue.put("streamcap/img/image/cam_01", b"\x08\x96\x01not an image")
            for s in subs:
                s.undeclare()

    async def main():
        engine = asyncio.create_task(run_session_async(config, handle_signals=False))
        await asyncio.to_thread(nodes)
        return await asyncio.wait_for(engine, 60)

    outcome = asyncio.run(main())
    with R.RecordingReader(out) as reader:
        rig = rig_from_proto(reader.session_info().rig)
        calib = {c.name: next(reader.messages(calibration_topic(c.name))).message for c in rig}
        notes = {c.name: {m.log_time_ns: m.message for m in reader.messages(annotations_topic(c.name))} for c in rig}
        frames = list(recorded_frames(reader, rig.names))
        stats = [m.message for m in reader.messages(R.TOPIC_STATS)]
    recorded = 0
    for cam in rig:
        scale = WIDTH / cam.size[0]
        assert (calib[cam.name].width, calib[cam.name].height) == (WIDTH, round(cam.size[1] * scale))
        for frame in frames:
            if cam.name not in frame.images:
                continue
            recorded += 1
            data = frame.images[cam.name]
            # stored as the node sent it (not re-encoded), and paired with that same capture's detections
            # (a looping, real-time node may send one clip frame twice: the capture is also within the frame's window)
            capture = [ts for (c, ts), sent in sent_images.items()
                       if c == cam.name and sent == data and 0 <= ts - frame.timestamp_ns <= WINDOW_NS]
            assert len(capture) == 1, "a recorded image is not one the node sent for this frame"
            assert jpeg_size(data) == (WIDTH, round(cam.size[1] * scale))
            np.testing.assert_array_equal(np.array(frame.detections[cam.name]),
                                          np.array(sent_detections[(cam.name, capture[0])], dtype=np.float32))
            thin = [p for p in notes[cam.name][frame.timestamp_ns].points if p.thickness == 1.0]
            assert len(thin) == len(frame.detections[cam.name]) >= 1
            drawn = np.array([(p.x, p.y) for a in thin for p in a.points])
            det = np.concatenate([kp[kp[:, 2] > 0, :2] * scale for kp in frame.detections[cam.name]])
            assert np.min(np.linalg.norm(drawn[:, None] - det[None], axis=-1), axis=1).max() < 1e-3
    # frames the live policy dropped, or whose image came after the frame was written, have none
    assert recorded >= 2, f"{recorded} images recorded of {len(sent_images)} sent"
    assert {x.reason: x.count for x in stats[-1].dropped_by_reason}.get("sync_image_garbage:cam_01") == 1
    assert outcome.metrics.frames_out >= 2


def test_a_node_image_of_another_size_is_resized_to_the_stored_size():
    camera = Camera("c", np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]]), np.zeros(5), np.eye(3), np.zeros(3), (640, 480))
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8), (9, 9), 3)
    sent = encode_jpeg(image, 320)
    assert jpeg_size(sent) == (320, 240)
    same = compressed_image(sent, camera, 0.5, 80, 1)
    assert same.data == sent  # the stored size: kept as sent
    other = compressed_image(sent, camera, 0.25, 80, 1)
    assert jpeg_size(other.data) == (160, 120)
    back = cv2.imdecode(np.frombuffer(other.data, np.uint8), cv2.IMREAD_COLOR)
    assert np.abs(back.astype(int) - cv2.resize(image, (160, 120), interpolation=cv2.INTER_AREA)).mean() < 6.0
    assert jpeg_size(b"\xff\xd8garbage") is None and jpeg_size(b"not a jpeg") is None


def test_bad_image_options_are_a_one_line_error(capsys):
    assert main(["camera", "--input", "0", "--name", "cam_01", "--session", "s", "--send-images", "5", "--image-width", "4"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--image-width 4" in err[0] and "cam_01" in err[0]
