"""4D Association readers: strict tokenizer, skeleton files, PAF assembly, and the Shelf data."""

from __future__ import annotations

import numpy as np
import pytest

from streamcap.io.fourdassoc import (
    PAF_PAIRS,
    BottomUpDetections,
    FourDAssocFormatError,
    assemble_people,
    load_fourdassoc_dataset,
    read_detections,
    read_skeleton_file,
)
from streamcap.keypoints.maps import from_wholebody135


def synthetic_people(rng, num_people: int, cross_score: float = 0.05):
    """BottomUpDetections of `num_people` complete, shuffled BODY_25 people: PAF 0.9 within a person,
    `cross_score` across people. Returns (detections, truth (P, 25, 3), candidate index (P, 25))."""
    truth = np.concatenate([rng.uniform(0, 1000, (num_people, 25, 2)), rng.uniform(0.6, 1, (num_people, 25, 1))], -1)
    order = np.stack([rng.permutation(num_people) for _ in range(25)], 1)  # candidate slot per (person, joint)
    joints = []
    for j in range(25):
        block = np.zeros((num_people, 3))
        block[order[:, j]] = truth[:, j]
        joints.append(block)
    pafs = []
    for a, b in PAF_PAIRS:
        m = np.full((num_people, num_people), cross_score)
        m[order[:, a], order[:, b]] = 0.9
        pafs.append(m)
    return BottomUpDetections(tuple(joints), tuple(pafs)), truth, order


@pytest.mark.parametrize("num_people", [1, 2, 4])
def test_assembly_recovers_complete_people_in_4da_paf_order(rng, num_people):
    det, truth, order = synthetic_people(rng, num_people)
    people = assemble_people(det)
    assert people.keypoints.shape == (num_people, 25, 3)
    for p in range(num_people):
        k = int(np.argmin(np.abs(people.keypoints[:, 0, :2] - truth[p, 0, :2]).sum(-1)))
        np.testing.assert_allclose(people.keypoints[k], truth[p])  # every joint, none swapped in
        np.testing.assert_array_equal(people.candidates[k], order[p])


def test_assembly_prefers_higher_paf_score_and_drops_weak_people(rng):
    det, truth, order = synthetic_people(rng, 2, cross_score=0.0)
    # Make the wrist limb (3-4) prefer the other person's wrist for person 0: greedy takes the best first.
    p = PAF_PAIRS.index((3, 4))
    m = det.pafs[p].copy()
    m[order[0, 3], order[1, 4]] = 0.95
    pafs = list(det.pafs)
    pafs[p] = m
    people = assemble_people(BottomUpDetections(det.joints, tuple(pafs)))
    k0 = int(np.argmin(np.abs(people.keypoints[:, 0, :2] - truth[0, 0, :2]).sum(-1)))
    np.testing.assert_allclose(people.keypoints[k0, 4], truth[1, 4])
    # A lone limb of two parts is below min_parts=3 and is dropped.
    joints = [np.zeros((0, 3)) for _ in range(25)]
    joints[9], joints[10] = np.array([[1.0, 2.0, 0.9]]), np.array([[3.0, 4.0, 0.9]])
    pafs = [np.zeros((len(joints[a]), len(joints[b]))) for a, b in PAF_PAIRS]
    pafs[PAF_PAIRS.index((9, 10))][:] = 0.9
    assert len(assemble_people(BottomUpDetections(tuple(joints), tuple(pafs))).keypoints) == 0
    assert len(assemble_people(BottomUpDetections(tuple(joints), tuple(pafs)), min_parts=2).keypoints) == 1


def _write_detection_file(path, frames, skel_type=4):
    """Write frames (list of (joints normalised (n,3) x25, pafs)) in 4DA's grammar."""
    lines = [f"{skel_type}\t{len(frames)}"]
    for joints, pafs in frames:
        for j in joints:
            lines.append(str(len(j)))
            lines.extend(" ".join(f"{v:.6g}" for v in j[:, r]) for r in range(3))
        for m in pafs:
            lines.extend(" ".join(f"{v:.6g}" for v in row) for row in m)
    path.write_text("\n".join(lines) + "\n")


