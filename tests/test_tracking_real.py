"""Tracker on real data: the Pose2Sim demo's subject and its real bystander (skips without ../shared/data)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from streamcap.association import PartColorHistogram, part_distance
from streamcap.cameras.calibration import load_calibration
from streamcap.io.openpose import read_openpose_folder
from streamcap.tracking import CONFIRMED, Tracker


def _frames_with_images(root):
    trial = root / "single_person_balancing"
    rig = load_calibration(root / "calibration" / "Calib_qualisys.toml")
    seq = read_openpose_folder(trial / "pose", rig, layout="body25b")
    videos = sorted((trial / "videos").glob("cam0*.mp4"))
    if len(videos) != len(rig):
        pytest.skip(f"expected {len(rig)} videos in {trial / 'videos'}, found {len(videos)}")
    caps = {cam.name: cv2.VideoCapture(str(v)) for cam, v in zip(rig.cameras, videos)}
    for cap, v in zip(caps.values(), videos):
        if not cap.isOpened():
            pytest.skip(f"OpenCV cannot decode {v}")
    try:
        for frame in seq:
            images = {}
            for name, cap in caps.items():
                ok, img = cap.read()
                if not ok:
                    raise AssertionError(f"video of {name} ended before frame {frame.index}")
                images[name] = img
            frame.images = images
            yield rig, frame
    finally:
        for cap in caps.values():
            cap.release()


def test_pose2sim_subject_and_bystander_are_two_people(pose2sim_dir):
    """The subject (all four views) keeps one id; the real bystander, consistently seen by cam_01 and
    cam_02 only, is a person too (two views with consistent geometry are enough) and never owns a
    detection of the subject."""
    tracker = None
    subject_ids, bystander_ids, frames = [], [], 0
    extractor = PartColorHistogram()
    separation = []
    for rig, frame in _frames_with_images(pose2sim_dir):
        tracker = tracker or Tracker(rig)
        result = tracker.step(frame)
        frames += 1
        observed = sorted(result.observed, key=lambda p: -p.num_views)
        assert 1 <= len(observed) <= 2, f"frame {frame.index}: {len(observed)} people observed"
        subject = observed[0]
        subject_ids.append(subject.track_id)
        assert subject.num_views == 4  # the subject is seen, and owned, in all four views
        others = [(c, i) for c in ("cam_01", "cam_02") for i in range(len(frame.views[c])) if i != subject.detections[c]]
        if len(observed) == 2:
            bystander = observed[1]
            bystander_ids.append(bystander.track_id)
            assert set(bystander.detections) == {"cam_01", "cam_02"}
            assert {(c, i) for c, i in bystander.detections.items()} <= set(others)
        if frame.index % 20 == 0 and others:  # appearance: the subject resembles itself across views more than the bystander
            subj = np.stack([extractor(frame.images[c], frame.views[c][i].keypoints[None])[0] for c, i in subject.detections.items()])
            other = np.stack([extractor(frame.images[c], frame.views[c][i].keypoints[None])[0] for c, i in others])
            d_self = part_distance(subj, subj, extractor.part_size)[np.triu_indices(len(subj), 1)]
            d_other = part_distance(subj, other, extractor.part_size)
            separation.append(np.nanmax(d_self) < np.nanmin(d_other))
    assert frames == 100
    assert len(set(subject_ids)) == 1 and tracker.tracks[0].status == CONFIRMED
    assert len(bystander_ids) >= 80, f"bystander observed in {len(bystander_ids)} of 100 frames"
    assert subject_ids[0] not in bystander_ids and len(set(bystander_ids)) <= 2
    assert np.mean(separation) >= 0.8, separation
