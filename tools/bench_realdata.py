"""Accuracy on real data, through the same pipeline `streamcap run` runs: one table (and --json).

    .venv/bin/python tools/bench_realdata.py [--quick] [--json out/bench_realdata.json]
                                             [--only shelf,pizza,pose2sim] [--set KEY=VALUE ...]
                                             [--data ../shared/data] [--out out/bench_realdata]

Every run is a `streamcap run` command line (printed, and stored in the JSON): the benchmark parses
it with `streamcap.cli.config_for_run` — the very function `streamcap run` builds its configuration
with — runs it with `streamcap.session.run_session_async` and scores the JSON Lines it
wrote (kept in --out). So the benchmark and the command line cannot differ. Each case runs twice:
triangulated (`--no-fit`) and fitted, shown side by side. --set options go to every run (e.g.
`--set tracking.min_views=3` to try a tracker setting everywhere).

Cases (each skipped, with its reason, when its data is absent):

- shelf (../shared/data/shelf-4dassoc, `--source 4da:`): Shelf PCP of actors 1-3 with the reference
  scorer (../shared/bench/shelf_pcp.py, imported by path, its own functions on our JSON Lines) and
  with the project's scorer (tools/bench_shelf.py `score`), per actor and averaged; MPJPE; id
  switches, missed frames and recall (GT actor-frames with a matched prediction, project scorer).
- pizza (../shared/data/panoptic-pizza1-dev): 100 independent snapshots, tracked mode and
  `--independent-frames`, at 5 views and at the 3-view subset 00_06,00_12,00_23 (`--cameras`).
  Scored per frame (`score_snapshot_frames`): predicted and GT people are matched within each frame
  (Hungarian on the mean joint error over the GT's valid joints of its 15; a pair is a match when
  that error is < MATCH_THRESHOLD_M); MPJPE over matched pairs (all output joints, per joint group,
  and over measured joints only where the JSON Lines carry "evidence"), recall = matched GT / GT,
  precision = matched predictions / predictions. Id switches mean nothing on snapshots ("-").
- pose2sim (../shared/data/pose2sim-demo/single_person_balancing, BODY_25B, 4 views, no 3D GT):
  reprojection error (px) of the body keypoints per camera against the 2D detections the pipeline
  associated with that person (confidence >= CONFIDENT_2D), and the std over time of bone lengths
  (mm) of the longest track.

ms/frame: wall-clock time from the session's start (source, tracker and fitter built, kernels
loaded) to its end, over frames processed (reading, association, tracking, fitting, JSON Lines); on
a shared machine it moves with the load. --quick: a few frames of each case (a smoke test, not a
measurement).
"""

from __future__ import annotations

import os

# As the CLI does (streamcap/cli.py): one BLAS thread.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import asyncio
import gc
import importlib.util
import json
import shlex
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from streamcap.console import run_tool  # noqa: E402

DEFAULT_DATA = REPO.parent / "shared" / "data"
DEFAULT_BENCH = REPO.parent / "shared" / "bench"

# A predicted person matches a GT person when their mean joint error is below this (metres).
MATCH_THRESHOLD_M = 0.5
# The 15 joints the Panoptic GT has (BODY_25 indices 0-14) and the groups reported separately.
GT_JOINTS = tuple(range(15))
JOINT_GROUPS = {
    "head": (0, 1),  # nose, neck
    "arms": (2, 3, 4, 5, 6, 7),  # shoulders, elbows, wrists
    "hips": (8, 9, 12),  # mid, right, left hip
    "legs": (10, 11, 13, 14),  # knees, ankles
}
# 2D detections at or above this confidence count in the reprojection error.
CONFIDENT_2D = 0.3
# BODY_25 bones for the bone-length stability of a track.
BONES = {
    "r_upper_arm": (2, 3), "r_forearm": (3, 4), "l_upper_arm": (5, 6), "l_forearm": (6, 7),
    "r_thigh": (9, 10), "r_shin": (10, 11), "l_thigh": (12, 13), "l_shin": (13, 14),
    "shoulders": (2, 5), "hips": (9, 12), "neck_nose": (1, 0),
}
PIZZA_SUBSET = ("00_06", "00_12", "00_23")
QUICK_FRAMES = {"shelf": 30, "pizza": 10, "pose2sim": 20}


