"""Pictures of recordings: `streamcap render` (detections and reprojected fit per camera, over the
recorded images or a neutral view) and `streamcap inspect --plot`, on the committed engine recording."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

from streamcap.cli import inspect_recording, main
from streamcap.io import recording as R
from streamcap.io.convert import rig_from_proto
from streamcap.io.foxglove_scene import BODY_BONES
from streamcap.io.plot import plot_recording
from streamcap.io.render import BACKGROUND_BGR, recorded_frames, render_recording, track_bgr

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "recordings" / "demo.mcap"


def _demo_frame(index: int):
    with R.RecordingReader(DEMO) as reader:
        info = reader.session_info()
        for frame in recorded_frames(reader, [c.name for c in info.rig.cameras]):
            if frame.frame_index == index:
                return info, frame
    raise AssertionError(f"no frame {index} in {DEMO}")


def _colour_near(img: np.ndarray, uv: np.ndarray, bgr, radius: int = 2, tol: int = 40) -> np.ndarray:
    """(N,) whether a pixel within `radius` of each point has colour bgr (each channel within tol)."""
    hits = []
    for x, y in np.round(uv).astype(int):
        patch = img[max(0, y - radius): y + radius + 1, max(0, x - radius): x + radius + 1].astype(int)
        hits.append(bool(patch.size) and bool((np.abs(patch - np.array(bgr)).max(axis=-1) <= tol).any()))
    return np.array(hits)


def test_render_png_draws_each_persons_fit_where_the_camera_projects_it(tmp_path):
    info, frame = _demo_frame(30)
    cam = rig_from_proto(info.rig)["cam03"]
    out = tmp_path / "cam03.png"
    done = render_recording(DEMO, out, cameras=["cam03"], frame_index=30, tile_width=cam.size[0])  # 1 px per camera pixel
    img = cv2.imread(str(out))
    assert done["frames"] == 1 and img.shape[1] == cam.size[0] and img.shape[0] > cam.size[1]
    assert len(frame.people) == 2
    for person in frame.people:
        uv = cam.project(person.keypoints3d[:, :3])
        bones = np.array(BODY_BONES[:14])  # trunk and limbs
        mid = (uv[bones[:, 0]] + uv[bones[:, 1]]) / 2
        on = _colour_near(img, mid, track_bgr(person.track_id))
        off = _colour_near(img, mid + np.array([60.0, 45.0]), track_bgr(person.track_id))  # beside the body
        assert on.mean() >= 0.85, (person.track_id, on)
        assert off.mean() <= 0.3, (person.track_id, off)
    # away from the people: the neutral view (background or floor grid), not an image
    corner = img[5:40, cam.size[0] - 40: cam.size[0] - 5].reshape(-1, 3).astype(int)
    assert (np.abs(corner - np.array(BACKGROUND_BGR)).max(axis=1) <= 60).all()


def test_recorded_frames_give_each_track_the_detections_the_engine_assigned(tmp_path):
    info, frame = _demo_frame(30)
    rig = rig_from_proto(info.rig)
    checked = 0
    for cam in rig:
        for person in frame.people:
            owned = [i for i, t in frame.owner.get(cam.name, {}).items() if t == person.track_id]
            assert len(owned) <= 1
            if not owned:
                continue
            det = frame.detections[cam.name][owned[0]]
            uv = cam.project(person.keypoints3d[:25, :3])
            seen = det[:25, 2] > 0
            err = np.median(np.linalg.norm(det[:25, :2][seen] - uv[seen], axis=1))
            assert err < 15.0, (cam.name, person.track_id, err)  # the fit explains the detection it owns
            checked += 1
    assert checked >= 12


def test_render_mp4_has_every_frame_at_the_recordings_rate(tmp_path):
    out = tmp_path / "demo.mp4"
    done = render_recording(DEMO, out, cameras=["cam00", "cam04"], tile_width=320, zoom=True, max_frames=12)
    cap = cv2.VideoCapture(str(out))
    try:
        n = 0
        while True:
            ok, img = cap.read()
            if not ok:
                break
            n += 1
            assert (img.shape[1], img.shape[0]) == done["size"]
        assert n == 12 == done["frames"]
        assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(30.0, abs=0.05)
    finally:
        cap.release()


def _one_camera_recording(path: Path, image: bytes | None, frames=(30,)) -> None:
    """A recording of the demo's `frames` seen by cam02 only, with `image` on cam02's image topic at the first."""
    with R.RecordingReader(DEMO) as reader:
        info = reader.session_info()
        msgs = [m for m in reader.messages([R.TOPIC_INPUT_FRAMES, R.TOPIC_ASSOCIATIONS, R.TOPIC_BODY])
                if m.message.frame_index in frames]
    keep = [c for c in info.rig.cameras if c.name == "cam02"]
    del info.rig.cameras[:]
    info.rig.cameras.extend(keep)
    with R.RecordingWriter(path, info) as rec:
        for m in msgs:
            rec.write(m.topic, m.message, m.log_time_ns)
        if image is not None:
            rec.write(R.camera_image_topic("cam02"), CompressedImage(frame_id="cam02", data=image, format="jpeg"),
                      next(m.log_time_ns for m in msgs if m.message.frame_index == frames[0]))


def test_render_draws_over_the_recorded_camera_image_at_any_stored_size(tmp_path):
    # the image is stored at half the calibration's size: left half blue, right half green
    half = np.zeros((360, 640, 3), dtype=np.uint8)
    half[:, :320] = (200, 40, 40)
    half[:, 320:] = (40, 200, 40)
    ok, jpeg = cv2.imencode(".jpg", half, [cv2.IMWRITE_JPEG_QUALITY, 95])
    rec = tmp_path / "with_image.mcap"
    _one_camera_recording(rec, jpeg.tobytes())
    out = tmp_path / "over_image.png"
    render_recording(rec, out, tile_width=640)  # half the camera's width
    img = cv2.imread(str(out)).astype(int)
    assert np.abs(img[300, 40] - (200, 40, 40)).max() <= 20   # left edge, below the label
    assert np.abs(img[300, 600] - (40, 200, 40)).max() <= 20  # right edge
    assert np.abs(img[300, 300] - (200, 40, 40)).max() <= 20 and np.abs(img[300, 340] - (40, 200, 40)).max() <= 20


def test_a_png_shows_a_frame_with_images_by_default_and_a_video_holds_the_last_image(tmp_path):
    rec = tmp_path / "one_image.mcap"
    ok, jpeg = cv2.imencode(".jpg", np.full((720, 1280, 3), (30, 30, 200), np.uint8))
    _one_camera_recording(rec, jpeg.tobytes(), frames=(22, 20, 21, 23, 24))  # the image is frame 22's
    assert render_recording(rec, tmp_path / "a.png", tile_width=320)["first_frame"] == 22  # not the middle, 22
    assert render_recording(rec, tmp_path / "b.png", tile_width=320, frame_index=21)["first_frame"] == 21
    assert np.abs(cv2.imread(str(tmp_path / "b.png")).astype(int)[150, 300] - np.array(BACKGROUND_BGR)).max() <= 10
    render_recording(rec, tmp_path / "v.mp4", tile_width=320)
    cap = cv2.VideoCapture(str(tmp_path / "v.mp4"))
    reds = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        reds.append(bool(np.abs(img.astype(int)[150, 300] - (30, 30, 200)).max() <= 25))
    cap.release()
    assert reds == [False, False, True, True, True]  # frames 20, 21 before the image; 23, 24 hold it


def test_render_falls_back_to_the_neutral_view_when_an_image_does_not_decode(tmp_path):
    rec = tmp_path / "bad_image.mcap"
    _one_camera_recording(rec, b"\xff\xd8 not a jpeg")
    out = tmp_path / "neutral.png"
    render_recording(rec, out, tile_width=640)
    img = cv2.imread(str(out)).astype(int)
    assert np.abs(img[5, 600] - np.array(BACKGROUND_BGR)).max() <= 10


def test_render_command_writes_the_file_and_fails_with_one_line_reasons(tmp_path, capsys):
    out = tmp_path / "grid.png"
    assert main(["render", str(DEMO), "--grid", "--zoom", "--width", "200", "--out", str(out)]) == 0
    assert f"{out}: 1 frame" in capsys.readouterr().out
    img = cv2.imread(str(out))
    assert img.shape[1] == 4 * 200  # 8 cameras: 2 rows x 4
    for argv, reason in [
        (["--camera", "nope", "--out", str(out)], "no camera 'nope' in the recording; cameras are cam00"),
        (["--out", str(tmp_path / "x.gif")], "expected a .png (one frame) or .mp4"),
        (["--frame", "999", "--out", str(out)], "no frame 999 in the recording (60 frames)"),
    ]:
        assert main(["render", str(DEMO), *argv]) == 1
        err = capsys.readouterr().err.strip()
        assert reason in err and len(err.splitlines()) == 1, err
    assert main(["render", str(tmp_path / "missing.mcap"), "--out", str(out)]) == 1
    assert "recording not found" in capsys.readouterr().err


def test_inspect_plot_shows_the_recordings_tracks_latency_and_fit_quality(tmp_path, capsys):
    out = tmp_path / "plot.png"
    assert main(["inspect", str(DEMO), "--plot", str(out)]) == 0
    assert f"plot: {out}" in capsys.readouterr().out
    assert cv2.imread(str(out)) is not None
    data = plot_recording(DEMO, tmp_path / "again.png")
    info = inspect_recording(DEMO)
    assert {t: len(s["t"]) for t, s in data["tracks"].items()} == info["people"]
    assert len(data["frames_t"]) == info["frames"] == 60
    for stage in ("associate", "track", "fit", "total"):
        t, ms = data["latency_ms"][stage]
        assert len(t) == 60 and all(v >= 0 for v in ms)
    assert all(np.isfinite(s["reprojection_body_px"]).all() and s["status"].count("fitted") == 60 for s in data["tracks"].values())
    with pytest.raises(ValueError, match="expected a .png path"):
        plot_recording(DEMO, tmp_path / "plot.svg")
