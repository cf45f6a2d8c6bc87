"""Sources: real OpenPose folders with videos, 4D Association folders, recordings (pace, step, seek)."""

from __future__ import annotations

import asyncio
import time

import pytest

from engine_scene import cached_recording
from streamcap.io.sources import SourceError, fourdassoc_source, mcap_source, openpose_source


def take(source, n: int | None = None) -> list:
    async def main():
        out = []
        async for item in source:
            out.append(item)
            if n is not None and len(out) >= n:
                break
        await source.aclose()
        return out

    return asyncio.run(main())


def test_openpose_folders_with_one_video_per_camera(pose2sim_dir):
    root = pose2sim_dir / "single_person_balancing"
    videos = {f"cam_0{i}": root / "videos" / f"cam0{i}.mp4" for i in range(1, 5)}
    src = openpose_source(root / "pose", pose2sim_dir / "calibration" / "Calib_qualisys.toml", layout="body25b", fps=60, videos=videos)
    items = take(src, 3)
    assert [i.frame.index for i in items] == sorted(i.frame.index for i in items)
    for item in items:
        assert sorted(item.frame.images) == sorted(videos)
        for cam, image in item.frame.images.items():
            assert image.ndim == 3 and image.shape[2] == 3 and image.dtype.name == "uint8"
        assert sum(len(d) for d in item.frame.views.values()) >= 4  # the subject in every view


def test_fourdassoc_folder(shelf_dir):
    src = fourdassoc_source(shelf_dir)
    assert src.total == 301 and len(src.rig) == 5
    items = take(src, 2)
    assert items[1].frame.timestamp_ns - items[0].frame.timestamp_ns == 40_000_000  # 25 frames/s
    assert any(len(d) for d in items[0].frame.views.values())


def test_recording_source_seeks_paces_and_steps():
    rec = cached_recording(45)
    all_items = take(mcap_source(rec))
    assert [i.frame.index for i in all_items] == list(range(45))
    assert [i.frame.index for i in take(mcap_source(rec, start_s=1.0))][0] == 30

    t0 = time.monotonic()
    paced = take(mcap_source(rec, speed=2.0), 10)
    assert time.monotonic() - t0 >= (9 / 30) / 2 * 0.95  # 9 frame periods at twice the recorded pace
    assert len(paced) == 10

    steps = []

    async def step() -> bool:
        steps.append(1)
        return len(steps) <= 3

    assert [i.frame.index for i in take(mcap_source(rec, step=step))] == [0, 1, 2]


def test_bad_sources_name_what_is_wrong(tmp_path):
    with pytest.raises(SourceError, match="recording not found"):
        mcap_source(tmp_path / "nope.mcap")
    with pytest.raises(SourceError, match="speed must be > 0"):
        mcap_source(cached_recording(45), speed=-1)


def test_a_malformed_recorded_frame_is_replayed_empty_with_its_reason(tmp_path):
    from streamcap.io import recording as rec
    from streamcap.io.schema import streamcap_pb2 as pb

    good = rec.RecordingReader(cached_recording(10))
    bad_path = tmp_path / "one-bad-frame.mcap"
    with rec.RecordingWriter(bad_path, good.session_info()) as writer:
        for m in good.messages():
            if m.topic == rec.TOPIC_INPUT_FRAMES and m.message.frame_index == 4:
                broken = pb.MultiViewFrame()
                broken.CopyFrom(m.message)
                broken.views[0].detections[0].keypoints[0] = float("nan")
                writer.write(m.topic, broken, m.log_time_ns)
            else:
                writer.write(m.topic, m.message, m.log_time_ns)
    items = take(mcap_source(bad_path))
    assert [i.frame.index for i in items] == list(range(10))
    assert not items[4].frame.views and "invalid frame" in items[4].frame.rejected[0]
    assert all(i.frame.views and not i.frame.rejected for k, i in enumerate(items) if k != 4)