# ---------------------------------------------------------------------------------------------
# loading

def _load_module(name: str, path: Path):
    """Import a script by path (tools/ and shared/bench are scripts, not packages)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def read_jsonl(path: str | Path) -> dict[int, list[dict]]:
    """Our JSON Lines -> {frame: [{"id", "joints": (25, 3) BODY_25 xyz (NaN missing), "evidence": str | None}]}."""
    out: dict[int, list[dict]] = {}
    with open(path, encoding="utf-8") as f:
        for line in f:
            if not line.strip():
                continue
            obj = json.loads(line)
            people = []
            for p in obj["people"]:
                rows = p["joints"] if "joints" in p else p["keypoints3d"]
                people.append({"id": p.get("id"), "joints": _xyz(rows[:25]), "evidence": p.get("evidence")})
            out[int(obj["frame"])] = people
    return out


def _xyz(rows: Sequence) -> np.ndarray:
    return np.array([[np.nan] * 3 if r is None else r[:3] for r in rows], dtype=np.float64).reshape(-1, 3)


def read_pizza_gt(path: str | Path) -> dict[int, list[np.ndarray]]:
    """gt.jsonl -> {frame: [(25, 3) BODY_25 xyz, NaN where the GT has no joint]}."""
    out = {}
    with open(path, encoding="utf-8") as f:
        for line in f:
            if line.strip():
                obj = json.loads(line)
                out[int(obj["frame"])] = [_xyz(p["joints"]) for p in obj["people"]]
    return out


# ---------------------------------------------------------------------------------------------
# scoring (pure functions)

def _pair_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(25, 3) pred and GT -> (15,) per-joint error over GT_JOINTS (NaN where either lacks the joint)."""
    idx = list(GT_JOINTS)
    return np.linalg.norm(pred[idx] - gt[idx], axis=-1)


def score_snapshot_frames(
    predictions: Mapping[int, Sequence[Mapping[str, Any]]],
    gt: Mapping[int, Sequence[np.ndarray]],
    frames: Iterable[int] | None = None,
    threshold_m: float = MATCH_THRESHOLD_M,
) -> dict:
    """Per-frame scoring of independent snapshots (the pizza set).

    predictions: {frame: [{"joints": (>=15, 3) BODY_25 xyz, NaN missing, "evidence": str | None}]};
    gt: {frame: [(>=15, 3)]}; frames: the frames to score (default: every GT frame; a frame absent
    from `predictions` has no prediction). In each frame predicted and GT people are matched by the
    Hungarian method on the mean error over the joints both have among the GT's 15; a pair is a
    match when that mean is < threshold_m (costs are clipped at threshold_m, so the assignment
    maximises matches first). MPJPE pools every compared joint of every matched pair; "measured"
    keeps the joints whose evidence letter is 'm' (pairs whose prediction carries evidence).
    Errors in mm; recall = matched GT / GT people, precision = matched / predicted people.
    """
    frames = sorted(gt) if frames is None else sorted(frames)
    pairs: list[tuple[np.ndarray, np.ndarray | None]] = []  # (15,) errors (NaN = not compared), measured mask
    n_gt = n_pred = gt_joints = covered = 0
    for f in frames:
        g = [np.asarray(x, dtype=np.float64) for x in gt.get(f, [])]
        p = list(predictions.get(f, []))
        n_gt += len(g)
        n_pred += len(p)
        if not g or not p:
            continue
        per = [[_pair_errors(np.asarray(q["joints"], dtype=np.float64), x) for q in p] for x in g]
        cost = np.full((len(g), len(p)), np.inf)
        for i in range(len(g)):
            for j in range(len(p)):
                if np.isfinite(per[i][j]).any():
                    cost[i, j] = np.nanmean(per[i][j])
        for i, j in zip(*linear_sum_assignment(np.minimum(cost, threshold_m))):
            if not cost[i, j] < threshold_m:
                continue
            e = per[i][j]
            valid_gt = np.isfinite(g[i][list(GT_JOINTS)]).all(-1)
            gt_joints += int(valid_gt.sum())
            covered += int((valid_gt & np.isfinite(e)).sum())
            ev = p[j].get("evidence")
            mask = np.array([k < len(ev) and ev[k] == "m" for k in GT_JOINTS]) & np.isfinite(e) if ev else None
            pairs.append((e, mask))

    def mm(values) -> float | None:
        values = np.asarray(list(values), dtype=np.float64)
        return float(values.mean() * 1000) if values.size else None

    def pooled(idx) -> list[float]:
        return [v for e, _ in pairs for v in e[list(idx)] if np.isfinite(v)]

    evid = [(e, m) for e, m in pairs if m is not None]
    compared = sum(int(np.isfinite(e).sum()) for e, _ in evid)
    return {
        "frames": len(frames),
        "threshold_m": threshold_m,
        "gt_people": n_gt,
        "predicted_people": n_pred,
        "matched": len(pairs),
        "recall": len(pairs) / n_gt if n_gt else None,
        "precision": len(pairs) / n_pred if n_pred else None,
        "mpjpe_mm": mm(pooled(GT_JOINTS)),
        "mpjpe_groups_mm": {name: mm(pooled(idx)) for name, idx in JOINT_GROUPS.items()},
        "gt_joints_covered": covered / gt_joints if gt_joints else None,
        "pairs_with_evidence": len(evid),
        "mpjpe_measured_mm": mm(v for e, m in evid for v in e[m]) if evid else None,
        "measured_fraction": sum(int(m.sum()) for _, m in evid) / compared if compared else None,
    }


