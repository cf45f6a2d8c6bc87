"""People in contact (DetectorConfig.separate_contacts): the geometry kernels, and the models on
the composited two-person demo frame where the rendered woman gets the subject's shank."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from streamcap.detect import blazepose as bp
from streamcap.detect.models import ModelsMissing, model_path
from streamcap.keypoints.wholebody135 import BODY_25_NAMES
from streamcap.tracking.tracker import TrackerConfig

TRACKER_MIN_CONFIDENCE = TrackerConfig().min_confidence
R_KNEE, R_ANKLE, L_ANKLE = (BODY_25_NAMES.index(n) for n in ("right_knee", "right_ankle", "left_ankle"))


def models_or_skip():
    try:
        model_path("pose_landmark_full")
    except ModelsMissing as e:
        pytest.skip(str(e))


def video_frame(path, index: int) -> np.ndarray:
    cap = cv2.VideoCapture(str(path))
    cap.set(cv2.CAP_PROP_POS_FRAMES, index)
    ok, image = cap.read()
    cap.release()
    assert ok, path
    return image


def test_image_to_roi_inverts_roi_to_image():
    roi = bp.Roi(300.0, 200.0, 120.0, 120.0, 0.7)
    p = np.array([[0.1, 0.2], [0.5, 0.5], [0.9, 0.3]])
    np.testing.assert_allclose(bp.image_to_roi(bp.roi_to_image(p, roi), roi), p, atol=1e-12)


def test_masks_and_segments_in_image_pixels():
    roi = bp.Roi(50.0, 50.0, 100.0, 100.0)  # crop pixel = image pixel / 100 * size
    logits = np.full((10, 10), -5.0, np.float32)
    logits[2:4, 6:8] = 5.0  # rows 2-3 (y 20-40), columns 6-7 (x 60-80)
    assert bp.on_mask(np.array([[65.0, 25.0], [25.0, 65.0], [-5.0, 25.0]]), roi, logits).tolist() == [True, False, False]
    np.testing.assert_array_equal(bp.mask_in_roi(logits, roi, roi, 10), logits > 0)
    # seen in a crop covering x 0-200, y -50-150 at 10 px per pixel: x 60-80 -> columns 6-7, y 20-40 -> rows 7-8
    seen = bp.mask_in_roi(logits, roi, bp.Roi(100.0, 50.0, 200.0, 200.0), 20)
    assert np.argwhere(seen).tolist() == [[7, 6], [7, 7], [8, 6], [8, 7]]
    d = bp.segment_distances(np.array([[0.0, 1.0], [3.0, 0.0]]), np.array([[0.0, 0.0]]), np.array([[2.0, 0.0]]))
    np.testing.assert_allclose(d[:, 0], [1.0, 1.0])


def her_pixels_distance(composite: np.ndarray, real: np.ndarray) -> np.ndarray:
    """Per pixel, the distance (px) to the nearest pixel of the composited woman: where the
    composite differs from the real video (largest blob)."""
    diff = np.abs(composite.astype(np.int16) - real.astype(np.int16)).max(axis=2)
    mask = cv2.morphologyEx((diff > 30).astype(np.uint8), cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    _, labels, stats, _ = cv2.connectedComponentsWithStats(mask)
    her = labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return cv2.distanceTransform((~her).astype(np.uint8), cv2.DIST_L2, 5)


def test_woman_behind_the_subject_keeps_no_confident_ankle_on_his_shank(pose2sim_dir):
    """cam04 frame 30 of the composited demo: without the contact separation both of the
    woman's ankles lie on the subject's right shank, confidently, far from her own pixels; with
    it (the default) each of them is on her own pixels, off his shank, or under the tracker's
    threshold, and the subject keeps his points."""
    models_or_skip()
    from streamcap.detect.detector import DetectorConfig, WholeBodyDetector

    image = video_frame(pose2sim_dir / "multi_person_SEMISYNTHETIC" / "videos_with_CG_avatar_composited" / "cam04.mp4", 30)
    to_her = her_pixels_distance(image, video_frame(pose2sim_dir / "single_person_balancing" / "videos" / "cam04.mp4", 30))

    def people(separate: bool):
        found = WholeBodyDetector(DetectorConfig(hands=False, face=False, separate_contacts=separate)).detect_people(image)
        assert len(found) == 2
        woman, subject = sorted(found, key=lambda p: -p.keypoints[0, 0])  # she stands right of him in cam04
        return woman.keypoints, subject.keypoints

    def shank_distance(ankle, subject):
        return float(bp.segment_distances(ankle[None, :2], subject[None, R_KNEE, :2], subject[None, R_ANKLE, :2])[0, 0])

    def off_her(ankle):
        return float(to_her[int(ankle[1]), int(ankle[0])])

    woman, subject = people(False)
    box = float(np.max(np.ptp(subject[:25][subject[:25, 2] > 0, :2], axis=0)))
    for j in (R_ANKLE, L_ANKLE):  # the failure this guards against
        assert shank_distance(woman[j], subject) < 0.03 * box and woman[j, 2] > 0.8 and off_her(woman[j]) > 0.2 * box
    woman_sep, subject_sep = people(True)
    for j in (R_ANKLE, L_ANKLE):
        assert woman_sep[j, 2] <= TRACKER_MIN_CONFIDENCE or (
            shank_distance(woman_sep[j], subject_sep) > 0.05 * box and off_her(woman_sep[j]) < 0.08 * box)
    np.testing.assert_array_equal(subject_sep, subject)  # his points are his: untouched


def test_people_not_in_contact_are_unchanged(pose2sim_dir):
    """The real subject alone (single-person demo, cam03), and the composited pair side by side
    with overlapping boxes but no limb on the other's (cam04 frame 80): the same keypoints with
    and without the contact separation, and no re-run."""
    models_or_skip()
    from streamcap.detect.detector import DetectorConfig, WholeBodyDetector

    for video, index, people in (
            (pose2sim_dir / "single_person_balancing" / "videos" / "cam03.mp4", 40, 1),
            (pose2sim_dir / "multi_person_SEMISYNTHETIC" / "videos_with_CG_avatar_composited" / "cam04.mp4", 80, 2)):
        image = video_frame(video, index)
        runs = []
        for separate in (False, True):
            detector = WholeBodyDetector(DetectorConfig(hands=False, face=False, separate_contacts=separate))
            runs.append([p.keypoints for p in detector.detect_people(image)])
            assert detector.contact_reruns == 0
        assert len(runs[0]) == len(runs[1]) == people
        for a, b in zip(*runs):
            np.testing.assert_array_equal(a, b)
