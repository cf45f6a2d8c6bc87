#!/usr/bin/env python
"""Benchmark of the multi-view body fitter on the synthetic studio's scenes with ground truth.

For every (scene, people, views) case it renders a take with the realistic detector (2 px noise,
outliers, occlusion), gives the fitter each frame's detections grouped per person by the studio's
labels (oracle association, so the numbers measure fitting alone) plus their robust triangulation,
and scores both solvers side by side against ground truth:

- MPJPE and PA-MPJPE (mm) for body (BODY_25), hands and face keypoints;
- acceleration error (mm/frame^2) of the body keypoints, next to per-frame triangulation's;
- bone-length std over time (mm), and capsule interpenetration depth between people (mm), plus the
  mesh check (fraction of A's vertices inside B) on a few frames;
- ms per frame (CPU time, median over frames after the first; whole, per person, per view), and
  the streaming solver's speed-up over the paper solver.

The paper solver (L-BFGS, three stages each frame) runs on the first `--paper-frames` frames only
(it is ~1000x slower); the table says so. Real data: `--shelf` fits the Shelf detections (body only,
via the real tracker) and reports PCP next to the triangulated skeletons' PCP (tools/bench_shelf.py's
scorer); `--pose2sim` fits the Pose2Sim demo subject and reports reprojection error per view.

    python tools/bench_fit.py [--quick] [--json out.json] [--shelf] [--pose2sim]
    python tools/bench_fit.py --split 4 8     # the streaming fitter's per-frame time split
"""

from __future__ import annotations

import os

# One BLAS thread: on this 2-core machine OpenBLAS's idle worker threads (woken by numpy in the
# triangulation between fits) spin on the core the fitter needs and double its time per frame.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from streamcap.body import load_model  # noqa: E402
from streamcap.body.collision import build_capsules, capsule_penetration, mesh_penetration, pose_capsules  # noqa: E402
from streamcap.cameras.triangulation import triangulate  # noqa: E402
from streamcap.fitting import FitterConfig, MultiPersonFitter, PersonObservation  # noqa: E402
from streamcap.keypoints import wholebody135 as wb  # noqa: E402
from streamcap.studio import render_scene  # noqa: E402
from streamcap.console import run_tool  # noqa: E402

PARTS = {"body": wb.BODY, "hands": slice(wb.LEFT_HAND.start, wb.RIGHT_HAND.stop), "face": wb.FACE}
BONES = [(1, 8), (2, 3), (3, 4), (5, 6), (6, 7), (9, 10), (10, 11), (12, 13), (13, 14), (2, 5), (9, 12)]


def oracle_observations(capture, f: int, min_views: int = 2) -> list[PersonObservation]:
    """Frame f's detections grouped by the studio's person labels, with their triangulation."""
    out = []
    for pid, kp2 in capture.labelled_keypoints2d(f).items():
        tri = triangulate(capture.rig, kp2, min_views=min_views, outlier_px=25.0, min_confidence=0.1)
        kp3 = np.concatenate([tri.points, tri.confidence[:, None]], axis=1)
        out.append(PersonObservation(pid, kp2, kp3))
    return out