def reprojection_errors(rig, people: Mapping[Any, np.ndarray], detections: Mapping[Any, Mapping[str, np.ndarray]],
                        min_confidence: float = CONFIDENT_2D) -> dict[str, dict]:
    """Body-keypoint reprojection error per camera.

    people: {key: (25, 3) BODY_25 xyz (NaN missing)}; detections: {key: {camera: (25, 3) x_px, y_px,
    conf}} (the 2D detections associated with that person in that frame); only joints that are
    finite in 3D and detected with conf >= min_confidence count. -> {camera: {"mean_px",
    "median_px", "n"}} plus "all" (every camera pooled).
    """
    per_cam: dict[str, list[float]] = {c: [] for c in rig.names}
    for key, X in people.items():
        X = np.asarray(X, dtype=np.float64)[:25]
        for cam, det in detections.get(key, {}).items():
            if cam not in per_cam:
                continue
            det = np.asarray(det, dtype=np.float64)[:25]
            uv = rig[cam].project(X)
            ok = np.isfinite(uv).all(-1) & (det[:, 2] >= min_confidence)
            per_cam[cam].extend(np.linalg.norm(uv[ok] - det[ok, :2], axis=-1).tolist())
    per_cam["all"] = [v for c in rig.names for v in per_cam[c]]
    return {c: {"mean_px": float(np.mean(v)) if v else None, "median_px": float(np.median(v)) if v else None, "n": len(v)}
            for c, v in per_cam.items()}


def bone_length_std(tracks: Mapping[Any, Sequence[np.ndarray]], min_frames: int = 10) -> dict:
    """tracks {id: [(25, 3) per frame]} -> {id: {"frames", "mean_std_mm", "per_bone_std_mm"}} for
    tracks with >= min_frames frames: per BONES entry the std over frames of its length (frames
    with both ends), averaged over bones."""
    out = {}
    for tid, seq in tracks.items():
        if len(seq) < min_frames:
            continue
        J = np.stack([np.asarray(x, dtype=np.float64)[:25] for x in seq])
        per_bone = {}
        for name, (a, b) in BONES.items():
            L = np.linalg.norm(J[:, a] - J[:, b], axis=-1)
            L = L[np.isfinite(L)]
            if L.size >= min_frames:
                per_bone[name] = float(L.std() * 1000)
        out[tid] = {"frames": len(seq), "per_bone_std_mm": per_bone,
                    "mean_std_mm": float(np.mean(list(per_bone.values()))) if per_bone else None}
    return out


