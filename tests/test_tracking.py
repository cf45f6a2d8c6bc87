"""Tracker behaviour on hand-built multi-view scenes: identities through occlusion, drop-outs, false positives."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import ring_rig
from streamcap.cameras import Rig
from streamcap.frames import Detection2D, MultiViewFrame
from streamcap.keypoints.wholebody135 import NUM_KEYPOINTS
from streamcap.keypoints import evidence as ev
from streamcap.tracking import CONFIRMED, Tracker, TrackerConfig, bone_lengths

# A standing BODY_25 skeleton (m), facing +x, feet at z = 0, for a 1.75 m person.
TEMPLATE = np.array([
    [0.08, 0.00, 1.62], [0.00, 0.00, 1.45], [0.00, -0.19, 1.43], [0.00, -0.24, 1.15], [0.05, -0.25, 0.90],
    [0.00, 0.19, 1.43], [0.00, 0.24, 1.15], [0.05, 0.25, 0.90], [0.00, 0.00, 0.95], [0.00, -0.10, 0.93],
    [0.02, -0.11, 0.50], [0.00, -0.11, 0.08], [0.00, 0.10, 0.93], [0.02, 0.11, 0.50], [0.00, 0.11, 0.08],
    [0.09, -0.04, 1.66], [0.09, 0.04, 1.66], [0.02, -0.08, 1.63], [0.02, 0.08, 1.63], [0.14, 0.13, 0.01],
    [0.12, 0.16, 0.01], [-0.05, 0.11, 0.02], [0.14, -0.13, 0.01], [0.12, -0.16, 0.01], [-0.05, -0.11, 0.02],
])
FPS = 30.0




def person(position: np.ndarray, scale: float = 1.0, heading: float = 0.0) -> np.ndarray:
    """(25, 3) skeleton scaled by scale, turned by heading (rad) about z, feet at position (x, y)."""
    c, s = np.cos(heading), np.sin(heading)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return TEMPLATE * scale @ Rz.T + np.array([position[0], position[1], 0.0])


def render(rig: Rig, index: int, people: list[np.ndarray], rng: np.random.Generator, hidden: dict[int, set[str]] | None = None,
           descriptors: list[np.ndarray] | None = None, noise_px: float = 1.0) -> MultiViewFrame:
    """Project people (25, 3) into every view as shuffled Detection2D (no identity leaks via order)."""
    views = {}
    for cam in rig.cameras:
        dets = []
        for k, joints in enumerate(people):
            if hidden and cam.name in hidden.get(k, set()):
                continue
            kp = np.zeros((NUM_KEYPOINTS, 3))
            kp[:25, :2] = cam.project(joints) + rng.normal(0, noise_px, (25, 2))
            kp[:25, 2] = 0.9
            dets.append(Detection2D(kp, descriptor=None if descriptors is None else descriptors[k]))
        order = rng.permutation(len(dets))
        views[cam.name] = [dets[i] for i in order]
    return MultiViewFrame(index=index, timestamp_ns=int(round(index / FPS * 1e9)), views=views)


def id_of(result, cam: str, frame: MultiViewFrame, joints: np.ndarray, rig: Rig) -> int | None:
    """Track id owning the detection of `joints` in view `cam` (matched by pixel position), if any."""
    uv = rig[cam].project(joints)
    best = min(range(len(frame.views[cam])), key=lambda i: np.abs(frame.views[cam][i].keypoints[:25, :2] - uv).mean())
    for p in result.people:
        if p.detections.get(cam) == best:
            return p.track_id
    return None


def nearest_track(result, joints: np.ndarray, max_error: float = 0.1) -> int | None:
    """Observed track whose triangulated body is within max_error (m, mean) of joints."""
    best, best_err = None, max_error
    for p in result.observed:
        err = np.nanmean(np.linalg.norm(p.keypoints3d[:25, :3] - joints, axis=-1))
        if err < best_err:
            best, best_err = p.track_id, err
    return best


def test_two_people_swapping_behind_an_occluder_keep_their_ids(rng):
    rig = ring_rig(4)
    tracker = Tracker(rig)
    # A walks +x, B walks -x, 0.5 m apart in y; both hidden from every view while they pass (frames 25-40)
    speed = 1.0
    ids = {0: [], 1: []}
    for f in range(70):
        t = f / FPS
        a = person(np.array([-1.2 + speed * t, -0.25]), scale=1.0)
        b = person(np.array([1.2 - speed * t, 0.25]), scale=0.9, heading=np.pi)
        hidden = {0: set(rig.names), 1: set(rig.names)} if 25 <= f < 40 else None
        r = tracker.step(render(rig, f, [a, b], rng, hidden))
        if hidden is None:
            ids[0].append(nearest_track(r, a))
            ids[1].append(nearest_track(r, b))
    assert None not in ids[0] + ids[1]
    assert len(set(ids[0])) == 1 and len(set(ids[1])) == 1, ids
    assert ids[0][0] != ids[1][0]
    # they did pass each other while hidden: each id now sits on the other side
    final_x = {p.track_id: np.nanmean(p.keypoints3d[:25, 0]) for p in r.observed}
    assert final_x[ids[0][0]] > 0.5 and final_x[ids[1][0]] < -0.5


@pytest.mark.parametrize("cue", ["shape", "appearance"])
def test_swap_while_hidden_is_resolved_by_shape_or_appearance(rng, cue):
    """Two people stand, vanish, and reappear having exchanged places: position alone would swap ids.

    "shape": different heights, no descriptors; "appearance": same height, different descriptors.
    """
    rig = ring_rig(4)
    tracker = Tracker(rig)
    desc = None
    scales = (1.0, 0.85)
    if cue == "appearance":
        scales = (1.0, 1.0)
        desc = [np.zeros(48, np.float32), np.zeros(48, np.float32)]
        desc[0][:24] = np.sqrt(1 / 24)  # two different colour histograms
        desc[1][24:] = np.sqrt(1 / 24)
    pa, pb = np.array([-0.6, 0.0]), np.array([0.6, 0.0])
    for f in range(60):
        hidden = {0: set(rig.names), 1: set(rig.names)} if 20 <= f < 45 else None
        a_pos, b_pos = (pa, pb) if f < 20 else (pb, pa)
        a, b = person(a_pos, scale=scales[0]), person(b_pos, scale=scales[1])
        r = tracker.step(render(rig, f, [a, b], rng, hidden, descriptors=desc))
        if f == 19:
            before = {0: nearest_track(r, a), 1: nearest_track(r, b)}
    after = {0: nearest_track(r, a), 1: nearest_track(r, b)}
    assert None not in before.values() and before == after, (before, after)


def test_person_seen_in_one_view_only_is_not_triangulated(rng):
    rig = ring_rig(4)
    tracker = Tracker(rig)
    for f in range(12):
        a = person(np.array([0.0, 0.0]))
        lone = person(np.array([1.0, 1.0]), scale=0.95)
        r = tracker.step(render(rig, f, [a, lone], rng, hidden={1: {"cam1", "cam2", "cam3"}}))
        assert len(r.people) == 1 and r.people[0].num_views == 4
        assert nearest_track(r, lone, max_error=0.5) is None
        lone_index = 1 - r.people[0].detections["cam0"]
        assert r.unassigned == [("cam0", lone_index)]


def test_false_positive_in_one_view_creates_no_person(rng):
    rig = ring_rig(5)
    tracker = Tracker(rig)
    for f in range(20):
        frame = render(rig, f, [person(np.array([0.3, -0.2])), person(np.array([-0.5, 0.6]), 0.9)], rng)
        fp = np.zeros((NUM_KEYPOINTS, 3))
        fp[:8, :2] = rng.uniform([100, 100], [1100, 800], (8, 2))  # a partial skeleton of random joints
        fp[:8, 2] = 0.6
        frame.views["cam3"].append(Detection2D(fp))
        r = tracker.step(frame)
        assert len(r.people) == 2
        assert ("cam3", len(frame.views["cam3"]) - 1) in r.unassigned
    assert {p.status for p in r.people} == {CONFIRMED}


def test_camera_dropping_out_for_30_frames_changes_no_id(rng):
    rig = ring_rig(5)
    tracker = Tracker(rig)
    history = []
    for f in range(80):
        t = f / FPS
        people = [person(np.array([0.8 * np.cos(t), 0.8 * np.sin(t)]), 1.0, t + np.pi / 2),
                  person(np.array([-0.7, 0.5 - 0.3 * t]), 0.9),
                  person(np.array([0.2 - 0.2 * t, -0.9]), 1.05)]
        frame = render(rig, f, people, rng)
        if 30 <= f < 60:
            del frame.views["cam2"]  # the camera delivers nothing
        r = tracker.step(frame)
        history.append([nearest_track(r, p) for p in people])
        if 30 <= f < 60:
            assert all("cam2" not in p.detections for p in r.people)
    settled = history[3:]
    for k in range(3):
        assert len({h[k] for h in settled}) == 1, [h[k] for h in settled]
    assert len({settled[0][k] for k in range(3)}) == 3


def test_tracker_state_exposes_warm_start_data(rng):
    rig = ring_rig(3)
    tracker = Tracker(rig)
    for f in range(10):
        r = tracker.step(render(rig, f, [person(np.array([0.1 * f / FPS * 30, 0.0]), 0.9)], rng))
    p = r.people[0]
    true_bones = bone_lengths(person(np.zeros(2), 0.9))
    np.testing.assert_allclose(p.bone_lengths, true_bones, rtol=0.05)
    np.testing.assert_allclose(p.root_velocity[:2], [3.0, 0.0], atol=0.4)
    assert p.keypoints3d.shape == (NUM_KEYPOINTS, 4) and np.isnan(p.keypoints3d[30, 0]) and p.keypoints3d[30, 3] == 0


def test_config_rejects_unknown_matching():
    from streamcap.association import AssociationConfig
    with pytest.raises(ValueError, match="matching"):
        AssociationConfig(matching="greedy")


def test_a_person_three_cameras_see_is_output_from_its_first_frame_two_cameras_from_its_second(rng):
    rig = ring_rig(4)
    tracker = Tracker(rig)
    seen_by_two = {0: {"cam2", "cam3"}}
    first = tracker.step(render(rig, 0, [person((0.5, 0.0)), person((-0.8, 0.4))], rng, hidden=seen_by_two))
    status = {len(p.detections): p.status for p in first.people}
    assert status == {2: "tentative", 4: CONFIRMED}
    second = tracker.step(render(rig, 1, [person((0.5, 0.0)), person((-0.8, 0.4))], rng, hidden=seen_by_two))
    assert [p.status for p in second.people] == [CONFIRMED, CONFIRMED]


def test_evidence_and_inlier_views_of_a_tracked_person(rng):
    rig = ring_rig(4)
    tracker = Tracker(rig)
    walker = [person((0.01 * f, 0.0)) for f in range(4)]
    for f in range(3):
        res = tracker.step(render(rig, f, [walker[f]], rng))
    p = res.people[0]
    assert (p.keypoint_evidence[:25] == ev.MEASURED).all() and (p.keypoint_evidence[25:] == ev.MISSING).all()
    assert p.inlier_views.shape == (4, NUM_KEYPOINTS) and p.inlier_views[:, :25].all() and not p.inlier_views[:, 25:].any()
    # the left wrist vanishes from every view: filled from the track, and it says so
    frame = render(rig, 3, [walker[3]], rng)
    for dets in frame.views.values():
        dets[0].keypoints[7] = 0.0
    p = tracker.step(frame).people[0]
    assert p.keypoint_evidence[7] == ev.PREDICTED and np.isfinite(p.keypoints3d[7, :3]).all()
    assert p.keypoints3d[7, 3] == pytest.approx(0.5 * 0.9 * 1.0, abs=0.05) and not p.inlier_views[:, 7].any()


def test_a_joint_of_two_views_taken_from_another_limb_is_dropped(rng):
    """Two views only: a wrong right ankle in one of them cannot be outvoted. Off its epipolar line,
    the two-view gate drops it; on it (a consistent but wrong point along the other camera's ray),
    its shin, far longer than the left one, gives it away."""
    rig = ring_rig(2)
    body = person((0.0, 0.0))
    centre1 = -rig["cam1"].R.T @ rig["cam1"].t
    along_ray = body[11] + 0.6 * (body[11] - centre1) / np.linalg.norm(body[11] - centre1)
    for wrong, rule in ((body[11] + np.array([0.0, -0.1, 0.45]), "two_view_outlier_px"), (along_ray, "max_limb_asymmetry")):
        for config in (TrackerConfig(), TrackerConfig(**{rule: 1e9})):
            frame = render(rig, 0, [body], rng, noise_px=0.3)
            frame.views["cam0"][0].keypoints[11, :2] = rig["cam0"].project(wrong[None])[0]
            p = Tracker(rig, config).step(frame).people[0]
            dropped = not np.isfinite(p.keypoints3d[11, 0])
            assert dropped == (config == TrackerConfig()), (rule, config)
            assert np.isfinite(p.keypoints3d[14, 0])  # the other ankle stays
            if dropped:
                assert p.keypoint_evidence[11] == ev.MISSING


def test_independent_frames_keep_no_state(rng):
    rig = ring_rig(4)
    tracker = Tracker(rig, TrackerConfig(independent_frames=True))
    for f in range(3):
        # two people who swap places every frame: snapshots, not a video
        people = [person((0.6, 0.0)), person((-0.6, 0.3))][:: 1 if f % 2 == 0 else -1]
        res = tracker.step(render(rig, f, people, rng))
        assert sorted(p.track_id for p in res.people) == [0, 1]
        assert all(p.status == CONFIRMED for p in res.people)
    # a missing joint is never filled from another frame
    frame = render(rig, 3, [person((0.6, 0.0))], rng)
    for dets in frame.views.values():
        dets[0].keypoints[7] = 0.0
    p = tracker.step(frame).people[0]
    assert p.keypoint_evidence[7] == ev.MISSING and not np.isfinite(p.keypoints3d[7, 0])
