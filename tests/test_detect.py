"""The built-in detector: decode geometry (pure), and the models on real Pose2Sim frames vs OpenPose."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from streamcap.detect import blazepose as bp
from streamcap.detect.evaluate import body_distances, pair_people, pck
from streamcap.detect.models import ModelsMissing, model_path
from streamcap.io.openpose import parse_openpose_json
from streamcap.keypoints import wholebody135 as wb


def models_or_skip():
    try:
        model_path("pose_detection")
    except ModelsMissing as e:
        pytest.skip(str(e))


def demo_frame(pose2sim_dir, cam: str, index: int) -> np.ndarray:
    cap = cv2.VideoCapture(str(pose2sim_dir / "single_person_balancing" / "videos" / f"{cam}.mp4"))
    cap.set(cv2.CAP_PROP_POS_FRAMES, index)
    ok, image = cap.read()
    cap.release()
    assert ok
    return image


def test_ssd_anchors_match_the_models_outputs():
    pose = bp.ssd_anchors(bp.POSE_DETECTOR_ANCHORS)
    assert pose.shape == (2254, 2)  # the model's regressor rows
    assert bp.ssd_anchors(bp.AnchorSpec(192, (8, 16, 16, 16))).shape == (2016, 2)  # MediaPipe's palm detector layout
    # stride 8 first: 28 x 28 cells, two anchors per cell, row-major
    np.testing.assert_allclose(pose[0], pose[1])
    np.testing.assert_allclose(pose[0], [0.5 / 28, 0.5 / 28])
    np.testing.assert_allclose(pose[2], [1.5 / 28, 0.5 / 28])
    # the three stride-32 layers share one 7 x 7 grid with 6 anchors per cell
    np.testing.assert_allclose(pose[-6:], np.tile([6.5 / 7, 6.5 / 7], (6, 1)))


def test_decode_detections_places_box_and_keypoints_relative_to_anchor():
    anchors = np.array([[0.25, 0.5], [0.75, 0.5]])
    raw = np.zeros((2, 8))
    raw[1] = [22.4, -11.2, 44.8, 89.6, 0.0, 22.4, -22.4, 0.0]  # in 224-pixel input units
    boxes, kps, scores = bp.decode_detections(raw, np.array([-5.0, 3.0]), anchors, 224, 0.5)
    assert len(boxes) == 1 and scores[0] == pytest.approx(1 / (1 + math.exp(-3)))
    np.testing.assert_allclose(boxes[0], [0.85 - 0.1, 0.45 - 0.2, 0.85 + 0.1, 0.45 + 0.2])
    np.testing.assert_allclose(kps[0], [[0.75, 0.6], [0.65, 0.5]])
    empty = bp.decode_detections(raw, np.array([-5.0, -5.0]), anchors, 224, 0.5)
    assert empty[0].shape == (0, 4) and empty[1].shape == (0, 2, 2)


def test_weighted_nms_merges_overlaps_and_keeps_separate_people():
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [50, 50, 60, 60]], dtype=float)
    kps = boxes[:, None, :2].copy()
    out = bp.weighted_nms(boxes, kps, np.array([0.9, 0.3, 0.6]), 0.3, 6)
    assert [round(s, 2) for _, _, s in out] == [0.9, 0.6]
    np.testing.assert_allclose(out[0][0], [0.25, 0, 10.25, 10])  # score-weighted mean of the first two
    assert len(bp.weighted_nms(boxes, kps, np.array([0.9, 0.3, 0.6]), 0.3, 1)) == 1


def test_roi_crop_and_back_are_inverse_for_a_rotated_roi(rng):
    roi = bp.Roi(400.0, 300.0, 120.0, 80.0, rotation=0.7)
    a = bp.roi_affine(roi, 256)
    pts = rng.uniform(0, 1, size=(20, 2))
    image_pts = bp.roi_to_image(pts, roi)
    crop_pts = image_pts @ a[:, :2].T + a[:, 2]
    np.testing.assert_allclose(crop_pts / 256, pts, atol=1e-9)
    # the crop's corners are the ROI's corners: width along the rotation
    tl, tr = bp.roi_to_image(np.array([[0, 0], [1, 0]]), roi)
    assert np.linalg.norm(tr - tl) == pytest.approx(120.0)
    assert math.atan2(*(tr - tl)[::-1]) == pytest.approx(0.7)


def test_pose_roi_is_upright_for_standing_and_turned_for_lying_people():
    standing = bp.pose_roi(np.array([[100.0, 200.0], [100.0, 120.0]]))
    assert standing.rotation == pytest.approx(0.0) and standing.width == pytest.approx(2 * 80 * 1.25)
    assert (standing.cx, standing.cy) == (100.0, 200.0)
    lying = bp.pose_roi(np.array([[100.0, 200.0], [180.0, 200.0]]))  # head to the right
    assert lying.rotation == pytest.approx(math.pi / 2)
    # the crop's "up" (-v) points from the hip to the head
    _, v = lying.axes()
    np.testing.assert_allclose(-v / np.linalg.norm(v), [1.0, 0.0], atol=1e-12)


def test_tiles_cover_the_image():
    tiles = bp.tiles(1080, 1920, 720)
    assert bp.tiles(1080, 1920, 0) == [] and bp.tiles(640, 480, 800) == []
    xs = np.arange(0, 1080, 7)
    ys = np.arange(0, 1920, 7)
    covered = np.zeros((len(ys), len(xs)), bool)
    for t in tiles:
        assert t.width == 720
        covered |= (np.abs(ys[:, None] - t.cy) <= 360) & (np.abs(xs[None] - t.cx) <= 360)
    assert covered.all()


def test_blazepose_to_body25_maps_sides_midpoints_and_drops_outside_points():
    pts = np.zeros((33, 2))
    pts[11], pts[12] = [120, 100], [80, 100]  # left shoulder on the image right (facing the camera)
    pts[23], pts[24] = [115, 200], [85, 200]
    pts[31] = [500, 300]  # left foot index outside a 400 x 400 image
    conf = np.full(33, 0.9)
    conf[12] = 0.4
    body = bp.blazepose_to_body25(pts, conf, (400, 400))
    names = wb.BODY_25_NAMES
    np.testing.assert_allclose(body[names.index("neck")], [100, 100, 0.4])
    np.testing.assert_allclose(body[names.index("mid_hip")], [100, 200, 0.9])
    np.testing.assert_allclose(body[names.index("left_shoulder")], [120, 100, 0.9])
    assert body[names.index("left_big_toe")].tolist() == [0, 0, 0]
    assert body[names.index("left_small_toe")].tolist() == [0, 0, 0]


def test_pck_counts_hits_per_joint_and_ignores_missing():
    d = np.array([[1.0, np.nan], [30.0, 2.0]])
    np.testing.assert_allclose(pck(d, np.array([100.0, 100.0]), 0.1), [0.5, 1.0])


def test_detector_matches_openpose_on_real_frames(pose2sim_dir):
    """Real frames of the 4 demo views: the subject is found in each and agrees with OpenPose's
    BODY_25B points (PCK at 10 % of the box on at least 85 % of the joints)."""
    models_or_skip()
    from streamcap.detect.detector import DetectorConfig, WholeBodyDetector

    detector = WholeBodyDetector(DetectorConfig(hands=True, face=True))
    distances, sizes = [], []
    for cam in ("cam01", "cam02", "cam03", "cam04"):
        ours = detector.detect(demo_frame(pose2sim_dir, cam, 40))
        reference = parse_openpose_json(pose2sim_dir / "single_person_balancing" / "pose" / f"{cam}_json" / f"{cam}.0040.json",
                                        "body25b")
        pairs = pair_people(ours, reference)
        assert pairs, f"{cam}: the subject was not found"
        for i, j in pairs:
            d, size = body_distances(ours[i].keypoints, reference[j].keypoints)
            distances.append(d)
            sizes.append(size)
        subject = ours[pairs[0][0]]
        assert subject.bbox is not None and (subject.bbox[2:] > subject.bbox[:2]).all()
        assert subject.keypoints[wb.LEFT_HAND][:, 2].max() > 0 or subject.keypoints[wb.RIGHT_HAND][:, 2].max() > 0
    d, s = np.array(distances), np.array(sizes)
    hits = (d <= 0.1 * s[:, None])[~np.isnan(d)]
    assert hits.mean() >= 0.85, f"PCK@10% {hits.mean():.2f}"


def test_image_with_no_people_gives_no_detections():
    models_or_skip()
    from streamcap.detect.detector import DetectorConfig, WholeBodyDetector

    detector = WholeBodyDetector(DetectorConfig())
    assert detector.detect(np.full((480, 640, 3), 128, np.uint8)) == []
    with pytest.raises(ValueError, match="BGR uint8"):
        detector.detect(np.zeros((480, 640), np.uint8))


def test_missing_models_name_the_install_command(tmp_path, monkeypatch):
    monkeypatch.setenv("STREAMCAP_MODELS", str(tmp_path))
    with pytest.raises(ModelsMissing, match="make models"):
        model_path("pose_landmark_full")


def test_hand_and_face_rois_follow_the_body_landmarks():
    wrist, pinky, index = np.array([100.0, 100.0]), np.array([90.0, 70.0]), np.array([110.0, 70.0])
    hand = bp.hand_roi_from_pose(wrist, pinky, index, scale=3.0)
    middle = (2 * index + pinky) / 3
    np.testing.assert_allclose([hand.cx, hand.cy], middle)
    assert hand.width == pytest.approx(3.0 * np.linalg.norm(middle - wrist))
    # the fingers point up in the crop: wrist below the centre
    assert bp.roi_to_image(np.array([0.5, 1.0]), hand)[1] > hand.cy
    face = np.zeros((33, 2))
    face[:11] = [[50, 50]] * 11
    face[5], face[2] = [40, 45], [60, 45]  # right eye on the image left (facing the camera)
    face[8], face[7] = [30, 50], [70, 50]  # ears
    roi = bp.face_roi_from_pose(face, scale=2.0)
    assert roi.rotation == pytest.approx(0.0) and roi.width == pytest.approx(80.0)


def test_detector_finds_both_people_of_a_two_person_video(pose2sim_dir):
    """The composited two-person demo video (a real subject and a rendered woman beside him)."""
    models_or_skip()
    from streamcap.detect.detector import DetectorConfig, WholeBodyDetector

    cap = cv2.VideoCapture(str(pose2sim_dir / "multi_person_SEMISYNTHETIC" / "videos_with_CG_avatar_composited" / "cam04.mp4"))
    cap.set(cv2.CAP_PROP_POS_FRAMES, 30)
    ok, image = cap.read()
    assert ok
    people = WholeBodyDetector(DetectorConfig(hands=False, face=False)).detect(image)
    assert len(people) == 2
    a, b = (p.bbox for p in people)
    assert float(bp.box_iou(a, b[None])[0]) < 0.5  # two people, not one found twice


def test_face_points_land_on_the_face(pose2sim_dir):
    """The rendered woman of the two-person video faces cam04 (frame 80): her 68 face points are
    found and sit around the body model's nose, inside her head."""
    models_or_skip()
    from streamcap.detect.detector import DetectorConfig, WholeBodyDetector

    cap = cv2.VideoCapture(str(pose2sim_dir / "multi_person_SEMISYNTHETIC" / "videos_with_CG_avatar_composited" / "cam04.mp4"))
    cap.set(cv2.CAP_PROP_POS_FRAMES, 80)
    ok, image = cap.read()
    assert ok
    people = WholeBodyDetector(DetectorConfig()).detect_people(image)
    with_face = [p for p in people if p.keypoints[wb.FACE][:, 2].min() > 0.5]
    assert len(with_face) == 1
    p = with_face[0]
    face = p.keypoints[wb.FACE][:, :2]
    nose, ears = p.landmarks[0], np.linalg.norm(p.landmarks[7] - p.landmarks[8])
    assert np.linalg.norm(face[30] - nose) < 0.3 * ears  # iBUG 30: nose tip
    assert np.linalg.norm(face.mean(0) - nose) < 0.5 * ears
    assert (face[:17, 1] >= face[17:27, 1].min()).all()  # the jaw below the brows' top
    assert face[36:42, 0].mean() < face[42:48, 0].mean()  # right eye on the image left: facing the camera