def score_shelf(predictions: Mapping[int, Sequence[Mapping[str, Any]]], gt_path: Path, frames: int,
                reference, project) -> dict:
    """Shelf PCP/MPJPE of the first `frames` frames with the reference scorer (shelf_pcp.py module)
    and the project's (tools/bench_shelf.py module)."""
    _, gt_ref = reference.parse_skel_file(str(gt_path))
    gt_ref = gt_ref[:frames]
    pred_ref = [[reference.body25_to_shelf(p["joints"]) for p in predictions.get(f, [])] for f in range(len(gt_ref))]
    ref = reference.pcp(gt_ref, pred_ref)
    gt = [{a: s[:, :3] for a, s in f.items()} for f in project.read_skeleton_file(gt_path)[:frames]]
    preds = [{p["id"]: project.to_shelf15(p["joints"], project.BODY25_TO_SHELF) for p in predictions.get(f, [])}
             for f in range(len(gt))]
    ours = project.score(preds, gt)
    actors = list(project.EVAL_ACTORS)
    mine = {a: ours["per_actor"].get(a, {}) for a in actors}  # an actor absent from these frames: {}
    gt_frames = sum(m.get("frames", 0) for m in mine.values())
    missed = sum(m.get("missed", 0) for m in mine.values())
    ref_mpjpe = [ref[a]["mpjpe_mm"] for a in (0, 1, 2) if ref[a]["mpjpe_mm"] is not None]
    return {
        "reference": {"pcp_per_actor": [ref[a]["pcp"] for a in (0, 1, 2)], "pcp_average": ref["average"],
                      "mpjpe_mm_per_actor": [ref[a]["mpjpe_mm"] for a in (0, 1, 2)],
                      "mpjpe_mm": float(np.mean(ref_mpjpe)) if ref_mpjpe else None},
        "project": {"pcp_per_actor": [mine[a].get("pcp") for a in actors],
                    "pcp_average": ours["average_pcp"], "mpjpe_mm": ours["average_mpjpe_mm"],
                    "mpjpe_mm_per_actor": [mine[a].get("mpjpe_mm") for a in actors],
                    "id_switches": ours["id_switches"], "missed_frames": missed,
                    "missed_per_actor": [mine[a].get("missed") for a in actors]},
        "recall": (gt_frames - missed) / gt_frames if gt_frames else None,
        "id_switches": ours["id_switches"],
    }


# ---------------------------------------------------------------------------------------------
# running `streamcap run`

def command_line(flags: Sequence[str]) -> str:
    return "streamcap run " + shlex.join(list(flags))


def run_flags(flags: Sequence[str], jsonl: Path, on_frame: Callable | None = None) -> dict:
    """Run `streamcap run FLAGS --jsonl JSONL --quiet` in this process (the CLI's own config
    builder, streamcap.cli.config_for_run) -> {"command", "frames", "ms_per_frame", "fitter", "source"}."""
    from streamcap.cli import config_for_run
    from streamcap.session import run_session_async

    argv = [*flags, "--jsonl", str(jsonl), "--quiet"]
    config = config_for_run(argv)
    started: dict[str, float] = {}

    def on_start(outcome, pipeline) -> None:
        started["t"] = time.perf_counter()

    jsonl.parent.mkdir(parents=True, exist_ok=True)
    gc.collect()
    outcome = asyncio.run(run_session_async(config, on_frame=on_frame, on_start=on_start))
    elapsed = time.perf_counter() - started["t"]
    n = outcome.metrics.frames_out
    return {"command": command_line(argv), "frames": n, "ms_per_frame": 1000 * elapsed / n if n else None,
            "fitter": outcome.fitter, "source": outcome.source,
            "stage_ms_p50": {k: round(v, 2) for k, v in outcome.metrics.summary()["stage_ms_p50"].items()}}


def _guarded(label: str, fn: Callable[[], dict]) -> dict:
    """Run one benchmark run; an exception becomes {"error": ...} so the other runs still go."""
    try:
        return fn()
    except Exception as e:  # noqa: BLE001 - a benchmark reports and continues
        traceback.print_exc()
        print(f"bench_realdata: {label}: {type(e).__name__}: {e}", file=sys.stderr)
        return {"error": f"{type(e).__name__}: {e}"}


