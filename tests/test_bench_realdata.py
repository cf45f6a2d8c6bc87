"""tools/bench_realdata.py: the per-frame snapshot scorer, the reprojection and bone-length
measures, and small real runs through the CLI's pipeline (skipped without ../shared)."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import load_tool, ring_rig, shared_path

bench = load_tool("bench_realdata")


def gt_people(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """n people: BODY_25 arrays with the 15 GT joints set (1 m apart), the rest NaN, one GT joint invalid."""
    out = []
    for k in range(n):
        j = np.full((25, 3), np.nan)
        j[:15] = rng.normal(0, 0.2, (15, 3)) + [1.5 * k, 0, 1]
        if k == 1:
            j[4] = np.nan  # a joint the GT lacks
        out.append(j)
    return out


def as_pred(people: list[np.ndarray], evidence: str | None = None) -> list[dict]:
    return [{"joints": p.copy(), "evidence": evidence} for p in people]


@pytest.fixture
def scene(rng):
    return {0: gt_people(rng, 3), 1: gt_people(rng, 2)}


def test_perfect_prediction_scores_zero_error_and_full_recall(scene):
    pred = {f: as_pred(p)[::-1] for f, p in scene.items()}  # order within a frame does not matter
    r = bench.score_snapshot_frames(pred, scene)
    assert r["mpjpe_mm"] == pytest.approx(0, abs=1e-9)
    assert r["recall"] == 1 and r["precision"] == 1 and r["matched"] == 5 and r["gt_people"] == 5
    assert all(v == pytest.approx(0, abs=1e-9) for v in r["mpjpe_groups_mm"].values())
    assert r["gt_joints_covered"] == 1 and r["mpjpe_measured_mm"] is None and r["threshold_m"] == bench.MATCH_THRESHOLD_M


def test_a_missing_person_lowers_recall_only(scene):
    pred = {0: as_pred(scene[0][:2]), 1: as_pred(scene[1])}
    r = bench.score_snapshot_frames(pred, scene)
    assert r["recall"] == pytest.approx(4 / 5) and r["precision"] == 1
    r = bench.score_snapshot_frames({0: as_pred(scene[0])}, scene)  # frame 1 produced nothing
    assert r["recall"] == pytest.approx(3 / 5) and r["precision"] == 1


def test_a_false_positive_lowers_precision_only(scene):
    far = np.full((25, 3), np.nan)
    far[:15] = [10.0, 10.0, 1.0]
    pred = {f: as_pred(p) for f, p in scene.items()}
    pred[0].append({"joints": far, "evidence": None})
    r = bench.score_snapshot_frames(pred, scene)
    assert r["recall"] == 1 and r["precision"] == pytest.approx(5 / 6) and r["mpjpe_mm"] == pytest.approx(0, abs=1e-9)


def test_a_shifted_person_has_the_shift_as_error_and_beyond_the_threshold_no_match(scene):
    shift = np.array([0.03, 0.04, 0.0])  # 50 mm
    pred = {f: as_pred([p + shift for p in ps]) for f, ps in scene.items()}
    r = bench.score_snapshot_frames(pred, scene)
    assert r["mpjpe_mm"] == pytest.approx(50.0) and r["recall"] == 1
    assert all(v == pytest.approx(50.0) for v in r["mpjpe_groups_mm"].values())
    far = {f: as_pred([p + [bench.MATCH_THRESHOLD_M + 0.01, 0, 0] for p in ps]) for f, ps in scene.items()}
    r = bench.score_snapshot_frames(far, scene)
    assert r["matched"] == 0 and r["recall"] == 0 and r["precision"] == 0 and r["mpjpe_mm"] is None


def test_only_measured_joints_and_missing_joints(scene):
    # joints 0-4 measured, the others implied by the model and 0.1 m off
    ev = "m" * 5 + "i" * 130
    pred = {}
    for f, ps in scene.items():
        pred[f] = []
        for p in ps:
            q = p.copy()
            q[5:15] += [0.1, 0, 0]
            pred[f].append({"joints": q, "evidence": ev})
    r = bench.score_snapshot_frames(pred, scene)
    assert r["mpjpe_measured_mm"] == pytest.approx(0, abs=1e-9) and r["mpjpe_mm"] > 50
    assert r["pairs_with_evidence"] == 5 and 0 < r["measured_fraction"] < 0.5
    # a prediction without some joints: compared over the joints it has, coverage drops
    holes = {f: as_pred(ps) for f, ps in scene.items()}
    for p in holes[0]:
        p["joints"][10:15] = np.nan
    r = bench.score_snapshot_frames(holes, scene)
    assert r["recall"] == 1 and r["mpjpe_mm"] == pytest.approx(0, abs=1e-9) and r["gt_joints_covered"] < 1
    assert r["mpjpe_groups_mm"]["legs"] == pytest.approx(0, abs=1e-9)


def test_reprojection_errors_and_bone_length_std(rng):
    rig = ring_rig(3)
    X = rng.normal(0, 0.2, (25, 3)) + [0, 0, 1]
    dets = {}
    for cam in rig:
        d = np.zeros((25, 3))
        d[:, :2] = cam.project(X) + [3.0, 4.0]  # 5 px off
        d[:, 2] = 0.9
        d[0, 2] = bench.CONFIDENT_2D / 2  # not confident: ignored
        d[1, :2] += 100.0
        d[1, 2] = 0.0
        dets[cam.name] = d
    r = bench.reprojection_errors(rig, {"p": X}, {"p": dets})
    assert r["all"]["n"] == 3 * 23 and r["all"]["mean_px"] == pytest.approx(5.0)
    assert all(r[c]["median_px"] == pytest.approx(5.0) for c in rig.names)
    still = [X + [0.01 * t, 0, 0] for t in range(20)]  # rigid motion: no bone change
    assert bench.bone_length_std({0: still})[0]["mean_std_mm"] == pytest.approx(0, abs=1e-9)
    stretched = [X * (1 + 0.01 * (t % 2)) for t in range(20)]
    s = bench.bone_length_std({0: stretched, 1: stretched[:5]})
    assert set(s) == {0} and s[0]["mean_std_mm"] > 0 and s[0]["frames"] == 20


def test_real_pizza_five_frames_through_the_cli_pipeline(tmp_path):
    root = shared_path("panoptic-pizza1-dev")
    gt = bench.read_pizza_gt(root / "gt.jsonl")
    assert len(gt) == 100
    # the scorer on the real GT against itself
    same = {f: [{"joints": j} for j in ps] for f, ps in gt.items()}
    r = bench.score_snapshot_frames(same, gt)
    assert r["recall"] == 1 and r["precision"] == 1 and r["mpjpe_mm"] == pytest.approx(0, abs=1e-9)
    flags = ["--source", f"openpose:{root / 'openpose'}", "--calibration", str(root / "calibration" / "Calib.toml"),
             "--no-fit", "--max-frames", "5", "--independent-frames", "--cameras", ",".join(bench.PIZZA_SUBSET)]
    run = bench.run_flags(flags, tmp_path / "pizza.jsonl")
    assert run["frames"] == 5 and run["command"].startswith("streamcap run --source openpose:")
    assert "--cameras 00_06,00_12,00_23" in run["command"] and run["ms_per_frame"] > 0
    pred = bench.read_jsonl(tmp_path / "pizza.jsonl")
    assert sorted(pred) == [0, 1, 2, 3, 4]
    r = bench.score_snapshot_frames(pred, gt, frames=sorted(pred))
    assert r["frames"] == 5 and r["gt_people"] == sum(len(gt[f]) for f in range(5))
    assert r["predicted_people"] == sum(len(v) for v in pred.values())
    assert 0 <= r["recall"] <= 1 and (r["mpjpe_mm"] is None or r["mpjpe_mm"] < 1000 * bench.MATCH_THRESHOLD_M)


def test_real_shelf_ten_frames_both_scorers(tmp_path):
    root = shared_path("shelf-4dassoc")
    ref_path = root.parents[1] / "bench" / "shelf_pcp.py"
    if not ref_path.exists():
        pytest.skip(f"reference scorer not found at {ref_path}")
    reference = bench._load_module("shelf_pcp", ref_path)
    project = load_tool("bench_shelf")
    run = bench.run_flags(["--source", f"4da:{root}", "--no-fit", "--max-frames", "10"], tmp_path / "shelf.jsonl")
    m = bench.score_shelf(bench.read_jsonl(tmp_path / "shelf.jsonl"), root / "gt.txt", run["frames"], reference, project)
    assert 0 <= m["reference"]["pcp_average"] <= 100 and 0 <= m["project"]["pcp_average"] <= 100
    assert 0 <= m["recall"] <= 1 and m["id_switches"] >= 0


def test_table_lists_skipped_cases_and_runs_side_by_side():
    cases = [{"dataset": "pose2sim", "skipped": "/nowhere not found"},
             {"dataset": "pizza", "mode": "independent", "views": "5", "runs": {
                 "triangulated": {"ms_per_frame": 10.0, "metrics": {"recall": 0.9, "precision": 0.8, "mpjpe_mm": 30.0,
                                                                    "mpjpe_measured_mm": None, "gt_joints_covered": 1.0,
                                                                    "mpjpe_groups_mm": dict.fromkeys(bench.JOINT_GROUPS, 1.0)}},
                 "fitted": {"error": "RuntimeError: boom"}}}]
    text = bench.format_table(cases)
    assert "skipped" in text and "/nowhere not found" in text
    line = next(l for l in text.splitlines() if "MPJPE mm, all joints" in l)
    assert "30.0" in line and "error" in line and "90.0/error" in line and "10/error" in line


def test_every_case_is_skipped_with_its_reason_without_the_data(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert bench.main(["--quick", "--data", str(tmp_path / "none"), "--bench", str(tmp_path / "none"),
                       "--json", str(out), "--out", str(tmp_path / "runs")]) == 0
    import json

    cases = json.loads(out.read_text())["cases"]
    assert [c["dataset"] for c in cases] == ["shelf", "pizza", "pose2sim"]
    assert all("not found" in c["skipped"] for c in cases)
    rows = [line.split() for line in capsys.readouterr().out.splitlines()]
    assert sum(1 for r in rows if len(r) > 1 and r[1] == "skipped") == 3
