"""Cross-view choice of candidate peaks (streamcap.tracking.candidates, the tracker's second pass):
the kernel on hand-made numbers, the tracker on a synthetic capture, and the real Shelf data."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conftest import load_tool, shared_path
from engine_scene import capture, people_at
from streamcap.engine.limits import InputLimits, cap_frame
from streamcap.frames import KeypointCandidates
from streamcap.io.sources import only_views
from streamcap.io.fourdassoc import load_fourdassoc_dataset
from streamcap.keypoints.evidence import MEASURED, PREDICTED
from streamcap.tracking import Tracker, TrackerConfig
from streamcap.tracking.candidates import choose_peaks, stack_candidates

K = 25


def _choose(uv, owner, xy, start, gate):
    choice = np.empty(uv.shape[:3], dtype=np.int64)
    choose_peaks(np.asarray(uv, dtype=np.float64), np.asarray(owner, dtype=np.int64), np.asarray(xy, dtype=np.float64),
                 np.asarray(start, dtype=np.int64), float(gate), choice)
    return choice


def test_choose_peaks_nearest_pairs_first_one_to_one_gated_and_owned():
    # one view; keypoint 3 has peaks 0..3, keypoint 4 has peak 4; every other keypoint none
    xy = np.array([[100, 100, .9], [104, 100, .8], [300, 300, .9], [150, 150, .7], [500, 500, .9]])
    start = np.zeros((1, K + 1), dtype=np.int64)
    start[0, 4:] = 4  # keypoint 3: rows 0..3
    start[0, 5:] = 5  # keypoint 4: row 4
    owner = np.array([-1, -1, 1, -1, -1])  # peak 2 belongs to person 1's detection
    uv = np.full((3, 1, K, 2), np.nan)
    uv[0, 0, 3] = (101, 100)  # 1 px from peak 0, 3 px from peak 1
    uv[1, 0, 3] = (103, 100)  # 1 px from peak 1, 3 px from peak 0
    uv[2, 0, 3] = (299, 300)  # 1 px from peak 2, which person 1 owns
    uv[0, 0, 4] = (520, 500)  # 20 px from peak 4: beyond the gate
    uv[1, 0, 4] = (505, 500)  # 5 px
    c = _choose(uv, owner, xy, start, gate=10.0)
    assert c[0, 0, 3] == 0 and c[1, 0, 3] == 1  # each takes its nearest, one peak each
    assert c[2, 0, 3] == -1  # another person's peak is not for it
    assert c[0, 0, 4] == -1 and c[1, 0, 4] == 4
    assert (np.delete(c, [3, 4], axis=2) == -1).all()  # NaN projections choose nothing

    # two people nearest the same single peak: the nearer wins, the other gets none
    uv2 = np.full((2, 1, K, 2), np.nan)
    uv2[0, 0, 4] = (506, 500)
    uv2[1, 0, 4] = (502, 500)
    c2 = _choose(uv2, owner, xy, start, gate=10.0)
    assert c2[1, 0, 4] == 4 and c2[0, 0, 4] == -1
    # its owner keeps an owned peak even when another person is nearer
    owner2 = owner.copy()
    owner2[4] = 0
    c3 = _choose(uv2, owner2, xy, start, gate=10.0)
    assert c3[0, 0, 4] == 4 and c3[1, 0, 4] == -1


def test_stack_candidates_rows_per_view_and_keypoint():
    a = KeypointCandidates(np.array([0, 0, 3, 30]), np.array([[1, 1, .5], [2, 2, .5], [3, 3, .5], [4, 4, .5]]),
                           np.array([0, -1, 1, 0]))
    b = KeypointCandidates(np.array([2]), np.array([[9, 9, .9]]), np.array([-1]))
    xy, det, start = stack_candidates({"A": a, "C": b}, ["A", "B", "C"], K)
    assert xy.shape == (4, 3) and det.tolist() == [0, -1, 1, -1]  # keypoint 30 (a hand point) is left out
    assert start[0, :5].tolist() == [0, 2, 2, 2, 3] and start[0, K] == 3
    assert (start[1] == 3).all()  # view B: none
    assert start[2, 2] == 3 and start[2, 3] == 4 and xy[3, 0] == 9


@pytest.mark.parametrize("bad, match", [
    (dict(keypoint=[3, 1]), "ascending"),
    (dict(keypoint=[0, 135]), "ascending"),
    (dict(detection=[0]), "one row per peak"),
    (dict(xy_score=[[np.nan, 0, 1], [0, 0, 1]]), "finite"),
    (dict(xy_score=[[0, 0, -1], [0, 0, 1]]), "scores >= 0"),
])
def test_keypoint_candidates_reject_malformed_input(bad, match):
    fields = dict(keypoint=[0, 1], xy_score=[[0, 0, 1], [0, 0, 1]], detection=[-1, 0]) | bad
    with pytest.raises(ValueError, match=match):
        KeypointCandidates(**fields)


def _with_candidates(frame, extra: dict[str, list[tuple[int, float, float]]]):
    """The frame's detections' body keypoints as owned peaks, plus `extra` free peaks per camera."""
    cands = {}
    for cam, dets in frame.views.items():
        rows = [(j, *d.keypoints[j], i) for i, d in enumerate(dets) for j in range(K) if d.keypoints[j, 2] > 0]
        rows += [(j, x, y, 0.8, -1) for j, x, y in extra.get(cam, [])]
        rows.sort(key=lambda r: r[0])
        cands[cam] = KeypointCandidates(np.array([r[0] for r in rows]), np.array([r[1:4] for r in rows]),
                                        np.array([r[4] for r in rows]))
    return dataclasses.replace(frame, candidates=cands)


def test_tracker_takes_a_free_peak_the_per_view_assembly_left_out():
    """Person 0's left wrist is missing from its detections in 4 of 6 views (2 remain), while each of
    those views holds the true peak unassigned (and a distractor far off): the second pass gives it all
    6 views; a frame without candidates is left as it was."""
    rig, frames = capture(num_frames=3, num_views=6, seed=3)
    wrist = 7
    truth = people_at(2)[0][wrist]
    frame = frames[2]
    extra, views = {}, {}
    for v, cam in enumerate(rig.names):
        dets = list(frame.views[cam])
        i = min(range(len(dets)), key=lambda i: np.linalg.norm(dets[i].keypoints[8, :2] - cam_uv(rig, v, people_at(2)[0][8])))
        if v < 4:
            kp = dets[i].keypoints.copy()
            extra[cam] = [(wrist, *kp[wrist, :2]), (wrist, kp[wrist, 0] + 200.0, kp[wrist, 1])]
            kp[wrist] = 0.0
            dets[i] = dataclasses.replace(dets[i], keypoints=kp)
        views[cam] = dets
    frame = dataclasses.replace(frame, views=views)

    def run(f):
        tracker = Tracker(rig, TrackerConfig())
        for g in frames[:2]:
            tracker.step(g)
        return tracker.step(f)

    def person0(result):
        return min(result.observed, key=lambda p: np.linalg.norm(p.keypoints3d[8, :3] - people_at(2)[0][8]))

    plain = person0(run(frame))
    assert plain.inlier_views[:, wrist].sum() == 2
    for cam, i in plain.detections.items():  # no candidates: the detections' keypoints, unchanged
        np.testing.assert_array_equal(plain.keypoints2d[rig.names.index(cam)], frame.views[cam][i].keypoints)
    chosen = person0(run(_with_candidates(frame, extra)))
    assert chosen.inlier_views[:, wrist].sum() == 6
    for v, cam in enumerate(rig.names[:4]):
        np.testing.assert_allclose(chosen.keypoints2d[v, wrist, :2], extra[cam][0][1:])  # the true peak, not the distractor
    assert np.linalg.norm(chosen.keypoints3d[wrist, :3] - truth) <= np.linalg.norm(plain.keypoints3d[wrist, :3] - truth) + 1e-3


def test_tracker_looks_for_a_joint_no_detection_has_at_the_tracks_prediction():
    """Person 0's left wrist is in none of its detections this frame; 3 views hold its true peak
    unassigned. The track saw the wrist on the frames before, so the pass looks for it at the
    prediction and triangulates it from those peaks (measured), where without candidates it is only
    filled from the prediction."""
    rig, frames = capture(num_frames=3, num_views=6, seed=4)
    wrist = 7
    truth = people_at(2)[0]
    extra, views = {}, {}
    for v, cam in enumerate(rig.names):
        dets = list(frames[2].views[cam])
        i = min(range(len(dets)), key=lambda i: np.linalg.norm(dets[i].keypoints[8, :2] - cam_uv(rig, v, truth[8])))
        kp = dets[i].keypoints.copy()
        if v < 3:
            extra[cam] = [(wrist, *kp[wrist, :2])]
        kp[wrist] = 0.0
        dets[i] = dataclasses.replace(dets[i], keypoints=kp)
        views[cam] = dets
    frame = dataclasses.replace(frames[2], views=views)

    def person0(f):
        tracker = Tracker(rig, TrackerConfig())
        for g in frames[:2]:
            tracker.step(g)
        return min(tracker.step(f).observed, key=lambda p: np.linalg.norm(p.keypoints3d[8, :3] - truth[8]))

    plain, chosen = person0(frame), person0(_with_candidates(frame, extra))
    assert plain.inlier_views[:, wrist].sum() == 0 and plain.keypoint_evidence[wrist] == PREDICTED
    assert chosen.inlier_views[:3, wrist].all() and chosen.inlier_views[3:, wrist].sum() == 0
    assert chosen.keypoint_evidence[wrist] == MEASURED
    assert np.linalg.norm(chosen.keypoints3d[wrist, :3] - truth[wrist]) < 0.01


def cam_uv(rig, v, X):
    return rig.cameras[v].project(np.asarray(X)[None])[0]


def test_real_shelf_second_pass_moves_peaks_to_better_supported_ones_and_pcp_holds():
    """Shelf frames 250-300, tracked and triangulated with and without the candidate peaks: peaks are
    re-chosen on many frames, each re-chosen peak lies nearer the final joint's projection than the
    detection's own peak did (or the detection had none there), joints gain inlier views, and the
    reference scorer's PCP of actors 1-3 does not drop."""
    root = shared_path("shelf-4dassoc")
    ref_path = root.parents[1] / "bench" / "shelf_pcp.py"
    if not ref_path.exists():
        pytest.skip(f"reference scorer not found at {ref_path}")
    bench = load_tool("bench_realdata")
    reference = bench._load_module("shelf_pcp", ref_path)
    rig, seq = load_fourdassoc_dataset(root)
    names = rig.names
    span = range(250, 301)

    def run(with_candidates: bool):
        tracker = Tracker(rig, TrackerConfig())
        out = []
        for f in span:
            frame = seq[f] if with_candidates else dataclasses.replace(seq[f], candidates=None)
            out.append((frame, tracker.step(frame)))
        return out

    def pcp(results):
        _, gt = reference.parse_skel_file(str(root / "gt.txt"))
        pred = [[] for _ in gt]
        for frame, res in results:
            pred[frame.index] = [reference.body25_to_shelf(p.keypoints3d[:25, :3]) for p in res.confirmed]
        return reference.pcp([gt[f] if f in span else {} for f in range(len(gt))], pred)["average"]

    plain, chosen = run(False), run(True)
    frames_changed = nearer = farther = added = 0
    for frame, res in chosen:
        changed_here = False
        for p in res.observed:
            uv = rig.project(p.keypoints3d[:25, :3])  # (V, 25, 2)
            for v, cam in enumerate(names):
                i = p.detections.get(cam)
                own = frame.views[cam][i].keypoints[:25] if i is not None else np.zeros((25, 3))
                new = p.keypoints2d[v, :25]
                moved = (new[:, 2] > 0) & np.any(new != own, axis=-1) & np.isfinite(uv[v]).all(-1)
                for j in np.flatnonzero(moved):
                    changed_here = True
                    if own[j, 2] == 0:
                        added += 1
                    elif np.linalg.norm(new[j, :2] - uv[v, j]) <= np.linalg.norm(own[j, :2] - uv[v, j]):
                        nearer += 1
                    else:
                        farther += 1
        frames_changed += changed_here
    print(f"frames with re-chosen peaks {frames_changed}, added {added}, nearer {nearer}, farther {farther}, "
          f"PCP {pcp(plain):.2f} -> {pcp(chosen):.2f}")
    assert frames_changed >= 10, frames_changed
    assert added + nearer >= 20 and farther <= 0.1 * (added + nearer), (added, nearer, farther)

    def inlier_observations(results):
        return sum(int(p.inlier_views[:, :25].sum()) for _, res in results for p in res.observed)

    assert inlier_observations(chosen) > inlier_observations(plain)
    assert pcp(chosen) >= pcp(plain)