def _max_frames(args, dataset: str) -> list[str]:
    return ["--max-frames", str(QUICK_FRAMES[dataset])] if args.quick else []


def _extra(args) -> list[str]:
    return [x for s in args.set for x in ("--set", s)]


def bench_shelf(args) -> list[dict]:
    root = args.data / "shelf-4dassoc"
    ref_path = args.bench / "shelf_pcp.py"
    for need in (root / "calibration.json", root / "gt.txt", ref_path):
        if not need.exists():
            return [{"dataset": "shelf", "skipped": f"{need} not found"}]
    reference = _load_module("shelf_pcp", ref_path)
    project = _load_module("bench_shelf", REPO / "tools" / "bench_shelf.py")
    flags = ["--source", f"4da:{root}", *_max_frames(args, "shelf"), *_extra(args)]
    case = {"dataset": "shelf", "mode": "tracked", "views": "5", "runs": {}}
    for kind, extra in (("triangulated", ["--no-fit"]), ("fitted", [])):
        jsonl = args.out / f"shelf_{kind}.jsonl"

        def go(extra=extra, jsonl=jsonl):
            run = run_flags(flags + extra, jsonl)
            run["metrics"] = score_shelf(read_jsonl(jsonl), root / "gt.txt", run["frames"], reference, project)
            return run

        case["runs"][kind] = _guarded(f"shelf {kind}", go)
        _progress(case, kind)
    return [case]


def bench_pizza(args) -> list[dict]:
    root = args.data / "panoptic-pizza1-dev"
    calib, gt_path = root / "calibration" / "Calib.toml", root / "gt.jsonl"
    for need in (root / "openpose", calib, gt_path):
        if not need.exists():
            return [{"dataset": "pizza", "skipped": f"{need} not found"}]
    gt = read_pizza_gt(gt_path)
    out = []
    for mode in ("tracked", "independent"):
        for cameras in (None, PIZZA_SUBSET):
            flags = ["--source", f"openpose:{root / 'openpose'}", "--calibration", str(calib)]
            if cameras:
                flags += ["--cameras", ",".join(cameras)]
            if mode == "independent":
                flags.append("--independent-frames")
            flags += [*_max_frames(args, "pizza"), *_extra(args)]
            views = f"3 ({','.join(cameras)})" if cameras else "5"
            case = {"dataset": "pizza", "mode": mode, "views": views, "runs": {}}
            tag = f"pizza_{mode}_{len(cameras) if cameras else 5}v"
            for kind, extra in (("triangulated", ["--no-fit"]), ("fitted", [])):
                jsonl = args.out / f"{tag}_{kind}.jsonl"

                def go(extra=extra, jsonl=jsonl):
                    run = run_flags(flags + extra, jsonl)
                    pred = read_jsonl(jsonl)
                    run["metrics"] = score_snapshot_frames(pred, gt, frames=sorted(pred))
                    return run

                case["runs"][kind] = _guarded(f"{tag} {kind}", go)
                _progress(case, kind)
            out.append(case)
    return out


