"""Time offsets between unsynchronised cameras: the file `streamcap calibrate sync` writes and the
sources that apply it read (the OpenPose-folder source; a video source reads the same file).

The file (TOML):

    [metadata]
    reference = "cam_01"   # the camera the others are aligned to (offset 0)
    fps = 60.0             # the cameras' frame rate the offsets were measured at

    [cameras.cam_02]
    offset_frames = 2.37   # the instant at reference frame n is camera cam_02's frame n + 2.37
    offset_s = 0.0395      # the same in seconds (offset_frames / fps)
    confidence = 0.91      # 0..1, below 0.5: do not trust it (correlation peak, or epipolar contrast)

To align: the common frame n reads camera c's own frame n + offset_frames (a source without
interpolation takes the nearest frame, round(n + offset_frames)); in time, camera c's frame shown
at common time T is the one at its own time T + offset_s.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from streamcap.cameras.calibration import CalibrationError
from streamcap.toml_file import read_toml


@dataclass(frozen=True)
class TimeOffset:
    offset_frames: float
    confidence: float


def save_time_offsets(path: str | Path, offsets: dict[str, TimeOffset], reference: str, fps: float) -> None:
    lines = ["# streamcap time offsets: common frame n is camera c's own frame n + offset_frames",
             "[metadata]", f"reference = {json.dumps(reference)}", f"fps = {float(fps)!r}", ""]
    for c, o in offsets.items():
        lines += [f"[cameras.{json.dumps(c)}]", f"offset_frames = {o.offset_frames!r}", f"offset_s = {o.offset_frames / fps!r}",
                  f"confidence = {o.confidence!r}", ""]
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(str(path) + ".tmp")
    tmp.write_text("\n".join(lines), encoding="utf-8")
    tmp.replace(path)


def load_time_offsets(path: str | Path) -> tuple[dict[str, float], float]:
    """{camera: offset_frames}, fps of an offsets file (see the module doc)."""
    path = Path(path)
    data = read_toml(path, "time offsets file", CalibrationError)
    fps = data.get("metadata", {}).get("fps")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0:
        raise CalibrationError(f"{path}: metadata.fps: expected the frame rate (> 0), got {fps!r}")
    cams = data.get("cameras")
    if not isinstance(cams, dict) or not cams:
        raise CalibrationError(f"{path}: cameras: expected a [cameras.<name>] table per camera")
    out = {}
    for c, t in cams.items():
        v = t.get("offset_frames") if isinstance(t, dict) else None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            raise CalibrationError(f"{path}, camera {c!r}, field 'offset_frames': expected a finite number, got {v!r}")
        out[c] = float(v)
    return out, float(fps)
