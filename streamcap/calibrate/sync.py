"""Time offsets between unsynchronised cameras from the motion of detected keypoints.

Each camera gives a signal: per frame, the mean vertical image speed of its main person's
keypoints (divided by the person's height in pixels, so near and far views weigh alike). Vertical
motion (feet lifting, the body bobbing, arms rising) looks alike from every upright camera, where
the full 2D speed depends on the walking direction relative to each camera. The offset of a
camera against the reference is the lag that maximises the normalised cross-correlation of the
two signals (high-passed over a second: slow changes such as the walking direction relative to
one camera differ between views): integer lags first, then a sub-frame lag with linear
interpolation. With a calibration (even a rough one) the offsets are instead the lags at which
the cameras' keypoints, interpolated in time, best meet each other's epipolar lines over all
camera pairs: far more precise, and it works for small motions (a person balancing) where the
speeds say little.

The offsets file (TOML) is streamcap.cameras.time_offsets's: `save_time_offsets` writes it.
"""

from __future__ import annotations


import numpy as np
from scipy.optimize import minimize_scalar

from streamcap.calibrate.people import body_observations, refine_from_people
from streamcap.cameras.calibration import CalibrationError
from streamcap.cameras.camera import Rig
from streamcap.cameras.geometry import epipolar_distance_undistorted, fundamental_matrix
from streamcap.cameras.time_offsets import TimeOffset
from streamcap.frames import MultiViewFrame

MIN_CONFIDENCE = 0.5


def main_person_track(frames: list[MultiViewFrame], camera: str, min_confidence: float = 0.3) -> np.ndarray:
    """(T, 25, 3) BODY_25 keypoints of the camera's main person per frame, confidence 0 where unseen:
    the largest person in the first frame where anyone is seen (or after a gap), then the detection
    nearest to the previous one."""
    out = np.zeros((len(frames), 25, 3))
    prev = None
    for t, frame in enumerate(frames):
        dets = frame.views.get(camera) or []
        if not dets:
            prev = None
            continue
        kps = [d.keypoints[:25] for d in dets]
        cur = max(kps, key=lambda k: _height(k, min_confidence)) if prev is None else min(kps, key=lambda k: _distance(prev, k, min_confidence))
        out[t] = np.where((cur[:, 2] > min_confidence)[:, None], cur, 0.0)
        prev = cur
    return out


def main_person_speeds(track: np.ndarray) -> np.ndarray:
    """(T - 1,) per frame step: mean keypoint speed (px/frame) of a main_person_track over the
    person's height (px); NaN where unknown."""
    out = np.full(max(len(track) - 1, 0), np.nan)
    for t in range(len(track) - 1):
        prev, cur = track[t], track[t + 1]
        both = (prev[:, 2] > 0) & (cur[:, 2] > 0)
        h = _height(cur, 0.0)
        if both.sum() >= 4 and h > 0:
            out[t] = np.linalg.norm(cur[both, :2] - prev[both, :2], axis=1).mean() / h
    return out