def bench_pose2sim(args) -> list[dict]:
    root = args.data / "pose2sim-demo"
    pose, calib = root / "single_person_balancing" / "pose", root / "calibration" / "Calib_qualisys.toml"
    for need in (pose, calib):
        if not need.exists():
            return [{"dataset": "pose2sim", "skipped": f"{need} not found"}]
    from streamcap.cameras.calibration import load_calibration

    rig = load_calibration(calib)
    flags = ["--source", f"openpose:{pose}", "--calibration", str(calib), "--layout", "body25b",
             "--set", "source.fps=60", *_max_frames(args, "pose2sim"), *_extra(args)]
    case = {"dataset": "pose2sim", "mode": "tracked", "views": str(len(rig)), "runs": {}}
    for kind, extra in (("triangulated", ["--no-fit"]), ("fitted", [])):
        jsonl = args.out / f"pose2sim_{kind}.jsonl"

        def go(extra=extra, jsonl=jsonl):
            dets: dict[tuple[int, int], dict[str, np.ndarray]] = {}

            def on_frame(result, metrics) -> None:  # the 2D detections the pipeline associated with each body
                for p in result.people:
                    dets[(result.frame.index, int(p.track_id))] = {
                        cam: result.frame.views[cam][i].keypoints[:25].copy()
                        for cam, i in p.detections.items() if 0 <= i < len(result.frame.views.get(cam, []))}

            run = run_flags(flags + extra, jsonl, on_frame=on_frame)
            pred = read_jsonl(jsonl)
            people = {(f, p["id"]): p["joints"] for f, ps in pred.items() for p in ps}
            tracks: dict[int, list[np.ndarray]] = {}
            for f in sorted(pred):
                for p in pred[f]:
                    tracks.setdefault(p["id"], []).append(p["joints"])
            bones = bone_length_std(tracks)
            longest = max(bones, key=lambda t: bones[t]["frames"]) if bones else None
            run["metrics"] = {"reprojection": reprojection_errors(rig, people, dets), "bones": bones,
                              "longest_track": longest, "tracks": len(tracks),
                              "bone_std_mm": bones[longest]["mean_std_mm"] if longest is not None else None}
            return run

        case["runs"][kind] = _guarded(f"pose2sim {kind}", go)
        _progress(case, kind)
    case["cameras"] = rig.names
    return [case]