def test_roi_shift_measures_corner_motion_relative_to_width():
    a = bp.Roi(100.0, 100.0, 50.0, 50.0)
    assert bp.roi_shift(a, a) == 0.0
    assert bp.roi_shift(a, bp.Roi(105.0, 100.0, 50.0, 50.0)) == pytest.approx(0.1)
    assert bp.roi_shift(a, bp.Roi(100.0, 100.0, 60.0, 60.0)) == pytest.approx(math.hypot(5, 5) / 50)
    # a quarter turn moves each corner to its neighbour: one side (the width) away
    assert bp.roi_shift(a, bp.Roi(100.0, 100.0, 50.0, 50.0, math.pi / 2)) == pytest.approx(1.0)


def test_hands_and_face_every_other_frame_carry_the_last_result(pose2sim_dir):
    """Consecutive demo frames: with hands_face_every=2 the second frame's hands and face are the
    first frame's results moved with the body (listed in `carried`), close to what the models give
    on that frame; the third frame runs the models again; refresh_motion=0 never carries."""
    models_or_skip()
    from streamcap.detect.detector import DetectorConfig, WholeBodyDetector

    frames = [demo_frame(pose2sim_dir, "cam01", i) for i in (40, 41, 42)]
    fresh = WholeBodyDetector(DetectorConfig(redetect_every=10))
    every2 = WholeBodyDetector(DetectorConfig(redetect_every=10, hands_face_every=2, refresh_motion=1.0))
    never = WholeBodyDetector(DetectorConfig(redetect_every=10, hands_face_every=2, refresh_motion=0.0))
    for k, image in enumerate(frames):
        ref, got, always = (max(d.detect_people(image), key=lambda p: p.score) for d in (fresh, every2, never))
        assert always.carried == [] and ref.carried == []
        if k != 1:
            assert got.carried == []
            np.testing.assert_allclose(got.keypoints, ref.keypoints)
            continue
        # hands that both found (a hand near the presence threshold can be found by one only)
        compared = [n for n in got.carried if n.endswith("hand") and ref.parts[n].points is not None
                    and got.parts[n].points is not None]
        assert compared, f"no found hand was carried forward: carried {got.carried}"
        for name in compared:
            part = wb.LEFT_HAND if name == "left_hand" else wb.RIGHT_HAND
            a, b = got.keypoints[part], ref.keypoints[part]
            both = (a[:, 2] > 0) & (b[:, 2] > 0)
            assert both.sum() >= 15
            width = ref.parts[name].roi.width
            assert np.median(np.linalg.norm(a[both, :2] - b[both, :2], axis=1)) < 0.15 * width


