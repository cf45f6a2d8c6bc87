"""Time offsets between unsynchronised cameras from the motion of detected keypoints.

Each camera gives a signal: per frame, the mean image speed of its main person's keypoints
(divided by the person's height in pixels, so near and far views weigh alike). The offset of a
camera against the reference is the lag that maximises the normalised cross-correlation of the
two signals: integer lags first, then refined to a sub-frame lag with linear interpolation.

The offsets file (TOML), read by sources that apply it (the OpenPose-folder source; a video
source reads the same file):

    [metadata]
    reference = "cam_01"   # the camera the others are aligned to (offset 0)
    fps = 60.0             # the cameras' frame rate the offsets were measured at

    [cameras.cam_02]
    offset_frames = 2.37   # the instant at reference frame n is camera cam_02's frame n + 2.37
    offset_s = 0.0395      # the same in seconds (offset_frames / fps)
    confidence = 0.91      # peak normalised correlation, 0..1 (below 0.5: do not trust it)

To align: the common frame n reads camera c's own frame n + offset_frames (a source without
interpolation takes the nearest frame, round(n + offset_frames)); in time, camera c's frame shown
at common time T is the one at its own time T + offset_s.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import minimize_scalar

from streamcap.cameras.calibration import CalibrationError
from streamcap.frames import MultiViewFrame

MIN_CONFIDENCE = 0.5


@dataclass(frozen=True)
class TimeOffset:
    offset_frames: float
    confidence: float


def main_person_speeds(frames: list[MultiViewFrame], camera: str, min_confidence: float = 0.3) -> np.ndarray:
    """(T - 1,) per frame step: mean keypoint speed (px/frame) of the camera's main person over its
    height (px); NaN where unknown. The main person is the largest in the first frame where anyone is
    seen, then the detection nearest to it in each next frame."""
    out = np.full(max(len(frames) - 1, 0), np.nan)
    prev = None
    for t, frame in enumerate(frames):
        dets = frame.views.get(camera) or []
        if not dets:
            prev = None
            continue
        kps = [d.keypoints[:25] for d in dets]
        if prev is None:
            cur = max(kps, key=lambda k: _height(k, min_confidence))
        else:
            cur = min(kps, key=lambda k: _distance(prev, k, min_confidence))
            both = (prev[:, 2] > min_confidence) & (cur[:, 2] > min_confidence)
            h = _height(cur, min_confidence)
            if both.sum() >= 4 and h > 0:
                out[t - 1] = np.linalg.norm(cur[both, :2] - prev[both, :2], axis=1).mean() / h
        prev = cur
    return out


def _height(kp: np.ndarray, c: float) -> float:
    ok = kp[:, 2] > c
    return float(np.ptp(kp[ok, 1])) if ok.sum() >= 2 else 0.0


def _distance(a: np.ndarray, b: np.ndarray, c: float) -> float:
    ok = (a[:, 2] > c) & (b[:, 2] > c)
    return float(np.median(np.linalg.norm(a[ok, :2] - b[ok, :2], axis=1))) if ok.any() else np.inf


def _correlation(ref: np.ndarray, sig: np.ndarray, lag: float, min_overlap: int) -> float:
    """Normalised correlation of ref(n) with sig(n + lag), sig linearly interpolated; -1 if too little overlap."""
    n = np.arange(len(ref), dtype=np.float64)
    m = n + lag
    inside = (m >= 0) & (m <= len(sig) - 1)
    lo = np.clip(np.floor(m).astype(int), 0, len(sig) - 1)
    hi = np.clip(lo + 1, 0, len(sig) - 1)
    a = m - lo
    shifted = np.where(inside, (1 - a) * sig[lo] + a * sig[hi], np.nan)
    ok = inside & np.isfinite(ref) & np.isfinite(shifted)
    if ok.sum() < min_overlap:
        return -1.0
    x, y = ref[ok] - ref[ok].mean(), shifted[ok] - shifted[ok].mean()
    d = np.sqrt((x * x).sum() * (y * y).sum())
    return float((x * y).sum() / d) if d > 0 else -1.0


def estimate_offset(ref: np.ndarray, sig: np.ndarray, max_lag: int, min_overlap: int = 30) -> TimeOffset:
    """Lag (frames, sub-frame) of sig against ref and the peak correlation."""
    # NaN gaps are filled by interpolation so that the sub-frame interpolation has neighbours
    sig = _fill(sig)
    lags = np.arange(-max_lag, max_lag + 1)
    scores = np.array([_correlation(ref, sig, float(k), min_overlap) for k in lags])
    k = int(lags[np.argmax(scores)])
    res = minimize_scalar(lambda lag: -_correlation(ref, sig, lag, min_overlap), bounds=(k - 1, k + 1), method="bounded",
                          options={"xatol": 1e-3})
    lag = float(res.x) if -res.fun >= scores.max() else float(k)
    return TimeOffset(offset_frames=lag, confidence=max(0.0, float(-res.fun if -res.fun >= scores.max() else scores.max())))


def _fill(x: np.ndarray) -> np.ndarray:
    ok = np.isfinite(x)
    if ok.sum() < 2:
        return x
    n = np.arange(len(x))
    return np.where(ok, x, np.interp(n, n[ok], x[ok]))


def estimate_offsets(frames: list[MultiViewFrame], cameras: list[str], reference: str | None = None,
                     max_lag: int = 60) -> dict[str, TimeOffset]:
    """Every camera's offset against the reference (default: the first camera). CalibrationError
    names a camera without enough motion to measure."""
    reference = reference or cameras[0]
    signals = {c: main_person_speeds(frames, c) for c in cameras}
    problems = [f"camera {c!r}: a moving person in only {int(np.isfinite(s).sum())} frame steps (need 30)"
                for c, s in signals.items() if np.isfinite(s).sum() < 30]
    if problems:
        raise CalibrationError("calibrate sync: " + "; ".join(problems))
    out = {reference: TimeOffset(0.0, 1.0)}
    for c in cameras:
        if c != reference:
            out[c] = estimate_offset(signals[reference], signals[c], max_lag)
    return out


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
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CalibrationError(f"{path}: time offsets file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise CalibrationError(f"{path}: not valid TOML: {e}") from None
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
