"""Cross-view choice of candidate peaks (bottom-up detectors), a pure kernel.

A bottom-up detector (OpenPose as 4D Association ships it) finds every peak of every joint type in a
view and assembles people per view from part affinities; that per-view choice knows nothing of the
other views. Once people are triangulated, each view's peak of a joint is re-chosen as the one
nearest the projection of the person's 3D joint (the caller's Tracker: docs/TRACKING.md, step 5), so
a peak the assembly gave to nobody, or one in a view the association did not give the person, may
now serve, and the person's own peak loses to a nearer one. Within one view and joint the choice is
one-to-one over people, nearest pairs first; a peak reserved for one person serves no other; a peak
farther than the gate serves nobody.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numba
import numpy as np

from streamcap.frames import KeypointCandidates


def stack_candidates(candidates: Mapping[str, KeypointCandidates], names: Sequence[str], num_keypoints: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-view candidates in rig order `names` -> (xy_score (N, 3), detection (N,), start (V, num_keypoints + 1)):
    view v's peaks of keypoint k are rows start[v, k]:start[v, k + 1] (keypoints >= num_keypoints are left
    out; a view without candidates has none)."""
    xy, det, start = [], [], np.empty((len(names), num_keypoints + 1), dtype=np.int64)
    offset = 0
    bounds = np.arange(num_keypoints + 1)
    for v, name in enumerate(names):
        c = candidates.get(name)
        if c is None:
            start[v] = offset
            continue
        start[v] = offset + np.searchsorted(c.keypoint, bounds)  # keypoints are ascending
        n = int(start[v, -1] - offset)
        xy.append(c.xy_score[:n])
        det.append(c.detection[:n])
        offset += n
    if not xy:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64), start
    return np.concatenate(xy), np.concatenate(det), start


@numba.njit(cache=True, nogil=True)
def choose_peaks(uv: np.ndarray, peak_owner: np.ndarray, peak_xy: np.ndarray, start: np.ndarray, gate: float,
                 choice: np.ndarray) -> None:
    """uv (P, V, K, 2) px where to look for each person's joints (NaN: nowhere); peak_owner (N,) the
    person each peak is reserved for (-1 nobody), so it serves only that person; peak_xy (N, >= 2)
    px; start (V, K + 1) peak rows per view and keypoint (stack_candidates); gate px -> choice (P, V, K)
    peak row per person, view and keypoint, -1 where none lies within the gate (or uv is NaN)."""
    P, V, K = uv.shape[0], uv.shape[1], uv.shape[2]
    choice[:] = -1
    for v in range(V):
        for k in range(K):
            lo, hi = start[v, k], start[v, k + 1]
            n = 0
            dist = np.empty(P * (hi - lo))
            pair_p = np.empty(P * (hi - lo), dtype=np.int64)
            pair_c = np.empty(P * (hi - lo), dtype=np.int64)
            for p in range(P):
                if not (np.isfinite(uv[p, v, k, 0]) and np.isfinite(uv[p, v, k, 1])):
                    continue
                for c in range(lo, hi):
                    if peak_owner[c] >= 0 and peak_owner[c] != p:
                        continue
                    d = np.hypot(peak_xy[c, 0] - uv[p, v, k, 0], peak_xy[c, 1] - uv[p, v, k, 1])
                    if d <= gate:
                        dist[n], pair_p[n], pair_c[n] = d, p, c
                        n += 1
            if n == 0:
                continue
            order = np.argsort(dist[:n], kind="mergesort")  # nearest pairs first, each person and peak used once
            taken = np.zeros(hi - lo, dtype=np.bool_)
            for i in order:
                p, c = pair_p[i], pair_c[i]
                if choice[p, v, k] < 0 and not taken[c - lo]:
                    choice[p, v, k] = c
                    taken[c - lo] = True