def test_tokenizer_reads_written_grammar_and_rejects_deviations(tmp_path, rng):
    det, truth, _ = synthetic_people(rng, 2)
    size = (1032, 776)
    norm = [j / [size[0] - 1, size[1] - 1, 1] for j in det.joints]
    good = tmp_path / "0.txt"
    _write_detection_file(good, [(norm, det.pafs)] * 3)
    frames = read_detections(good, size)
    assert len(frames) == 3
    np.testing.assert_allclose(frames[2].joints[7], det.joints[7], rtol=1e-5)
    np.testing.assert_allclose(frames[1].pafs[5], det.pafs[5], rtol=1e-5)

    text = good.read_text()
    cases = {
        "trailing": (text + " 1\n", "trailing"),
        "truncated": (text[: len(text) // 2], "expected"),
        "skeltype": (text.replace("4\t3", "3\t3", 1), "skelType"),
        "count": (text.replace("4\t3\n2\n", "4\t3\n2.5\n", 1), "non-negative integer"),
        "word": (text.replace("4\t3\n2\n", "4\t3\nx\n", 1), "non-numeric"),
    }
    for name, (bad, message) in cases.items():
        p = tmp_path / f"{name}.txt"
        p.write_text(bad)
        with pytest.raises(FourDAssocFormatError, match=message) as e:
            read_detections(p, size)
        assert str(p) in str(e.value)


def test_skeleton_file_grammar(tmp_path):
    p = tmp_path / "skel.txt"
    p.write_text("2 2\n1\n7\n1 2\n3 4\n5 6\n1 1\n0\n")
    frames = read_skeleton_file(p)
    assert len(frames) == 2 and frames[1] == {}
    np.testing.assert_array_equal(frames[0][7], [[1, 3, 5, 1], [2, 4, 6, 1]])
    p.write_text("2 2\n1\n7\n1 2\n3 4\n5 6\n1 1\n")
    with pytest.raises(FourDAssocFormatError, match="personCount"):
        read_skeleton_file(p)


def test_shelf_all_frames_of_all_views_parse(shelf_dir):
    for view in range(5):
        frames = read_detections(shelf_dir / "detection" / f"{view}.txt", (1032, 776))
        assert len(frames) == 301
        for f in frames:
            assert len(f.joints) == 25 and len(f.pafs) == 26
            for (a, b), m in zip(PAF_PAIRS, f.pafs):
                assert m.shape == (len(f.joints[a]), len(f.joints[b]))
            allj = np.concatenate(f.joints)
            assert np.all((allj[:, 0] >= 0) & (allj[:, 0] <= 1031) & (allj[:, 1] >= 0) & (allj[:, 1] <= 775))
    gt = read_skeleton_file(shelf_dir / "gt.txt")
    assert len(gt) == 301 and all(j.shape == (15, 4) for f in gt for j in f.values())
    assert {pid for f in gt for pid in f} <= {0, 1, 2, 3}
    out = read_skeleton_file(shelf_dir / "skel_4dassoc_output.txt")
    assert len(out) == 301 and all(j.shape == (19, 4) for f in out for j in f.values())


def test_shelf_gt_projects_onto_assembled_skeletons(shelf_dir):
    rig, frames = load_fourdassoc_dataset(shelf_dir)
    gt = read_skeleton_file(shelf_dir / "gt.txt")
    assert rig.names == ["0", "1", "2", "3", "4"] and len(frames) == 301
    limb_joints = list(range(12)) + [14]  # Shelf joints an OpenPose skeleton has (not the head)
    errors = []
    for i in range(0, 301, 3):
        frame = frames[i]
        assert frame.index == i and frame.timestamp_ns == i * 40_000_000  # 25 Hz
        assert list(frame.views) == rig.names
        for cam in rig.cameras:
            dets = frame.views[cam.name]
            if not dets:
                continue
            shelf = from_wholebody135(np.stack([d.keypoints for d in dets]), "shelf15")[:, limb_joints]
            for joints in gt[i].values():
                uv = cam.project(joints[limb_joints, :3])
                d = np.linalg.norm(shelf[..., :2] - uv, axis=-1)
                d[shelf[..., 2] <= 0] = np.nan
                rows = np.flatnonzero(np.isfinite(d).any(1))
                if rows.size:  # the nearest assembled skeleton (median over shared joints)
                    best = d[rows[np.argmin(np.nanmedian(d[rows], axis=1))]]
                    errors.extend(best[np.isfinite(best)])
    assert len(errors) > 5000
    assert np.median(errors) < 20.0, np.median(errors)
    raw = frames.detections["2"][10]  # the raw peaks and PAFs stay available
    assert len(raw.joints) == 25 and raw.pafs[0].shape == (len(raw.joints[1]), len(raw.joints[8]))


def test_dataset_needs_a_detection_file_per_camera(tmp_path, shelf_dir):
    (tmp_path / "detection").mkdir()
    (tmp_path / "calibration.json").write_text((shelf_dir / "calibration.json").read_text())
    with pytest.raises(FileNotFoundError, match="0.txt.*'0'"):
        load_fourdassoc_dataset(tmp_path)