def epipolar_costs(track_ref: np.ndarray, track: np.ndarray, cam_ref, cam, lags: np.ndarray, cap_px: float = 20.0,
                   min_pairs: int = 50, undistorted: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(len(lags),) mean truncated symmetric epipolar distance (px) between the reference's keypoints
    at frame n and the camera's at n + lag (linearly interpolated in time); inf with too few pairs.
    undistorted: both tracks' keypoints already undistorted (NaN where unseen), to skip that step."""
    F = fundamental_matrix(cam_ref, cam)
    uv_ref, uv = undistorted or (_undistorted(track_ref, cam_ref), _undistorted(track, cam))
    n = np.arange(len(track_ref))
    out = np.full(len(lags), np.inf)
    for i, lag in enumerate(lags):
        m = n + lag
        lo = np.floor(m).astype(int)
        inside = (lo >= 0) & (lo + 1 < len(track))
        lo_c = np.clip(lo, 0, len(track) - 2)
        a = (m - lo)[:, None, None]
        shifted = (1 - a) * uv[lo_c] + a * uv[lo_c + 1]  # NaN unless seen in both neighbouring frames
        d = epipolar_distance_undistorted(F, uv_ref[inside], shifted[inside])
        d = d[np.isfinite(d)]
        if len(d) >= min_pairs:
            out[i] = float(np.minimum(d, cap_px).mean())
    return out


def _undistorted(track: np.ndarray, cam) -> np.ndarray:
    return cam.undistort_points(np.where((track[..., 2] > 0)[..., None], track[..., :2], np.nan))


def epipolar_offsets(tracks: dict[str, np.ndarray], rig: Rig, reference: str, max_lag: int, step: float = 0.02,
                     rounds: int = 10) -> dict[str, TimeOffset]:
    """Every camera's lag against the reference (tracks: {camera: main_person_track}) from the
    epipolar geometry of all camera pairs at once: the offsets o minimise the sum over pairs (a, b) of epipolar_costs(a, b, o_b - o_a). One
    pair whose geometry fits the detections badly (a calibration off for that pair, a view where
    the person is mostly seen edge-on) is outvoted by the others, where a lag from the reference
    pair alone follows it.

    Integer lags first (each camera's lag against the reference pair, then rounds of coordinate
    descent over the summed costs), then sub-frame steps, each camera in turn against the others'
    offsets. Confidence per camera: 1 - best / median of its summed cost
    over the integer lags (how distinct the minimum is)."""
    names = list(tracks)  # the cameras to align (the rig may hold more)
    others = [c for c in names if c != reference]
    lags = np.arange(-2 * max_lag, 2 * max_lag + 1)
    pair_costs = {}  # (a, b), a before b in rig order: cost of b's frame n + d against a's frame n, d = o_b - o_a
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            pair_costs[(a, b)] = epipolar_costs(tracks[a], tracks[b], rig[a], rig[b], lags.astype(np.float64))

    def integer_cost(c: str, offsets: dict[str, int]) -> np.ndarray:
        """(2 max_lag + 1,) summed cost of camera c at lags -max_lag..max_lag, the others at offsets."""
        total = np.zeros(2 * max_lag + 1)
        for o in names:
            if o == c:
                continue
            key, sign = ((o, c), 1) if (o, c) in pair_costs else ((c, o), -1)
            d = sign * (np.arange(-max_lag, max_lag + 1) - offsets[o])  # the pair's lag, o_c - o_o or its opposite
            total += pair_costs[key][d + 2 * max_lag]
        return total

    start = {}
    for c in others:  # the reference pair alone, then all pairs
        key, sign = ((reference, c), 1) if (reference, c) in pair_costs else ((c, reference), -1)
        costs = pair_costs[key][sign * np.arange(-max_lag, max_lag + 1) + 2 * max_lag]
        start[c] = int(np.argmin(costs)) - max_lag if np.isfinite(costs).any() else 0
    offsets = {reference: 0, **start}
    for _ in range(rounds):
        moved = False
        for c in others:
            total = integer_cost(c, offsets)
            if np.isfinite(total).any():
                best = int(np.argmin(total)) - max_lag
                moved |= best != offsets[c]
                offsets[c] = best
        if not moved:
            break

    uv = {c: _undistorted(tracks[c], rig[c]) for c in names}
    fine = {c: float(o) for c, o in offsets.items()}
    best = {}
    # two sweeps: the first against the others' integer lags (within a frame and a half), the second
    # against their sub-frame lags (within a quarter frame of the first)
    for half_width in (1.5, 0.25):
        for c in others:
            if not np.isfinite(integer_cost(c, offsets)).any():
                continue
            grid = np.arange(fine[c] - half_width, fine[c] + half_width + step / 2, step)
            cost = sum(epipolar_costs(tracks[o], tracks[c], rig[o], rig[c], grid - fine[o], undistorted=(uv[o], uv[c]))
                       for o in names if o != c)
            fine[c], best[c] = float(grid[int(np.argmin(cost))]), float(cost.min())
    out = {reference: TimeOffset(0.0, 1.0)}
    for c in others:
        total = integer_cost(c, offsets)
        if c not in best:
            out[c] = TimeOffset(0.0, 0.0)
            continue
        typical = float(np.median(total[np.isfinite(total)]))
        out[c] = TimeOffset(fine[c], max(0.0, 1.0 - best[c] / typical) if typical > 0 else 0.0)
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


def high_pass(x: np.ndarray, window: int) -> np.ndarray:
    """x minus its centred moving mean over `window` frames (NaN-aware): what changes within a
    second stays; slow changes, such as a person's direction relative to one camera, go."""
    ok = np.isfinite(x)
    kernel = np.ones(window)
    num = np.convolve(np.where(ok, x, 0.0), kernel, mode="same")
    den = np.convolve(ok.astype(float), kernel, mode="same")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ok & (den > 0), x - num / den, np.nan)


