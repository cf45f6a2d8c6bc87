"""Tracker on the synthetic studio's close-interaction scenes (realistic detector: noise, outliers,
left/right swaps, misses, false positives), scored against the studio's detection labels."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from streamcap import studio
from streamcap.tracking import Tracker


@pytest.mark.parametrize("preset", ["hug", "crossing"])
def test_close_interaction_keeps_identities_and_groups_correctly(preset):
    capture = studio.render_scene(preset, num_people=2, num_views=4, num_frames=60, seed=3)
    tracker = Tracker(capture.rig)
    owner_history = {pid: [] for pid in range(capture.num_people)}
    wrong = total = 0
    errors = []
    for frame, truth in zip(capture.frames, capture.truth):
        result = tracker.step(frame)
        for p in result.people:
            labels = [truth.labels[c][i] for c, i in p.detections.items()]
            majority, count = Counter(labels).most_common(1)[0]
            wrong += len(labels) - count + (count if majority < 0 else 0)
            total += len(labels)
            if majority >= 0 and p.observed:
                owner_history[majority].append(p.track_id)
                gt = truth.people[majority].keypoints3d[:25]
                ok = (gt[:, 3] > 0) & (p.keypoints3d[:25, 3] > 0)
                errors.append(np.linalg.norm(p.keypoints3d[:25][ok, :3] - gt[ok, :3], axis=-1).mean())
    for pid, ids in owner_history.items():
        assert len(ids) >= 54, f"person {pid} triangulated in only {len(ids)} of 60 frames"
        assert len(set(ids)) == 1, f"person {pid} changed track id: {sorted(set(ids))}"
    assert owner_history[0][0] != owner_history[1][0]
    assert wrong / total < 0.01  # detections given to the wrong person, or false positives owned
    assert np.mean(errors) < 0.05  # m, triangulated BODY_25 against the truth
