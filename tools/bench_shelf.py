"""Shelf benchmark: association + tracking + triangulation on 4D Association's Shelf data.

Scores our tracker and 4D Association's own output (skel_4dassoc_output.txt) with the same code:
standard Shelf PCP (10 limbs; a limb is correct when the mean of its end-point errors is at most
half its length), per actor and averaged over actors 1-3 (gt.txt ids 0, 1, 2, the mvpose /
VoxelPose convention; id 3 is printed but not averaged), MPJPE over the 14 Shelf joints, identity
switches of the evaluated actors, and frames per second of association + tracking.

Both skeletons are converted to SHELF15 the way 4D Association's own evaluation does
(4DA evaluate_shelf.cpp MappingToShelf): the 12 limb joints and pelvis map directly; the bottom of
the head is halfway between the shoulder centre and the ear centre; the top of the head is 0.125 m
along the facing direction ((neck - pelvis) x (right shoulder - left shoulder)) and 0.145 m up (z)
from it. GT and predictions are matched per frame one-to-one by Hungarian on the summed joint
error (also as 4DA does), but a GT actor with no prediction scores 0 on every limb (4DA skips it).

usage: python tools/bench_shelf.py [--data DIR] [--jsonl OUT] [--json OUT] [--frames N] [--matching multiway|reference]
       [--no-temporal]
"""

from __future__ import annotations

import argparse
import gc
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from streamcap.association import AssociationConfig  # noqa: E402
from streamcap.io.fourdassoc import load_fourdassoc_dataset, read_skeleton_file  # noqa: E402
from streamcap.io.jsonl import write_keypoints_jsonl  # noqa: E402
from streamcap.tracking import Tracker, TrackerConfig  # noqa: E402
from streamcap.console import run_tool  # noqa: E402

# SHELF15 limbs (4DA skel.h SHELF15 pafDict): L/R upper arm, L/R lower arm, L/R upper leg, L/R lower leg, head, torso
LIMBS = ((9, 10), (8, 7), (10, 11), (7, 6), (3, 4), (2, 1), (4, 5), (1, 0), (12, 13), (12, 14))
LIMB_NAMES = ("l_upper_arm", "r_upper_arm", "l_lower_arm", "r_lower_arm", "l_upper_leg", "r_upper_leg",
              "l_lower_leg", "r_lower_leg", "head", "torso")
EVAL_ACTORS = (0, 1, 2)
# Per SHELF15 joint 0..11 and 14: source index of R-ankle, R-knee, R-hip, L-hip, L-knee, L-ankle, R-wrist,
# R-elbow, R-shoulder, L-shoulder, L-elbow, L-wrist, neck, -, pelvis; plus (right ear, left ear) for the head.
BODY25_TO_SHELF = dict(joints=(11, 10, 9, 12, 13, 14, 4, 3, 2, 5, 6, 7, 1, 1, 8), ears=(17, 18))
# 4DA SKEL19 (4DA evaluate_shelf.cpp mapping {13, 7, 2, 3, 8, 14, 15, 11, 5, 6, 12, 16, 1, 4, 0}; head centre from 9, 10)
SKEL19_TO_SHELF = dict(joints=(13, 7, 2, 3, 8, 14, 15, 11, 5, 6, 12, 16, 1, 4, 0), ears=(9, 10))


def to_shelf15(points: np.ndarray, mapping: dict) -> np.ndarray:
    """points (J, 3) of the source layout (NaN missing) -> (15, 3) SHELF15 with 4DA's head construction."""
    s = points[list(mapping["joints"])].copy()
    face = np.cross(s[12] - s[14], s[8] - s[9])
    with np.errstate(invalid="ignore", divide="ignore"):  # a missing torso joint leaves the head NaN (= wrong)
        face /= np.linalg.norm(face)
    shoulder_centre = (points[mapping["joints"][8]] + points[mapping["joints"][9]]) / 2
    ears = points[list(mapping["ears"])]
    head_centre = np.nanmean(ears, axis=0) if np.isfinite(ears).any() else np.full(3, np.nan)
    s[12] = shoulder_centre + (head_centre - shoulder_centre) * 0.5
    s[13] = s[12] + face * 0.125 + np.array([0.0, 0.0, 0.145])
    return s