def estimate_offset(ref: np.ndarray, sig: np.ndarray, max_lag: int, min_overlap: int = 30, window: int = 0) -> TimeOffset:
    """Lag (frames, sub-frame) of sig against ref and the peak correlation; window > 0 high-passes both first."""
    if window:
        ref, sig = high_pass(ref, window), high_pass(sig, window)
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
                     max_lag: int = 60, window: int = 31, rig: Rig | None = None) -> dict[str, TimeOffset]:
    """Every camera's offset against the reference (default: the first camera): without a rig from
    the speed correlation (confidence: its peak); with a rig (a calibration, even a rough one) the
    lag that best fits the epipolar geometry (confidence: how distinct its minimum is, see
    epipolar_offset). CalibrationError names a camera without enough motion to measure."""
    reference = reference or cameras[0]
    tracks = {c: main_person_track(frames, c) for c in cameras}
    signals = {c: main_person_speeds(tracks[c]) for c in cameras}
    problems = [f"camera {c!r}: a moving person in only {int(np.isfinite(s).sum())} frame steps (need 30)"
                for c, s in signals.items() if np.isfinite(s).sum() < 30]
    if problems:
        raise CalibrationError("calibrate sync: " + "; ".join(problems))
    if rig is not None:
        return epipolar_offsets(tracks, rig, reference, max_lag)
    out = {reference: TimeOffset(0.0, 1.0)}
    for c in cameras:
        if c != reference:
            out[c] = estimate_offset(signals[reference], signals[c], max_lag, window=window)
    return out


def shift_frames(frames: list[MultiViewFrame], offsets: dict[str, TimeOffset]) -> list[MultiViewFrame]:
    """The frames aligned by whole frames: frame n holds camera c's views of frame n + round(offset_c)
    (none where that is outside the take)."""
    shifts = {c: round(o.offset_frames) for c, o in offsets.items()}
    out = []
    for n, frame in enumerate(frames):
        views = {}
        for c in frame.views:
            m = n + shifts.get(c, 0)
            views[c] = frames[m].views.get(c, []) if 0 <= m < len(frames) else []
        out.append(MultiViewFrame(index=frame.index, timestamp_ns=frame.timestamp_ns, views=views))
    return out


def estimate_offsets_refining(frames: list[MultiViewFrame], cameras: list[str], reference: str | None, max_lag: int,
                              rig: Rig, rounds: int = 3) -> tuple[dict[str, TimeOffset], Rig]:
    """Epipolar offsets with a calibration refined on the way: offsets with the given rig, the frames
    aligned by them (whole frames), the rig's extrinsics refined from the people of the aligned
    frames (streamcap.calibrate.people), the offsets measured again with the refined rig. For a
    calibration whose epipolar geometry fits the detections only roughly (the Pose2Sim demo's
    Qualisys calibration against OpenPose: cam_03 came out 2.6 frames off, 0.61 after this)."""
    offsets, refined = estimate_offsets(frames, cameras, reference, max_lag=max_lag, rig=rig), rig
    for _ in range(rounds):
        shifts = {c: round(o.offset_frames) for c, o in offsets.items()}
        refined = refine_from_people(rig, body_observations(rig, shift_frames(frames, offsets))).rig
        offsets = estimate_offsets(frames, cameras, reference, max_lag=max_lag, rig=refined)
        if {c: round(o.offset_frames) for c, o in offsets.items()} == shifts:
            break
    return offsets, refined

