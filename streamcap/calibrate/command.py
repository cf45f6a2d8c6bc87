"""`streamcap calibrate board | refine | floor | sync`: the command-line face of streamcap.calibrate.

Outputs are written only when everything succeeded (a file at a time through a temporary name),
so a failed run never leaves a calibration that looks complete.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from streamcap.calibrate.board import BoardDetector, BoardError, BoardSpec, load_board, parse_squares
from streamcap.calibrate.board_rig import calibrate_board_rig
from streamcap.calibrate.media import camera_inputs, detect_take
from streamcap.calibrate.people import FOCAL_PRIOR_PCT, body_observations, floor_from_feet, refine_from_people
from streamcap.calibrate.report import draw_rig
from streamcap.calibrate.sync import MIN_CONFIDENCE, estimate_offsets, estimate_offsets_refining
from streamcap.cameras.calibration import FORMATS, CalibrationError, load_calibration, save_calibration
from streamcap.cameras.camera import Rig
from streamcap.cameras.time_offsets import save_time_offsets
from streamcap.io.openpose import read_openpose_folder

# a focal length that people refinement moves further than this is not determined by the session
FOCAL_CHANGE_WARN_PCT = 3.0


def _output_format(args) -> str:
    """--format, or the format --out implies (.toml: Pose2Sim; no suffix: an EasyMocap folder); checked before any work."""
    if args.format:
        if args.format not in FORMATS:
            raise CalibrationError(f"--format {args.format!r}: expected one of {', '.join(FORMATS)}")
        return args.format
    out = Path(args.out)
    if out.suffix.lower() == ".toml":
        return "pose2sim"
    if out.suffix == "":
        return "easymocap"
    raise CalibrationError(f"--out {out}: give --format ({', '.join(FORMATS)}) for a {out.suffix} file")


def write_calibration(rig: Rig, out: str | Path, fmt: str) -> None:
    """save_calibration through a temporary folder, moved into place only once complete."""
    out = Path(out)
    target = out.parent if fmt != "easymocap" else out
    target.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target) as tmp:
        staged = Path(tmp) / ("calib" if fmt == "easymocap" else out.name)
        save_calibration(rig, staged, fmt)
        if fmt == "easymocap":
            for name in ("intri.yml", "extri.yml"):
                os.replace(staged / name, out / name)
        else:
            os.replace(staged, out)


def _report_prefix(args) -> Path:
    if args.report:
        return Path(args.report)
    out = Path(args.out)
    return (out / "report") if _output_format(args) == "easymocap" else out.with_name(out.stem + "_report")


def _write_report(prefix: Path, data: dict, image: np.ndarray) -> None:
    prefix.parent.mkdir(parents=True, exist_ok=True)
    Path(str(prefix) + ".json").write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    cv2.imwrite(str(prefix) + ".png", image)


def _camera_json(rig: Rig) -> dict:
    return {c.name: {"K": c.K.tolist(), "dist": c.dist.tolist(), "center_m": c.center.tolist(), "size": list(c.size)} for c in rig}


def _board_spec(args):
    if args.board_file:
        return load_board(args.board_file)
    missing = [f for f, v in (("--squares", args.squares), ("--square", args.square)) if v is None]
    if args.kind == "charuco" and args.marker is None:
        missing.append("--marker")
    if missing:
        raise BoardError(f"board spec: missing {', '.join(missing)} (or give --board-file)")
    return BoardSpec(kind=args.kind, squares=parse_squares(args.squares), square_m=args.square,
                     marker_m=args.marker or 0.0, dictionary=args.dictionary)


def cmd_board(args) -> int:
    spec = _board_spec(args)
    fmt = _output_format(args)
    inputs = camera_inputs(args.inputs)
    if args.every < 1:
        raise CalibrationError(f"--every {args.every}: expected an integer >= 1")
    views, sizes, counts, diagnoses = detect_take(inputs, BoardDetector(spec), every=args.every)
    for name in inputs:
        print(f"  {name}: board in {len(views[name])} of {counts[name]} frames", file=sys.stderr)
    result = calibrate_board_rig(spec, views, sizes, counts, floor_frame=args.floor_frame, fix_k3=not args.k3, diagnoses=diagnoses)
    write_calibration(result.rig, args.out, fmt)
    lines = [f"board {spec.describe()}; world: the board on the floor at frame {result.floor_frame}; "
             f"overall RMS {result.rms_px:.3f} px; {result.solver['views_dropped']} views dropped as outliers"]
    lines += [f"{c}: RMS {r.rms_px:.3f} px, board views {r.views_used} used / {r.views_detected} detected in {r.frames_read} frames, "
              f"{r.shared_frames} shared with other cameras" for c, r in result.cameras.items()]
    boards = [spec.outline() @ R.T + t for f, (R, t) in sorted(result.board_poses.items())]
    prefix = _report_prefix(args)
    _write_report(prefix, {
        "board": spec.describe(), "floor_frame": result.floor_frame, "rms_px": result.rms_px, "solver": result.solver,
        "cameras": {c: vars(r) for c, r in result.cameras.items()}, "calibration": _camera_json(result.rig),
    }, draw_rig(result.rig, boards, lines, floor_board=spec.outline() @ result.board_poses[result.floor_frame][0].T
                + result.board_poses[result.floor_frame][1]))
    print("\n".join(lines))
    print(f"wrote {args.out} ({fmt}); report {prefix}.png, {prefix}.json")
    return 0


def _detections(args, rig: Rig):
    kind, _, path = args.detections.partition(":")
    if kind != "openpose" or not path:
        raise CalibrationError(f"--detections {args.detections}: expected openpose:<DIR>")
    return list(read_openpose_folder(path, rig, layout=args.layout))


def cmd_refine(args) -> int:
    fmt = _output_format(args)
    prior = FOCAL_PRIOR_PCT if args.focal_prior_pct is None else args.focal_prior_pct
    if not prior > 0:
        raise CalibrationError(f"--focal-prior-pct {args.focal_prior_pct}: expected a positive percentage")
    rig = load_calibration(args.calibration)
    obs = body_observations(rig, _detections(args, rig), max_frames=args.max_frames)
    result = refine_from_people(rig, obs, focal=args.focal, focal_prior_pct=prior)
    write_calibration(result.rig, args.out, fmt)
    moved = {c.name: {"moved_mm": float(1000 * np.linalg.norm(c.center - o.center)),
                      "turned_deg": float(np.degrees(np.arccos(np.clip((np.trace(c.R @ o.R.T) - 1) / 2, -1, 1)))),
                      "focal_change_pct": float(100 * (c.K[0, 0] / o.K[0, 0] - 1))} for c, o in zip(result.rig, rig)}
    lines = [f"refined from {result.frames} frames, {result.observations} keypoint observations; reprojection median "
             f"{result.before_px['median']:.2f} -> {result.after_px['median']:.2f} px, RMS {result.before_px['rms']:.2f} -> "
             f"{result.after_px['rms']:.2f} px (scale kept)"]
    lines += [f"{c}: moved {m['moved_mm']:.1f} mm, turned {m['turned_deg']:.3f} deg, focal {m['focal_change_pct']:+.2f} %" for c, m in moved.items()]
    unsure = [c for c, m in moved.items() if abs(m["focal_change_pct"]) > FOCAL_CHANGE_WARN_PCT]
    if unsure:
        lines.append(f"WARNING: focal lengths of {unsure} changed by more than {FOCAL_CHANGE_WARN_PCT} %: this session does not "
                     "determine them (too little depth in the motion); prefer the board's focal lengths (refine without --focal)")
    prefix = _report_prefix(args)
    _write_report(prefix, {"frames": result.frames, "observations": result.observations, "before_px": result.before_px,
                           "after_px": result.after_px, "focal": result.focal, "cameras": moved, "calibration": _camera_json(result.rig)},
                  draw_rig(result.rig, [], lines, title="streamcap calibration refined from people"))
    print("\n".join(lines))
    print(f"wrote {args.out} ({fmt}); report {prefix}.png, {prefix}.json")
    return 0


def cmd_floor(args) -> int:
    fmt = _output_format(args)
    rig = load_calibration(args.calibration)
    obs = body_observations(rig, _detections(args, rig), max_frames=args.max_frames)
    out, info = floor_from_feet(rig, obs)
    write_calibration(out, args.out, fmt)
    line = (f"floor from {info['feet_points']} feet keypoints: tilted {info['tilt_deg']:.2f} deg from the input's Z, "
            f"origin moved {info['origin_shift_m']:.3f} m; stance spread {100 * info['stance_spread_m']:.1f} cm")
    prefix = _report_prefix(args)
    _write_report(prefix, {**info, "calibration": _camera_json(out)}, draw_rig(out, [], [line], title="streamcap floor from feet"))
    print(line)
    print(f"wrote {args.out} ({fmt}); report {prefix}.png, {prefix}.json")
    return 0


def cmd_sync(args) -> int:
    kind, _, path = args.detections.partition(":")
    if kind != "openpose" or not path:
        raise CalibrationError(f"--detections {args.detections}: expected openpose:<DIR>")
    rig = load_calibration(args.calibration) if args.calibration else None
    if rig is not None:
        names = rig.names
    else:
        names = sorted(p.name for p in Path(path).iterdir() if p.is_dir() and any(p.glob("*.json")))
    if len(names) < 2:
        raise CalibrationError(f"{path}: {len(names)} camera folder(s); time offsets need at least 2 cameras")
    frames = list(read_openpose_folder(path, names, layout=args.layout, fps=args.fps))
    reference = args.reference or names[0]
    if reference not in names:
        raise CalibrationError(f"--reference {reference!r}: not one of the cameras {names}")
    max_lag = max(1, round(args.max_lag_s * args.fps))
    if args.refine_calibration:
        if rig is None:
            raise CalibrationError("--refine-calibration: needs --calibration (the calibration to refine)")
        offsets, _ = estimate_offsets_refining(frames, names, reference, max_lag, rig)
    else:
        offsets = estimate_offsets(frames, names, reference, max_lag=max_lag, rig=rig)
    save_time_offsets(args.out, offsets, reference, args.fps)
    for c, o in offsets.items():
        flag = "" if o.confidence >= MIN_CONFIDENCE else "  LOW CONFIDENCE: do not trust"
        print(f"{c}: {o.offset_frames:+.2f} frames ({1000 * o.offset_frames / args.fps:+.1f} ms), confidence {o.confidence:.2f}{flag}")
    print(f"wrote {args.out}")
    return 0


COMMANDS = {"board": cmd_board, "refine": cmd_refine, "floor": cmd_floor, "sync": cmd_sync}


def run(args) -> int:
    return COMMANDS[args.calibrate_command](args)