def _subject(people):
    return max(people, key=lambda p: p.score)


def test_body_every_other_frame_is_carried_by_flow_onto_a_moved_image(pose2sim_dir):
    """A real frame, then the same frame moved by a known shift: with body_every=2 the second
    frame's body is carried by optical flow (listed in `carried`) and lands on the first frame's
    landmarks plus the shift; the third frame runs the body model again."""
    models_or_skip()
    from streamcap.detect.detector import DetectorConfig, WholeBodyDetector

    image = demo_frame(pose2sim_dir, "cam01", 40)
    shift = np.array([14.0, -9.0])
    moved = cv2.warpAffine(image, np.array([[1, 0, shift[0]], [0, 1, shift[1]]]), image.shape[1::-1])
    detector = WholeBodyDetector(DetectorConfig(hands=False, face=False, redetect_every=10, body_every=2))
    first = _subject(detector.detect_people(image))
    carried = _subject(detector.detect_people(moved))
    third = _subject(detector.detect_people(moved))
    assert first.carried == [] and carried.carried == ["body"] and third.carried == []
    body = wb.BODY
    both = (first.keypoints[body, 2] > 0) & (carried.keypoints[body, 2] > 0)
    assert both.sum() >= 20
    error = np.linalg.norm(carried.keypoints[body][both, :2] - (first.keypoints[body][both, :2] + shift), axis=1)
    assert np.median(error) < 1.0 and np.percentile(error, 90) < 2.0, error
    # the box moves with the points; the model on the moved frame agrees (its own error, not the flow's)
    np.testing.assert_allclose(carried.bbox, first.bbox + np.tile(shift, 2), atol=5.0)
    assert np.median(np.linalg.norm(third.keypoints[body][both, :2] - carried.keypoints[body][both, :2], axis=1)) < 15.0