def _progress(case: dict, kind: str) -> None:
    run = case["runs"][kind]
    state = run.get("error") or f"{run['frames']} frames, {run['ms_per_frame']:.1f} ms/frame"
    print(f"  {case['dataset']} {case['mode']} {case['views']} {kind}: {state}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# the table

def _f(v, digits: int = 1, pct: bool = False) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return f"{v * 100 if pct else v:.{digits}f}"


def _side(case: dict, get: Callable[[dict], Any], fmt=_f) -> tuple[str, str]:
    vals = []
    for kind in ("triangulated", "fitted"):
        run = case["runs"].get(kind, {})
        if "error" in run:
            vals.append("error")
            continue
        try:
            vals.append(fmt(get(run)))
        except (KeyError, TypeError, IndexError):
            vals.append("-")
    return vals[0], vals[1]


def _rows(case: dict) -> list[tuple[str, tuple[str, str]]]:
    m = lambda *keys: (lambda run: _dig(run["metrics"], keys))  # noqa: E731
    per = lambda *keys: (lambda run: "/".join(_f(v) for v in _dig(run["metrics"], keys)))  # noqa: E731
    ident = lambda s: s  # noqa: E731
    if case["dataset"] == "shelf":
        return [
            ("PCP % avg 1-3, reference", _side(case, m("reference", "pcp_average"))),
            ("PCP % avg 1-3, project", _side(case, m("project", "pcp_average"))),
            ("PCP % a1/a2/a3, reference", _side(case, per("reference", "pcp_per_actor"), ident)),
            ("PCP % a1/a2/a3, project", _side(case, per("project", "pcp_per_actor"), ident)),
            ("MPJPE mm, reference", _side(case, m("reference", "mpjpe_mm"))),
            ("MPJPE mm, project", _side(case, m("project", "mpjpe_mm"))),
            ("missed frames a1/a2/a3", _side(case, lambda r: "/".join("-" if v is None else str(v) for v in r["metrics"]["project"]["missed_per_actor"]), ident)),
        ]
    if case["dataset"] == "pizza":
        return [
            ("MPJPE mm, all joints", _side(case, m("mpjpe_mm"))),
            ("MPJPE mm, measured joints", _side(case, m("mpjpe_measured_mm"))),
            ("MPJPE mm head/arms/hips/legs", _side(case, lambda r: "/".join(_f(r["metrics"]["mpjpe_groups_mm"][g], 0) for g in JOINT_GROUPS), ident)),
            ("GT joints covered %", _side(case, m("gt_joints_covered"), lambda v: _f(v, 1, pct=True))),
        ]
    if case["dataset"] == "pose2sim":
        rows = [(f"reproj px mean, {c}", _side(case, m("reprojection", c, "mean_px"))) for c in case.get("cameras", [])]
        rows += [("reproj px mean, all", _side(case, m("reprojection", "all", "mean_px"))),
                 ("reproj px median, all", _side(case, m("reprojection", "all", "median_px"))),
                 ("bone length std mm (longest track)", _side(case, m("bone_std_mm")))]
        return rows
    return []


def _dig(d, keys):
    for k in keys:
        d = d[k]
    return d


def format_table(cases: list[dict]) -> str:
    head = ("dataset", "mode", "views", "metric", "triangulated", "fitted", "recall t/f", "precision t/f",
            "id sw t/f", "ms/frame t/f")
    lines = []
    for case in cases:
        if "skipped" in case:
            lines.append((case["dataset"], "skipped", "", case["skipped"], "", "", "", "", "", ""))
            continue
        rec = "/".join(_side(case, lambda r: r["metrics"]["recall"], lambda v: _f(v, 1, pct=True)))
        if case["dataset"] == "pizza":
            prec = "/".join(_side(case, lambda r: r["metrics"]["precision"], lambda v: _f(v, 1, pct=True)))
        else:
            prec = "-"
        idsw = "/".join(_side(case, lambda r: r["metrics"]["id_switches"], str)) if case["dataset"] == "shelf" else "-"
        if case["dataset"] == "pose2sim":
            rec = "-"
        ms = "/".join(_side(case, lambda r: r["ms_per_frame"], lambda v: _f(v, 0)))
        for k, (label, (t, f)) in enumerate(_rows(case)):
            first = k == 0
            lines.append((case["dataset"] if first else "", case["mode"] if first else "", case["views"] if first else "",
                          label, t, f, rec if first else "", prec if first else "", idsw if first else "", ms if first else ""))
    widths = [max(len(str(r[i])) for r in [head, *lines]) for i in range(len(head))]
    fmt = lambda r: "  ".join(str(v).ljust(w) if i < 4 else str(v).rjust(w) for i, (v, w) in enumerate(zip(r, widths)))  # noqa: E731
    return "\n".join([fmt(head), fmt(["-" * w for w in widths]), *map(fmt, lines)])


BENCHES = {"shelf": bench_shelf, "pizza": bench_pizza, "pose2sim": bench_pose2sim}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help=f"only a few frames of each case {QUICK_FRAMES}")
    ap.add_argument("--json", type=Path, help="write every case's runs, commands and metrics here")
    ap.add_argument("--only", default=",".join(BENCHES), help=f"comma-separated cases of {list(BENCHES)}")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a pipeline option for every run")
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the shared data folder (default ../shared/data)")
    ap.add_argument("--bench", type=Path, default=DEFAULT_BENCH, help="the reference scorers (default ../shared/bench)")
    ap.add_argument("--out", type=Path, default=REPO / "out" / "bench_realdata", help="where the runs' JSON Lines go")
    args = ap.parse_args(argv)
    only = [s.strip() for s in args.only.split(",") if s.strip()]
    unknown = [s for s in only if s not in BENCHES]
    if unknown:
        ap.error(f"--only: unknown case(s) {unknown}; expected some of {list(BENCHES)}")
    t0 = time.perf_counter()
    cases = []
    for name in only:
        print(f"bench_realdata: {name}", file=sys.stderr, flush=True)
        cases += BENCHES[name](args)
    total = time.perf_counter() - t0
    print(format_table(cases))
    print(f"\nmatch threshold {MATCH_THRESHOLD_M} m (pizza); reprojection: detections with confidence >= {CONFIDENT_2D} "
          f"(pose2sim); recall on Shelf = GT actor-frames (actors 1-3) with a match; {total:.0f} s in all"
          f"{' (--quick)' if args.quick else ''}; commands and JSON Lines: --json / {args.out}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"quick": args.quick, "match_threshold_m": MATCH_THRESHOLD_M,
                                         "confident_2d": CONFIDENT_2D, "joint_groups": JOINT_GROUPS,
                                         "set": args.set, "seconds": total, "cases": cases}, indent=1, default=_json_default))
    return 0


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


if __name__ == "__main__":
    sys.exit(run_tool("tools/bench_realdata.py", main))
