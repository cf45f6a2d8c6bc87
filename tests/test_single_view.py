"""People seen by one camera only (streamcap.tracking.single_view): the depth recovered from the
floor or the body's size on a known synthetic person, what is refused, and on real ground truth
(Panoptic pizza1 at 3 views, skipped without ../shared) the people captured, flagged and placed
within the measured bound through the CLI's pipeline."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import load_tool, ring_rig, shared_path
from streamcap.keypoints import evidence as ev
from streamcap.keypoints.wholebody135 import NUM_KEYPOINTS
from streamcap.results import FitStatus
from streamcap.tracking.single_view import MIRROR, SingleViewConfig, explained_by, lift_single_view

# a standing adult, BODY_25 0-14: (the subject's left, forward, height) m; trunk (neck to mid hip) 0.53 m
BODY = np.array([
    (0.0, 0.10, 1.52), (0.0, 0.0, 1.36), (-0.18, 0.0, 1.34), (-0.22, 0.0, 1.06), (-0.24, 0.05, 0.82),
    (0.18, 0.0, 1.34), (0.22, 0.0, 1.06), (0.24, 0.05, 0.82), (0.0, 0.0, 0.83), (-0.10, 0.0, 0.83),
    (-0.11, 0.02, 0.46), (-0.12, 0.0, 0.10), (0.10, 0.0, 0.83), (0.11, 0.02, 0.46), (0.12, 0.0, 0.10)])
MIN_CONFIDENCE = 0.2


def _person(position, facing, scale=1.0):
    """(25, 3) world BODY_25 (NaN 15-24) of BODY at position (x, y) on the floor, facing the direction
    `facing` (rad about Z), scaled about its feet."""
    forward = np.array([np.cos(facing), np.sin(facing), 0.0])
    left = np.array([-forward[1], forward[0], 0.0])
    out = np.full((25, 3), np.nan)
    out[:15] = np.array([*position, 0.0]) + scale * (BODY[:, :1] * left + BODY[:, 1:2] * forward + BODY[:, 2:] * [0, 0, 1])
    return out


def _detection(camera, world, drop=()):
    """(NUM_KEYPOINTS, 3) px + confidence 0.9 of the finite joints, 0 for `drop` and the rest."""
    kp = np.zeros((NUM_KEYPOINTS, 3))
    seen = np.isfinite(world[:, 0])
    kp[:25][seen, :2] = camera.project(world[seen])
    kp[:25][seen, 2] = 0.9
    kp[list(drop), 2] = 0.0
    return kp


@pytest.mark.parametrize("facing_camera", [True, False])
@pytest.mark.parametrize("cue, drop", [("floor", ()), ("trunk", (11, 14))])
def test_one_view_recovers_the_depth(cue, drop, facing_camera):
    camera = ring_rig(1)[0]  # 4.5 m from the centre, 2 m up, looking at (0, 0, 1)
    to_camera = np.arctan2(camera.center[1] - (-0.2), camera.center[0] - 0.3)
    truth = _person((0.3, -0.2), to_camera if facing_camera else to_camera + np.pi / 2)
    points, used = lift_single_view(camera, _detection(camera, truth, drop), MIN_CONFIDENCE, SingleViewConfig())
    assert used == cue
    placed = np.isfinite(points[:25, 0])
    assert placed[:15].sum() == 15 - len(drop) and not placed[15:].any()
    err = np.linalg.norm(points[:15] - truth[:15], axis=1)
    # the body's centre line lies on the plane the keypoints are placed on: exact up to rounding
    assert err[[1, 8]].max() < 0.01, err[[1, 8]]
    # the rest is off by its own depth relief, which one view cannot see (0.10 m facing the camera,
    # 0.24 m side on), a little more along a ray that looks down on it
    relief = 0.10 if facing_camera else 0.24
    assert np.nanmax(err) < 1.25 * relief and np.nanmean(err) < 0.6 * relief, np.round(err, 3)
    # every keypoint stays on its ray: the placed body reprojects onto the detection
    uv = camera.project(points[:15][placed[:15]])
    np.testing.assert_allclose(uv, camera.project(truth[:15][placed[:15]]), atol=1e-6)


def test_one_view_refuses_what_it_cannot_place():
    camera = ring_rig(1)[0]
    config = SingleViewConfig()
    truth = _person((0.3, -0.2), 0.0)
    # too few joints (a partial false detection), no torso
    points, why = lift_single_view(camera, _detection(camera, truth, drop=range(6, 15)), MIN_CONFIDENCE, config)
    assert points is None and why == "too few joints"
    points, why = lift_single_view(camera, _detection(camera, truth, drop=(1, 2, 5)), MIN_CONFIDENCE, config)
    assert points is None and why == "no torso"
    # the floor and the body's size disagree: a person 0.6 times an adult's size (a child, a poster)
    points, why = lift_single_view(camera, _detection(camera, _person((0.3, -0.2), 0.0, scale=0.6)), MIN_CONFIDENCE, config)
    assert points is None and why == "floor and body size disagree"
    # a body floating 1 m above the floor, no feet seen: its hips are too high for a person
    floating = truth + [0.0, 0.0, 1.0]
    points, why = lift_single_view(camera, _detection(camera, floating, drop=(11, 14)), MIN_CONFIDENCE, config)
    assert points is None and why == "hips at an implausible height"


def test_a_captured_persons_reprojection_explains_its_split_or_swapped_detection():
    camera = ring_rig(1)[0]
    person = _person((0.3, -0.2), 0.4)
    projected = camera.project(person)[None]  # (1, 25, 2) the captured person in this view
    kp = _detection(camera, person)[:25]
    confident = kp[:, 2] > MIN_CONFIDENCE
    assert explained_by(kp, confident, projected, 0.5, 0.1)
    swapped = kp[MIRROR]  # a left/right-swapped detection of the same person
    assert explained_by(swapped, swapped[:, 2] > MIN_CONFIDENCE, projected, 0.5, 0.1)
    upper = kp.copy()
    upper[8:, 2] = 0.0  # the upper half of a split skeleton
    assert explained_by(upper, upper[:, 2] > MIN_CONFIDENCE, projected, 0.5, 0.1)
    other = _detection(camera, _person((-0.7, 0.4), 0.4))[:25]  # someone a metre away
    assert not explained_by(other, other[:, 2] > MIN_CONFIDENCE, projected, 0.5, 0.1)


def test_people_one_camera_sees_are_captured_on_real_data(tmp_path):
    """Panoptic pizza1 (real GT), 3 views, snapshot mode, the CLI's pipeline: people seen by one
    camera come out with status single_view and evidence SINGLE_VIEW only (never 'measured'),
    within the error measured for them (median 0.18 m, 9 in 10 under 0.43 m), and recall reaches
    0.95 with precision >= 0.95; the measured joints' MPJPE is the same as without them."""
    root = shared_path("panoptic-pizza1-dev")
    bench = load_tool("bench_realdata")
    gt = bench.read_pizza_gt(root / "gt.jsonl")
    flags = ["--source", f"openpose:{root / 'openpose'}", "--calibration", str(root / "calibration" / "Calib.toml"),
             "--cameras", "00_06,00_12,00_23", "--independent-frames", "--no-fit"]
    statuses: dict[tuple[int, int], str] = {}

    def on_frame(result, metrics) -> None:
        for p in result.people:
            statuses[(result.frame.index, p.track_id)] = FitStatus(p.status)

    scores, preds = {}, {}
    for on in (True, False):
        out = tmp_path / f"{on}.jsonl"
        bench.run_flags(flags + ["--set", f"tracking.single_view.enabled={str(on).lower()}"], out, on_frame=on_frame if on else None)
        preds[on] = bench.read_jsonl(out)
        scores[on] = bench.score_snapshot_frames(preds[on], gt)
    singles = []
    for f, people in preds[True].items():
        for p in people:
            letters = set(p["evidence"]) - {"-"}
            if statuses[(f, p["id"])] == FitStatus.SINGLE_VIEW:
                assert letters == {"s"}, letters
                errors = [np.nanmean(np.linalg.norm(p["joints"][:15] - g[:15], axis=1)) for g in gt[f]]
                singles.append(min(errors))
            else:
                assert "s" not in letters
    singles = np.array(singles)
    assert len(singles) >= 30, len(singles)
    assert np.median(singles) < 0.25 and np.percentile(singles, 90) < 0.5, np.percentile(singles, [50, 90])
    with_, without = scores[True], scores[False]
    assert with_["recall"] >= 0.95 and with_["precision"] >= 0.95 and without["recall"] < 0.95, (with_, without)
    assert with_["mpjpe_measured_mm"] == pytest.approx(without["mpjpe_measured_mm"], abs=0.05)


def test_a_fitted_run_passes_single_view_people_through(tmp_path):
    """The fit stage publishes a single-view person as placed (status single_view, no SMPL-X
    parameters), and its fitted people carry no SINGLE_VIEW keypoint."""
    root = shared_path("panoptic-pizza1-dev")
    bench = load_tool("bench_realdata")
    flags = ["--source", f"openpose:{root / 'openpose'}", "--calibration", str(root / "calibration" / "Calib.toml"),
             "--cameras", "00_06,00_12,00_23", "--independent-frames", "--max-frames", "6"]
    people = []
    bench.run_flags(flags, tmp_path / "fit.jsonl", on_frame=lambda result, metrics: people.extend(result.people))
    single = [p for p in people if p.status == FitStatus.SINGLE_VIEW]
    assert single and len(single) < len(people)
    for p in people:
        if p.status == FitStatus.SINGLE_VIEW:
            assert not p.params and set(np.unique(p.keypoint_evidence)) <= {ev.SINGLE_VIEW, ev.MISSING}
            assert len(p.detections) == 1
        else:
            assert ev.SINGLE_VIEW not in p.keypoint_evidence
