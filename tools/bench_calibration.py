#!/usr/bin/env python
"""Benchmark streamcap calibrate against known truth and a reference calibration; tables + JSON.

    python tools/bench_calibration.py [--cameras 4 8] [--size 960x720] [--json bench_calibration.json] [--skip-real]

1. Board calibration on synthetic renders: a ChArUco board (7x5 squares of 0.12 m, 0.09 m
   markers) rendered through 4-8 cameras with their own focal lengths, principal points and
   distortion (exact inverse-mapped distortion, 2x supersampling, blur 0.7 px, noise 2 grey
   levels, occluders, boards partly out of view); the first frame has the board on the floor.
   Errors per camera (the worst camera shown) after a rigid alignment onto the truth ("rig") and
   as written, in the world the floor board defines ("world"); targets: focal 0.5 %, principal
   point 2 px, rotation 0.2 deg, position 5 mm. BA RMS (2D, px) against the detections' own RMS
   error vs the true corners, and against injected Gaussian corner noise (true corners + 0.3 px
   per coordinate: 0.42 px 2D); target ratio <= 1.2.
2. Refinement from people on the Pose2Sim demo (real OpenPose BODY_25B detections of one person
   balancing, 4 cameras, 100 frames at 60 fps; Qualisys calibration as the reference): distance of
   the refined calibration to Qualisys's, reprojection median before/after; also from a perturbed
   Qualisys calibration (1 deg, 3 cm per camera but the first).
   The solve's residual evaluations and the size of its Jacobian: as a dense matrix (what an
   exact trust-region solve needs) and as the sparse matrix it is.
3. Time offsets: synthetic walker (4 cameras, 300 frames at 30 fps, offsets of 2.4, -5.7, 11.3
   frames, 1.5 px noise) and the Pose2Sim demo (Qualisys-synchronised: truth 0) with injected
   whole-frame shifts, with the Qualisys calibration as given and refined on the way
   (--refine-calibration).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from streamcap.calibrate import synthetic as S  # noqa: E402
from streamcap.calibrate.board import BoardDetector, BoardSpec, BoardView  # noqa: E402
from streamcap.calibrate.board_rig import calibrate_board_rig  # noqa: E402
from streamcap.calibrate.kernels import rotation_matrices  # noqa: E402
from streamcap.calibrate.people import FOCAL_PRIOR_PCT, body_observations, refine_from_people  # noqa: E402
from streamcap.calibrate.sync import estimate_offsets, estimate_offsets_refining  # noqa: E402
from streamcap.cameras import load_calibration  # noqa: E402
from streamcap.cameras.camera import Camera, Rig  # noqa: E402
from streamcap.io.openpose import read_openpose_folder  # noqa: E402

SPEC = BoardSpec("charuco", (7, 5), 0.12, 0.09, "DICT_4X4_50")
POSE2SIM = Path(__file__).resolve().parents[2] / "shared" / "data" / "pose2sim-demo"
CORNER_NOISE_PX = 0.3


def worst(errors: dict) -> dict:
    keys = next(iter(errors.values())).keys()
    return {k: max(e[k] for e in errors.values()) for k in keys}


def synthetic_board(num_cameras: int, size: tuple[int, int], seed: int) -> dict:
    rig = S.ring_rig(num_cameras, size=size, radius=2.3 if num_cameras <= 4 else 2.6, seed=seed)
    poses = S.board_poses(SPEC, rig, near_per_camera=8, shared=4 * num_cameras, seed=seed + 1)
    det = BoardDetector(SPEC)
    t0 = time.perf_counter()
    views = {c.name: {} for c in rig}
    for f, images in S.render_take(SPEC, rig, poses, seed=seed):
        for name, image in images.items():
            v = det.detect(image)
            if v is not None:
                views[name][f] = v
    t_detect = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = calibrate_board_rig(SPEC, views, {c.name: c.size for c in rig})
    t_solve = time.perf_counter() - t0
    det_err = np.concatenate([v.corners - S.true_corners(SPEC, rig[c], poses[f])[v.ids] for c, vs in views.items() for f, v in vs.items()])
    det_rms = float(np.sqrt((det_err**2).sum(1).mean()))
    # the same poses, true corners + Gaussian noise (the views the detector found)
    rng = np.random.default_rng(seed)
    noisy = {c: {f: BoardView(v.ids, S.true_corners(SPEC, rig[c], poses[f])[v.ids] + rng.normal(0, CORNER_NOISE_PX, v.corners.shape))
                 for f, v in vs.items()} for c, vs in views.items()}
    res_noise = calibrate_board_rig(SPEC, noisy, {c.name: c.size for c in rig})
    return {
        "cameras": num_cameras, "size": list(size), "frames": len(poses),
        "views": sum(len(v) for v in views.values()),
        "rig": worst(S.rig_errors(res.rig, rig, align=True)), "world": worst(S.rig_errors(res.rig, rig)),
        "ba_rms_px": res.rms_px, "detection_rms_px": det_rms, "ratio": res.rms_px / det_rms,
        "noise_rig": worst(S.rig_errors(res_noise.rig, rig, align=True)),
        "noise_ba_rms_px": res_noise.rms_px, "noise_injected_px": CORNER_NOISE_PX * np.sqrt(2),
        "noise_ratio": res_noise.rms_px / (CORNER_NOISE_PX * np.sqrt(2)),
        "render_detect_s": t_detect, "solve_s": t_solve, "solver": res.solver,
        # the Jacobian as a dense float64 matrix vs as CSR (float64 values, int32 column indices, row pointers)
        "dense_jacobian_mb": res.solver["residuals"] * res.solver["parameters"] * 8 / 1e6,
        "sparse_jacobian_mb": (res.solver["jacobian_nonzeros"] * 12 + (res.solver["residuals"] + 1) * 4) / 1e6,
    }


def pose2sim_refinement() -> list[dict]:
    qualisys = load_calibration(POSE2SIM / "calibration" / "Calib_qualisys.toml")
    frames = list(read_openpose_folder(POSE2SIM / "single_person_balancing" / "pose", qualisys, layout="body25b", fps=60))
    rng = np.random.default_rng(3)
    perturbed = Rig(tuple(c if i == 0 else Camera(c.name, c.K, c.dist, rotation_matrices(rng.normal(0, np.radians(1) / np.sqrt(3), 3)) @ c.R,
                                                  c.t + rng.normal(0, 0.03 / np.sqrt(3), 3), c.size) for i, c in enumerate(qualisys)))
    rows = []
    for name, start, focal, prior in (("from Qualisys", qualisys, False, FOCAL_PRIOR_PCT),
                                      (f"Qualisys, + focal (prior {FOCAL_PRIOR_PCT:g} %)", qualisys, True, FOCAL_PRIOR_PCT),
                                      ("Qualisys, + focal, no prior", qualisys, True, 1e9),
                                      ("from perturbed Qualisys", perturbed, False, FOCAL_PRIOR_PCT)):
        t0 = time.perf_counter()
        obs = body_observations(start, frames)
        r = refine_from_people(start, obs, focal=focal, focal_prior_pct=prior)
        rows.append({"case": name, "frames": r.frames, "observations": r.observations,
                     "start_vs_qualisys": worst(S.rig_errors(start, qualisys)), "refined_vs_qualisys": worst(S.rig_errors(r.rig, qualisys)),
                     "refined_vs_qualisys_aligned": worst(S.rig_errors(r.rig, qualisys, align=True)),
                     "before_px": r.before_px, "after_px": r.after_px, "seconds": time.perf_counter() - t0})
    return rows


def sync_rows(skip_real: bool) -> list[dict]:
    rows = []
    rig = S.ring_rig(4, radius=2.3)
    truth = {"cam01": 0.0, "cam02": 2.4, "cam03": -5.7, "cam04": 11.3}
    frames = S.body_frames(rig, S.walking_body(300, 30.0, seed=4), 30.0, truth, seed=5)
    for name, r in (("synthetic walker, speed correlation", None), ("synthetic walker, epipolar (with calibration)", rig)):
        est = estimate_offsets(frames, rig.names, rig=r)
        rows.append({"case": name, "truth": truth, "estimate": {c: o.offset_frames for c, o in est.items()},
                     "confidence": {c: o.confidence for c, o in est.items()},
                     "max_error_frames": max(abs(est[c].offset_frames - truth[c]) for c in truth)})
    if not skip_real:
        qualisys = load_calibration(POSE2SIM / "calibration" / "Calib_qualisys.toml")
        for shifts in ({}, {"cam_02": 7, "cam_03": -4}):
            frames = list(read_openpose_folder(POSE2SIM / "single_person_balancing" / "pose", qualisys, layout="body25b", fps=60,
                                               frame_shifts=shifts))
            truth = {c: -float(shifts.get(c, 0)) for c in qualisys.names}
            for how in ("epipolar", "epipolar, --refine-calibration"):
                if how == "epipolar":
                    est = estimate_offsets(frames, qualisys.names, rig=qualisys, max_lag=20)
                else:
                    est, _ = estimate_offsets_refining(frames, qualisys.names, None, 20, qualisys)
                rows.append({"case": f"Pose2Sim demo, {how}, injected shifts {shifts or 'none'}", "truth": truth,
                             "estimate": {c: o.offset_frames for c, o in est.items()}, "confidence": {c: o.confidence for c, o in est.items()},
                             "max_error_frames": max(abs(est[c].offset_frames - truth[c]) for c in truth)})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cameras", type=int, nargs="+", default=[4, 8])
    ap.add_argument("--size", default="960x720")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", metavar="PATH")
    ap.add_argument("--skip-real", action="store_true", help="skip the Pose2Sim demo rows")
    args = ap.parse_args(argv)
    size = tuple(int(v) for v in args.size.split("x"))
    out = {"board": [], "refine": [], "sync": []}

    print("1. board calibration, synthetic renders (worst camera; rig: rigidly aligned, world: as written)")
    print(f"{'cams':>4} {'views':>5} | {'focal %':>7} {'pp px':>6} {'rot deg':>7} {'pos mm':>6} | {'world rot':>9} {'world mm':>8} | "
          f"{'BA RMS':>6} {'det RMS':>7} {'ratio':>5} | {'noise: BA/inj':>13} {'rot':>5} {'mm':>5} | {'solve s':>7} {'evals':>5} "
          f"{'J dense MB':>10} {'J sparse MB':>11}")
    for v in args.cameras:
        r = synthetic_board(v, size, args.seed)
        out["board"].append(r)
        g, w, n = r["rig"], r["world"], r["noise_rig"]
        print(f"{v:>4} {r['views']:>5} | {g['focal_pct']:>7.3f} {g['principal_px']:>6.2f} {g['rotation_deg']:>7.3f} {g['position_mm']:>6.2f} | "
              f"{w['rotation_deg']:>9.3f} {w['position_mm']:>8.2f} | {r['ba_rms_px']:>6.3f} {r['detection_rms_px']:>7.3f} {r['ratio']:>5.2f} | "
              f"{r['noise_ba_rms_px']:>5.3f}/{r['noise_injected_px']:.3f} {r['noise_ratio']:>4.2f}x"[:-1] + "x" +
              f" {n['rotation_deg']:>5.3f} {n['position_mm']:>5.2f} | {r['solve_s']:>7.1f} {r['solver']['evaluations']:>5} "
              f"{r['dense_jacobian_mb']:>10.1f} {r['sparse_jacobian_mb']:>11.2f}", flush=True)

    if not args.skip_real:
        if not POSE2SIM.is_dir():
            print(f"(no Pose2Sim demo at {POSE2SIM}: refinement rows skipped)")
        else:
            print("\n2. refinement from people, Pose2Sim demo (worst camera vs Qualisys)")
            print(f"{'case':<32} {'frames':>6} {'obs':>5} | {'start deg/mm':>14} | {'refined deg/mm':>15} {'aligned deg/mm':>15} {'focal %':>7} | "
                  f"{'median px before -> after':>26}")
            for r in pose2sim_refinement():
                out["refine"].append(r)
                s, q, a = r["start_vs_qualisys"], r["refined_vs_qualisys"], r["refined_vs_qualisys_aligned"]
                print(f"{r['case']:<32} {r['frames']:>6} {r['observations']:>5} | {s['rotation_deg']:>5.2f} / {s['position_mm']:>6.1f} | "
                      f"{q['rotation_deg']:>6.2f} / {q['position_mm']:>6.1f} {a['rotation_deg']:>6.2f} / {a['position_mm']:>6.1f} {q['focal_pct']:>7.2f} | "
                      f"{r['before_px']['median']:>11.2f} -> {r['after_px']['median']:.2f}", flush=True)

    print("\n3. time offsets (frames)")
    for r in sync_rows(args.skip_real or not POSE2SIM.is_dir()):
        out["sync"].append(r)
        est = ", ".join(f"{c} {r['estimate'][c]:+.2f} (truth {r['truth'][c]:+.1f}, conf {r['confidence'][c]:.2f})" for c in r["truth"])
        print(f"{r['case']}: max error {r['max_error_frames']:.2f}: {est}", flush=True)

    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