def test_body_schedule_is_staggered_across_two_people(pose2sim_dir):
    """The two-person video (cam04): with body_every=2 the body model runs on one person per frame
    and the other is carried, alternating; with body_every=1 nobody is ever carried."""
    models_or_skip()
    from streamcap.detect.detector import DetectorConfig, WholeBodyDetector

    cap = cv2.VideoCapture(str(pose2sim_dir / "multi_person_SEMISYNTHETIC" / "videos_with_CG_avatar_composited" / "cam04.mp4"))
    cap.set(cv2.CAP_PROP_POS_FRAMES, 30)
    frames = [cap.read()[1] for _ in range(5)]
    cap.release()
    every2 = WholeBodyDetector(DetectorConfig(hands=False, face=False, redetect_every=10, body_every=2))
    every1 = WholeBodyDetector(DetectorConfig(hands=False, face=False, redetect_every=10))
    carried_boxes = []
    for k, image in enumerate(frames):
        ref, got = every1.detect_people(image), every2.detect_people(image)
        assert len(ref) == 2 and len(got) == 2
        assert all(p.carried == [] for p in ref)
        carried = [p for p in got if "body" in p.carried]
        assert len(carried) == (0 if k == 0 else 1), [p.carried for p in got]  # frame 0: both found by the model
        if carried:
            carried_boxes.append(carried[0].bbox)
            # close to what the model gives on this frame: the same person, a few % of its box away
            twin = min(ref, key=lambda p: np.linalg.norm(p.bbox - carried[0].bbox))
            both = (twin.keypoints[:25, 2] > 0) & (carried[0].keypoints[:25, 2] > 0)
            d = np.linalg.norm(twin.keypoints[:25][both, :2] - carried[0].keypoints[:25][both, :2], axis=1)
            assert np.median(d) < 0.05 * float(max(twin.bbox[2:] - twin.bbox[:2]))
    # the carried person alternates: consecutive carried boxes belong to different people
    for a, b in zip(carried_boxes, carried_boxes[1:]):
        assert float(bp.box_iou(a, b[None])[0]) < 0.5