def limb_correct(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """pred, gt (15, 3) -> (10,) bool: mean end-point error <= half the GT limb length (NaN = wrong)."""
    a, b = np.array(LIMBS).T
    err = (np.linalg.norm(pred[a] - gt[a], axis=-1) + np.linalg.norm(pred[b] - gt[b], axis=-1)) / 2
    return np.nan_to_num(err, nan=np.inf) <= 0.5 * np.linalg.norm(gt[a] - gt[b], axis=-1)


def score(predictions: list[dict[int, np.ndarray]], gt: list[dict[int, np.ndarray]]) -> dict:
    """predictions per frame {track id: (15, 3)}, gt per frame {actor: (15, 3)} -> metrics dict."""
    actors = sorted({a for f in gt for a in f})
    correct = {a: [] for a in actors}
    errors = {a: [] for a in actors}
    matched_ids = {a: [] for a in actors}
    for pred, truth in zip(predictions, gt):
        g_ids, p_ids = list(truth), list(pred)
        cost = np.zeros((len(g_ids), len(p_ids)))
        for i, g in enumerate(g_ids):
            for j, p in enumerate(p_ids):
                cost[i, j] = np.nansum(np.linalg.norm(pred[p][:14] - truth[g][:14], axis=-1)) + 1.0 * np.isnan(pred[p][:14, 0]).sum()
        match = dict(zip(*linear_sum_assignment(cost))) if cost.size else {}
        for i, g in enumerate(g_ids):
            if i in match:
                p = p_ids[match[i]]
                correct[g].append(limb_correct(pred[p], truth[g]))
                errors[g].append(np.nanmean(np.linalg.norm(pred[p][:14] - truth[g][:14], axis=-1)))
                matched_ids[g].append(p)
            else:
                correct[g].append(np.zeros(len(LIMBS), dtype=bool))
                matched_ids[g].append(None)
    per_actor = {}
    for a in actors:
        c = np.array(correct[a])
        ids = [i for i in matched_ids[a] if i is not None]
        switches = sum(1 for x, y in zip(ids, ids[1:]) if x != y)
        per_actor[a] = dict(
            frames=len(c), pcp=float(c.mean() * 100), limb_pcp={n: float(v * 100) for n, v in zip(LIMB_NAMES, c.mean(0))},
            mpjpe_mm=float(np.mean(errors[a]) * 1000) if errors[a] else float("nan"),
            missed=sum(1 for i in matched_ids[a] if i is None), id_switches=switches,
        )
    ev = [per_actor[a] for a in EVAL_ACTORS if a in per_actor]
    return dict(
        per_actor=per_actor,
        average_pcp=float(np.mean([p["pcp"] for p in ev])),
        average_mpjpe_mm=float(np.mean([p["mpjpe_mm"] for p in ev])),
        id_switches=int(sum(p["id_switches"] for p in ev)),
    )


def run_tracker(data: Path, frames: int | None, jsonl: Path | None, matching: str = "multiway", temporal: bool = True) -> tuple[list[dict[int, np.ndarray]], float, float, int]:
    rig, seq = load_fourdassoc_dataset(data)
    n = len(seq) if frames is None else min(frames, len(seq))
    inputs = [seq[i] for i in range(n)]  # PAF assembly is the reader's cost, outside the timed loop
    tracker = Tracker(rig, TrackerConfig(association=AssociationConfig(matching=matching)))
    results = []
    gc.collect()  # so that a full collection (~0.1 s) does not land in the timed loop
    t0, c0 = time.perf_counter(), time.process_time()
    for f in inputs:
        if not temporal:
            tracker.reset()  # every frame associated from scratch: grouping alone, no prediction
        results.append(tracker.step(f))
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    if jsonl is not None:
        write_keypoints_jsonl(jsonl, results)
    preds = [{p.track_id: to_shelf15(p.keypoints3d[:25, :3], BODY25_TO_SHELF) for p in r.observed} for r in results]
    return preds, n / elapsed, n / cpu, n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "shelf-4dassoc")
    ap.add_argument("--jsonl", type=Path, help="write our triangulated skeletons as JSON Lines")
    ap.add_argument("--json", type=Path, help="write the metrics as JSON")
    ap.add_argument("--frames", type=int, help="only the first N frames")
    ap.add_argument("--matching", choices=("multiway", "reference"), default="multiway",
                    help="grouping of new people: cycle-consistent multi-way (default) or the paper's reference-view Hungarian")
    ap.add_argument("--no-temporal", action="store_true",
                    help="reset the tracker every frame, so only cross-view grouping is measured (ids are then meaningless)")
    args = ap.parse_args()
    for name in ("calibration.json", "gt.txt", "skel_4dassoc_output.txt"):
        if not (args.data / name).exists():
            sys.exit(f"bench_shelf: {args.data / name} not found (--data must be the shelf-4dassoc folder)")

    gt_all = read_skeleton_file(args.data / "gt.txt")
    preds, fps, cpu_fps, n = run_tracker(args.data, args.frames, args.jsonl, args.matching, not args.no_temporal)
    gt = [{a: s[:, :3] for a, s in f.items()} for f in gt_all[:n]]
    ours = score(preds, gt)
    ours["fps"] = fps
    ours["cpu_fps"] = cpu_fps
    theirs_raw = read_skeleton_file(args.data / "skel_4dassoc_output.txt")[:n]
    theirs = score([{i: to_shelf15(s[:, :3], SKEL19_TO_SHELF) for i, s in f.items()} for f in theirs_raw], gt)

    actors = sorted(ours["per_actor"])
    print(f"Shelf, {n} frames, matching {args.matching}{', no temporal' if args.no_temporal else ''}, actors evaluated {[a + 1 for a in EVAL_ACTORS]} (gt ids {list(EVAL_ACTORS)})")
    print(f"{'':22s}" + "".join(f"{'actor ' + str(a + 1):>10s}" for a in actors) + f"{'avg 1-3':>10s}")
    print(f"{'GT frames':22s}" + "".join(f"{ours['per_actor'][a]['frames']:10d}" for a in actors))
    for label, res in (("streamcap", ours), ("4D Association", theirs)):
        print(f"{label + ' PCP %':22s}" + "".join(f"{res['per_actor'][a]['pcp']:10.1f}" for a in actors) + f"{res['average_pcp']:10.1f}")
        print(f"{label + ' MPJPE mm':22s}" + "".join(f"{res['per_actor'][a]['mpjpe_mm']:10.1f}" for a in actors) + f"{res['average_mpjpe_mm']:10.1f}")
        print(f"{label + ' id switches':22s}" + "".join(f"{res['per_actor'][a]['id_switches']:10d}" for a in actors) + f"{res['id_switches']:10d}")
        print(f"{label + ' missed frames':22s}" + "".join(f"{res['per_actor'][a]['missed']:10d}" for a in actors))
    print(f"streamcap association + tracking + triangulation: {fps:.0f} frames/s wall clock, {cpu_fps:.0f} per CPU second")
    if args.json:
        args.json.write_text(json.dumps({"frames": n, "matching": args.matching, "streamcap": ours, "fourdassoc": theirs}, indent=2))


if __name__ == "__main__":
    sys.exit(run_tool("tools/bench_shelf.py", main))