def test_shelf_candidates_are_every_peak_with_the_assembled_person_using_it(shelf_dir):
    rig, seq = load_fourdassoc_dataset(shelf_dir, cameras=["0", "3"])
    frame = seq[100]
    assert set(frame.candidates) == {"0", "3"}
    for cam, dets in frame.views.items():
        c = frame.candidates[cam]
        raw = seq.detections[cam][100]
        assert len(c.keypoint) == sum(len(j) for j in raw.joints)
        for i, d in enumerate(dets):  # each person's keypoints are exactly the peaks marked as its own
            mine = c.detection == i
            np.testing.assert_array_equal(d.keypoints[c.keypoint[mine]], c.xy_score[mine])
            assert mine.sum() == (d.keypoints[:25, 2] > 0).sum()


def test_a_view_left_out_for_a_cap_loses_its_candidates_too():
    rig, frames = capture(num_frames=1, num_views=3, seed=0)
    frame = _with_candidates(frames[0], {})
    capped = cap_frame(frame, InputLimits(max_people_per_view=64, max_detections_per_frame=4))
    kept = [c for c, d in capped.views.items() if d]
    assert len(kept) == 2 and set(capped.candidates) == set(kept)
    only = next(only_views([frame], rig.names[:1]))
    assert set(only.candidates) == {rig.names[0]}