def test_body_carry_survives_bad_frames(pose2sim_dir):
    """A blank frame where the body would be carried (the flow finds nothing: the model runs and
    finds nobody), a frame of another size, and a schedule below 1, are handled."""
    models_or_skip()
    from streamcap.detect.detector import DetectorConfig, WholeBodyDetector

    image = demo_frame(pose2sim_dir, "cam01", 40)
    detector = WholeBodyDetector(DetectorConfig(hands=False, face=False, redetect_every=10, body_every=2))
    assert detector.detect_people(image)
    assert detector.detect_people(np.zeros_like(image)) == []
    assert detector.detect_people(image)
    smaller = detector.detect_people(image[:1000, :900].copy())  # due to be carried: the model runs instead
    assert all("body" not in p.carried for p in smaller)
    with pytest.raises(ValueError, match="body_every"):
        WholeBodyDetector(DetectorConfig(body_every=0))


def test_untrusted_points_move_with_the_body_and_patches_stay_small(rng):
    """Pure flow kernels: points that failed the flow's check follow the trusted points' similarity
    transform (a turn, a scale and a shift here); a large person's patch is halved to <= max_side."""
    from streamcap.detect import flow

    previous = rng.uniform(100, 500, size=(39, 2))
    angle, scale, shift = 0.1, 1.05, np.array([12.0, -5.0])
    rotation = scale * np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    truth = previous @ rotation.T + shift
    trusted = np.zeros(39, bool)
    trusted[:20] = True
    tracked = np.where(trusted[:, None], truth, 0.0)  # the untrusted ones' tracked values are garbage
    moved = flow.move_with_body(previous, tracked, trusted)
    np.testing.assert_allclose(moved, truth, atol=1e-6)
    assert flow.move_with_body(previous, tracked, np.arange(39) < 2) is None  # under 3 trusted points
    region = flow.flow_region(np.array([[100.0, 200.0], [800.0, 1700.0]]), (1080, 1920), 0.15, 256)
    assert (region.x0, region.y0, region.x1, region.y1) == (0, 0, 1025, 1920)
    assert max(region.x1 - region.x0, region.y1 - region.y0) * region.scale <= 256 < 1920 * region.scale * 2
    assert flow.flow_region(np.array([[2000.0, 100.0], [2100.0, 300.0]]), (1080, 1920), 0.15, 256) is None


def test_a_person_found_again_by_the_person_detector_keeps_the_body_schedule(pose2sim_dir):
    """Person detection every 3rd frame, body every 2nd: on frame 3 the detector runs, finds the
    subject again (matched to the followed person) and the subject is carried as scheduled."""
    models_or_skip()
    from streamcap.detect.detector import DetectorConfig, WholeBodyDetector

    detector = WholeBodyDetector(DetectorConfig(hands=False, face=False, redetect_every=3, body_every=2))
    carried = []
    for index in range(40, 45):
        subject = _subject(detector.detect_people(demo_frame(pose2sim_dir, "cam01", index)))
        carried.append(subject.carried)
    assert carried == [[], ["body"], [], ["body"], []]  # frames 0 and 3 (40, 43): the person detector ran