def procrustes_aligned(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(N, 3) -> pred similarity-aligned to gt."""
    mp, mg = pred.mean(0), gt.mean(0)
    a, b = pred - mp, gt - mg
    u, s, vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(u @ vt))
    D = np.diag([1, 1, d])
    R = u @ D @ vt
    scale = (s * np.diag(D)).sum() / max((a * a).sum(), 1e-12)
    return scale * a @ R + mg


def errors(pred: np.ndarray, gt: np.ndarray, ok: np.ndarray) -> dict[str, float]:
    """pred/gt (135, 3), ok (135,) -> per part MPJPE and PA-MPJPE in mm."""
    out = {}
    for name, part in PARTS.items():
        m = ok[part] & np.isfinite(pred[part]).all(1)
        if m.sum() < 3:
            continue
        p, g = pred[part][m], gt[part][m]
        out[f"mpjpe_{name}"] = 1000 * float(np.linalg.norm(p - g, axis=1).mean())
        out[f"pa_mpjpe_{name}"] = 1000 * float(np.linalg.norm(procrustes_aligned(p, g) - g, axis=1).mean())
    return out


def accel_error(pred: np.ndarray, gt: np.ndarray) -> float:
    """pred/gt (F, K, 3) body keypoints over consecutive frames -> mean |a_pred - a_gt| mm/frame^2."""
    ap = pred[2:] - 2 * pred[1:-1] + pred[:-2]
    ag = gt[2:] - 2 * gt[1:-1] + gt[:-2]
    e = np.linalg.norm(ap - ag, axis=-1)
    return 1000 * float(np.nanmean(e)) if np.isfinite(e).any() else float("nan")


def run_case(model, scene: str, people: int, views: int, frames: int, seed: int, solver: str,
             frame_limit: int | None = None, mesh_frames: int = 0, config: dict | None = None,
             compare_frames: int = 0) -> dict:
    capture = render_scene(scene, num_people=people, num_views=views, num_frames=frames, seed=seed, model=model)
    cfg = FitterConfig(solver=solver, **(config or {}))
    fitter = MultiPersonFitter(model, capture.rig, cfg)
    n = frames if frame_limit is None else min(frames, frame_limit)
    per_frame, times, fitted_people = [], [], 0
    # the mesh check is slow: a few frames in the second half of the take (where the contact is)
    mesh_at = set(np.linspace(n // 2, n - 1, mesh_frames).astype(int).tolist()) if mesh_frames else set()
    traj_fit = {}
    traj_tri = {}
    traj_gt = {}
    pens, gt_pens = [], []
    statuses = {"fitted": 0, "predicted": 0, "rolled_back": 0}
    mesh = []
    for f in range(n):
        obs = oracle_observations(capture, f)
        t0 = time.process_time()  # CPU time: the machine's other core is shared with other work
        res = fitter.fit_frame(obs, capture.frames[f].timestamp_ns)
        times.append(time.process_time() - t0)
        fitted_people += len(obs)
        truth = capture.truth[f]
        ends = {}
        for o, r in zip(obs, res):
            statuses[r.status] += 1
            gt = truth.people[o.track_id].keypoints3d
            ok = gt[:, 3] > 0
            e = errors(r.keypoints3d[:, :3], gt[:, :3], ok & (r.keypoints3d[:, 3] > 0))
            e["tri_mpjpe_body"] = errors(np.where(o.keypoints3d[:, 3:] > 0, o.keypoints3d[:, :3], np.nan), gt[:, :3], ok).get("mpjpe_body", np.nan)
            e["frame"] = f
            per_frame.append(e)
            traj_fit.setdefault(o.track_id, {})[f] = r.keypoints3d[:25, :3]
            traj_tri.setdefault(o.track_id, {})[f] = np.where(o.keypoints3d[:25, 3:] > 0, o.keypoints3d[:25, :3], np.nan)
            traj_gt.setdefault(o.track_id, {})[f] = gt[:25, :3]
            if r.params:
                ends[o.track_id] = r
        if len(ends) >= 2:
            ids = sorted(ends)
            pens.append(_max_capsule_penetration(model, fitter, [ends[i].params for i in ids]))
            gt_pens.append(_max_capsule_penetration(model, fitter, [truth.people[i].params for i in ids]))
            if f in mesh_at:
                mesh.append(_mesh_check(model, ends[ids[0]].params, ends[ids[1]].params))
    acc_fit, acc_tri, bone_std = [], [], []
    for pid in traj_fit:
        fs = sorted(traj_fit[pid])
        run = [f for f in fs if f - fs[0] == fs.index(f)]  # the first consecutive run
        if len(run) >= 3:
            P = np.stack([traj_fit[pid][f] for f in run])
            T = np.stack([traj_tri[pid][f] for f in run])
            G = np.stack([traj_gt[pid][f] for f in run])
            acc_fit.append(accel_error(P, G))
            acc_tri.append(accel_error(T, G))
            bl = np.stack([np.linalg.norm(P[:, a] - P[:, b], axis=-1) for a, b in BONES], 1)
            bone_std.append(1000 * float(bl.std(0).mean()))
    keys = sorted({k for e in per_frame for k in e} - {"frame"})
    agg = {k: float(np.nanmean([e.get(k, np.nan) for e in per_frame])) for k in keys}
    # median over the frames after the first (births): robust to other processes' load spikes
    ms = 1000 * float(np.median(times[1:] if len(times) > 1 else times))
    agg.update(ms_per_frame=ms, ms_per_person=ms / max(1, fitted_people / n), ms_per_view=ms / views,
               accel_fit=float(np.nanmean(acc_fit)) if acc_fit else float("nan"),
               accel_tri=float(np.nanmean(acc_tri)) if acc_tri else float("nan"),
               bone_std_mm=float(np.mean(bone_std)) if bone_std else float("nan"),
               capsule_pen_mm=float(np.mean(pens)) if pens else 0.0,
               capsule_pen_truth_mm=float(np.mean(gt_pens)) if gt_pens else 0.0, frames=n, statuses=statuses)
    if compare_frames:
        agg["mpjpe_body_first_frames"] = float(np.nanmean([e.get("mpjpe_body", np.nan) for e in per_frame if e["frame"] < compare_frames]))
    if mesh:
        agg["mesh_inside_fraction"] = float(np.mean([m["inside_fraction"] for m in mesh]))
        agg["mesh_max_depth_mm"] = 1000 * float(np.mean([m["max_depth_m"] for m in mesh]))
    return agg


def _observations_from_tracker(result, frame, rig) -> list[PersonObservation]:
    """Tracker output -> fitter input (the engine's EngineFitter does the same)."""
    obs = []
    for p in result.observed:
        kp2 = np.zeros((len(rig), 135, 3))
        for cam, idx in p.detections.items():
            kp2[rig.index(cam)] = frame.views[cam][idx].keypoints
        obs.append(PersonObservation(p.track_id, kp2, p.keypoints3d, p.root_velocity))
    return obs


def run_shelf(model, data: Path, frames: int | None) -> dict:
    """Fit the Shelf detections (body only) through the real tracker; PCP of the fitted model's
    joints next to the triangulated skeletons' PCP, both scored by tools/bench_shelf.py."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import bench_shelf as bs
    from streamcap.io.fourdassoc import load_fourdassoc_dataset, read_skeleton_file
    from streamcap.tracking import Tracker

    rig, seq = load_fourdassoc_dataset(data)
    n = len(seq) if frames is None else min(frames, len(seq))
    tracker = Tracker(rig)
    body_only = ((((1.0, 0.0, 0.0), 10.0, 10.0), ((1.0, 0.0, 0.0), 3.0, 30.0), ((1.0, 0.0, 0.0), 1.0, 100.0)))
    fitter = MultiPersonFitter(model, rig, FitterConfig(stages=body_only))
    tri, fit, times, statuses = [], [], [], {"fitted": 0, "predicted": 0, "rolled_back": 0}
    for i in range(n):
        frame = seq[i]
        r = tracker.step(frame)
        obs = _observations_from_tracker(r, frame, rig)
        t0 = time.perf_counter()
        res = fitter.fit_frame(obs, frame.timestamp_ns) if obs else []
        times.append(time.perf_counter() - t0)
        tri.append({p.track_id: bs.to_shelf15(p.keypoints3d[:25, :3], bs.BODY25_TO_SHELF) for p in r.observed})
        f = {}
        for o, q in zip(obs, res):
            statuses[q.status] += 1
            kp = np.where(q.keypoints3d[:25, 3:] > 0, q.keypoints3d[:25, :3], np.nan)
            f[o.track_id] = bs.to_shelf15(kp, bs.BODY25_TO_SHELF)
        fit.append(f)
    gt_all = read_skeleton_file(data / "gt.txt")
    gt = [{a: s_[:, :3] for a, s_ in fr.items()} for fr in gt_all[:n]]
    t, f_ = bs.score(tri, gt), bs.score(fit, gt)
    return {"frames": n, "pcp_triangulated": t["average_pcp"], "pcp_fitted": f_["average_pcp"],
            "mpjpe_triangulated_mm": t["average_mpjpe_mm"], "mpjpe_fitted_mm": f_["average_mpjpe_mm"],
            "per_actor_pcp_fitted": {a: v["pcp"] for a, v in f_["per_actor"].items()},
            "per_actor_pcp_triangulated": {a: v["pcp"] for a, v in t["per_actor"].items()},
            "ms_per_frame": 1000 * float(np.mean(times)), "statuses": statuses}


def run_pose2sim(model, root: Path) -> dict:
    """Fit the Pose2Sim demo subject (real BODY_25B detections, 4 views) through the real tracker;
    mean reprojection error of the fitted body keypoints per view over confident detections."""
    from streamcap.cameras.calibration import load_calibration
    from streamcap.io.openpose import read_openpose_folder
    from streamcap.tracking import Tracker

    rig = load_calibration(root / "calibration" / "Calib_qualisys.toml")
    seq = read_openpose_folder(root / "single_person_balancing" / "pose", rig, layout="body25b")
    tracker = Tracker(rig)
    fitter = MultiPersonFitter(model, rig, FitterConfig())
    err = {name: [] for name in rig.names}
    tri_err = {name: [] for name in rig.names}
    statuses = {"fitted": 0, "predicted": 0, "rolled_back": 0}
    n = 0
    for frame in seq:
        n += 1
        r = tracker.step(frame)
        confirmed = [p for p in r.observed if p.status == "confirmed"]
        obs = _observations_from_tracker(type("R", (), {"observed": confirmed})(), frame, rig)
        for o, q in zip(obs, fitter.fit_frame(obs, frame.timestamp_ns) if obs else []):
            statuses[q.status] += 1
            if q.status != "fitted":
                continue
            uv = rig.project(q.keypoints3d[:25, :3])
            tri = rig.project(np.nan_to_num(o.keypoints3d[:25, :3]))
            for v, name in enumerate(rig.names):
                ok = (o.keypoints2d[v, :25, 2] > 0.3) & (q.keypoints3d[:25, 3] > 0)
                if ok.any():
                    err[name].append(float(np.linalg.norm(uv[v, ok] - o.keypoints2d[v, :25][ok, :2], axis=1).mean()))
                okt = ok & (o.keypoints3d[:25, 3] > 0)
                if okt.any():
                    tri_err[name].append(float(np.linalg.norm(tri[v, okt] - o.keypoints2d[v, :25][okt, :2], axis=1).mean()))
    return {"frames": n, "statuses": statuses,
            "reprojection_px_fitted": {k: float(np.mean(v)) if v else float("nan") for k, v in err.items()},
            "reprojection_px_triangulated": {k: float(np.mean(v)) if v else float("nan") for k, v in tri_err.items()}}


def _max_capsule_penetration(model, fitter, params: list[dict]) -> float:
    """Deepest capsule penetration (mm) between any two of the people with these SMPL-X params."""
    S, E = fitter.num_betas, fitter.num_coeffs - fitter.num_betas
    caps, ends = [], []
    with torch.no_grad():
        for pr in params:
            caps.append(build_capsules(model.data, pr["betas"][:S]))
            pose = torch.as_tensor(np.concatenate([pr["global_orient"], pr["body_pose"], pr["jaw_pose"], pr["leye_pose"],
                                                   pr["reye_pose"], pr["left_hand_pose"], pr["right_hand_pose"]]).reshape(1, 55, 3))
            coeffs = torch.as_tensor(np.concatenate([pr["betas"][:S], pr["expression"][:E]]))[None]
            st = fitter.kin.forward(pose.double(), torch.as_tensor(pr["transl"]).double()[None], coeffs.double())
            ends.append(pose_capsules(caps[-1], st.rot_world, st.joints))
    worst = 0.0
    for a in range(len(params)):
        for b in range(a + 1, len(params)):
            worst = max(worst, float(capsule_penetration(ends[a], caps[a].radius, ends[b], caps[b].radius).max()))
    return 1000 * worst


def _mesh_check(model, pa: dict, pb: dict) -> dict:
    with torch.no_grad():
        vs = []
        for p in (pa, pb):
            t = {k: torch.as_tensor(v, dtype=model.dtype)[None] for k, v in p.items()}
            vs.append(model(**t).vertices[0].numpy().astype(np.float64))
    return mesh_penetration(vs[0], vs[1], model.faces.numpy())


def time_split(model, scene: str, people: int, views: int, frames: int) -> dict:
    """The streaming fitter's per-frame CPU time split over frames 2..frames of a take: each
    compiled kernel (and the LM step) timed where the solver calls it, `solve_lm` as a whole, the
    rest of fit_frame. -> {part: ms per frame}, plus "median_ms" (whole frame)."""
    import streamcap.fitting.fitter as fitter_mod
    import streamcap.fitting.kinematics as kin_mod
    import streamcap.fitting.solver as solver_mod
    capture = render_scene(scene, num_people=people, num_views=views, num_frames=frames, seed=0, model=model)
    fitter = MultiPersonFitter(model, capture.rig, FitterConfig(solver="streaming"))
    spent: dict[str, float] = {}
    saved = []

    def timed(module, name, label):
        fn = getattr(module, name)
        saved.append((module, name, fn))

        def wrapper(*a, **k):
            t0 = time.process_time()
            out = fn(*a, **k)
            key = label(a) if callable(label) else label
            spent[key] = spent.get(key, 0.0) + time.process_time() - t0
            return out
        setattr(module, name, wrapper)

    kernels = {"LM steps (damped_step)": (solver_mod, "damped_step"),
               "kinematic Jacobians": (kin_mod, "kinematic_jacobians"), "forward passes": (kin_mod, "keypoint_forward"),
               "collision contacts": (solver_mod, "pairwise_penetration"), "posed capsules": (solver_mod, "pose_capsules_batch"),
               "collision rows": (solver_mod, "collision_system"), "priors, shape, smoothness": (solver_mod, "prior_system")}
    timed(solver_mod, "data_system", lambda a: "data term J^T H J (data_system)" if a[6] else "last trial's data energy")
    for label, where in kernels.items():
        timed(*where, label)
    timed(fitter_mod, "solve_lm", "solve_lm")
    obs = [oracle_observations(capture, f) for f in range(frames)]
    total = []
    try:
        fitter.fit_frame(obs[0], capture.frames[0].timestamp_ns)
        spent.clear()
        for f in range(1, frames):
            t0 = time.process_time()
            fitter.fit_frame(obs[f], capture.frames[f].timestamp_ns)
            total.append(time.process_time() - t0)
    finally:
        for module, name, fn in saved:
            setattr(module, name, fn)
    n = len(total)
    out = {k: 1000 * v / n for k, v in spent.items() if k != "solve_lm"}
    out["glue inside solve_lm"] = 1000 * spent["solve_lm"] / n - sum(out.values())
    out["fitter outside solve_lm"] = 1000 * (sum(total) - spent["solve_lm"]) / n
    out["median_ms"] = 1000 * float(np.median(total))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="few cases, few frames")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--paper-frames", type=int, default=3)
    ap.add_argument("--scene", default="hug")
    ap.add_argument("--json", default="out/bench_fit.json")
    ap.add_argument("--model", default="default")
    ap.add_argument("--no-paper", action="store_true")
    ap.add_argument("--shelf", action="store_true")
    ap.add_argument("--shelf-frames", type=int, default=None)
    ap.add_argument("--cases", choices=("all", "quick", "none"), default=None,
                    help="synthetic cases: all (default), quick (2 people, 8 and 2 views) or none (real data only)")
    ap.add_argument("--pose2sim", action="store_true")
    ap.add_argument("--iterations", type=int, default=FitterConfig.iterations, help="streaming LM iterations per frame")
    ap.add_argument("--smooth", type=float, nargs=2, default=(FitterConfig.smooth_pose, FitterConfig.smooth_transl),
                    metavar=("POSE", "TRANSL"), help="streaming pose smoothness weights")
    ap.add_argument("--pose-velocity", type=float, default=FitterConfig.pose_velocity,
                    help="streaming: fraction of the pose rate carried into the prediction")
    ap.add_argument("--split", type=int, nargs=2, metavar=("PEOPLE", "VIEWS"),
                    help="only the streaming fitter's per-frame time split on one case")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    model = load_model(args.model, num_betas=10, num_expression=10)
    if args.split:
        split = time_split(model, args.scene, *args.split, args.frames)
        print(f"{args.scene} {args.split[0]}p x {args.split[1]}v streaming, frames 2-{args.frames}: "
              f"median {split.pop('median_ms'):.2f} ms/frame; mean ms/frame per part:")
        for part, ms in sorted(split.items(), key=lambda kv: -kv[1]):
            print(f"  {part:36s} {ms:6.2f}")
        return 0
    if args.cases == "none":
        cases, frames = [], 0
    elif args.quick or args.cases == "quick":
        cases = [(args.scene, 2, 8), (args.scene, 2, 2)]
        frames = min(args.frames, 30)
    else:
        cases = [(args.scene, p, v) for p in (1, 2, 4) for v in (2, 4, 8, 12)]
        frames = args.frames
    rows = []
    for scene, p, v in cases:
        row = {"scene": scene, "people": p, "views": v}
        cfg = {"iterations": args.iterations, "smooth_pose": args.smooth[0], "smooth_transl": args.smooth[1],
               "pose_velocity": args.pose_velocity}
        row["streaming"] = run_case(model, scene, p, v, frames, 0, "streaming", mesh_frames=2 if p >= 2 else 0, config=cfg,
                                    compare_frames=0 if args.no_paper else args.paper_frames)
        if not args.no_paper:
            row["paper"] = run_case(model, scene, p, v, frames, 0, "paper", frame_limit=args.paper_frames)
            row["speedup"] = row["paper"]["ms_per_frame"] / row["streaming"]["ms_per_frame"]
        rows.append(row)
        _print_row(row)
    out = {"cases": rows}
    data = Path(__file__).resolve().parents[2] / "shared" / "data"
    if args.shelf:
        out["shelf"] = run_shelf(model, data / "shelf-4dassoc", args.shelf_frames)
        sh = out["shelf"]
        print(f"Shelf ({sh['frames']} frames, body only): PCP fitted {sh['pcp_fitted']:.1f} % vs triangulated "
              f"{sh['pcp_triangulated']:.1f} %; MPJPE {sh['mpjpe_fitted_mm']:.1f} vs {sh['mpjpe_triangulated_mm']:.1f} mm; "
              f"{sh['ms_per_frame']:.1f} ms/frame {sh['statuses']}")
    if args.pose2sim:
        out["pose2sim"] = run_pose2sim(model, data / "pose2sim-demo")
        ps = out["pose2sim"]
        print(f"Pose2Sim subject ({ps['frames']} frames) reprojection px per view, fitted: "
              + ", ".join(f"{k} {v:.1f}" for k, v in ps["reprojection_px_fitted"].items())
              + " | triangulated: " + ", ".join(f"{k} {v:.1f}" for k, v in ps["reprojection_px_triangulated"].items())
              + f" {ps['statuses']}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=1))
    print(f"wrote {args.json}")
    return 0


def _print_row(row: dict) -> None:
    head = f"{row['scene']:>9} {row['people']}p {row['views']:>2}v"
    for solver in ("streaming", "paper"):
        r = row.get(solver)
        if r is None:
            continue
        same = f" (first frames {r['mpjpe_body_first_frames']:.1f})" if "mpjpe_body_first_frames" in r else ""
        print(f"{head} {solver:>9} [{r['frames']:>3} fr] body {r.get('mpjpe_body', np.nan):6.1f} mm (PA {r.get('pa_mpjpe_body', np.nan):5.1f}){same} "
              f"hands {r.get('mpjpe_hands', np.nan):6.1f} face {r.get('mpjpe_face', np.nan):6.1f} | tri body {r.get('tri_mpjpe_body', np.nan):6.1f} | "
              f"accel {r['accel_fit']:5.2f} (tri {r['accel_tri']:5.2f}) bone std {r['bone_std_mm']:5.2f} pen {r['capsule_pen_mm']:5.1f} (truth {r.get('capsule_pen_truth_mm', 0):4.1f}) mm | "
              f"{r['ms_per_frame']:8.1f} ms/frame {r['ms_per_person']:7.1f}/person {r['ms_per_view']:6.2f}/view {r['statuses']}", flush=True)
    if "speedup" in row:
        print(f"{head} streaming is {row['speedup']:.0f}x faster than paper", flush=True)


if __name__ == "__main__":
    sys.exit(run_tool("tools/bench_fit.py", main))
