"""Matching: Hungarian assignment with gating, and cross-view grouping of detections into people.

`cluster_views` is the default multi-way matching: average-linkage agglomeration over all view
pairs with at most one detection per view per cluster, so a group is accepted only when it is
consistent across every pair of its views (cycle consistency), not only against one reference.
`reference_view_matching` is the paper's scheme (Hungarian of every view against view 0) kept for
comparison.
"""

from __future__ import annotations

import numba
import numpy as np
from scipy.optimize import linear_sum_assignment


def gated_assignment(affinity: np.ndarray, min_affinity: float) -> list[tuple[int, int]]:
    """affinity (R, C) -> (row, col) pairs maximising the total affinity, pairs below min_affinity dropped."""
    if affinity.size == 0:
        return []
    gated = np.where(affinity >= min_affinity, affinity, 0.0)
    rows, cols = linear_sum_assignment(-gated)
    return [(int(r), int(c)) for r, c in zip(rows, cols) if affinity[r, c] >= min_affinity]


def per_view_assignment(affinity: np.ndarray, view: np.ndarray, num_views: int, min_affinity: float) -> np.ndarray:
    """Independent gated Hungarian per view, solved as one block-diagonal problem.

    affinity (T, D) of T people to D detections, view (D,) in [0, num_views) -> (D,) owner index or -1.
    Row t * num_views + v of the joint problem is person t in view v; it can only take detections
    of view v, so the blocks do not interact and one solver call replaces num_views calls.
    """
    if min_affinity <= 0:
        raise ValueError(f"per_view_assignment: min_affinity must be > 0 (0 marks a forbidden pair), got {min_affinity}")
    T, D = affinity.shape
    owner = np.full(D, -1)
    if T == 0 or D == 0:
        return owner
    block = np.zeros((T * num_views, D))
    _gated_view_blocks(np.ascontiguousarray(affinity, dtype=np.float64), np.ascontiguousarray(view, dtype=np.int64), num_views,
                       float(min_affinity), block)
    rows, cols = linear_sum_assignment(-block)
    _owners(block, rows, cols, num_views, owner)
    return owner


@numba.njit(cache=True, nogil=True)
def _gated_view_blocks(affinity, view, num_views, min_affinity, block):
    """affinity (T, D), view (D,) -> block (T * num_views, D), zeros on entry: row t * num_views + v holds
    person t's affinities (0 below min_affinity) to the detections of view v."""
    for t in range(affinity.shape[0]):
        for d in range(affinity.shape[1]):
            a = affinity[t, d]
            block[t * num_views + view[d], d] = a if a >= min_affinity else 0.0


@numba.njit(cache=True, nogil=True)
def _owners(block, rows, cols, num_views, owner):
    """Assignment rows, cols of block (see _gated_view_blocks) -> owner (D,) person per assigned
    detection (pairs of affinity 0, which the solver may return, are no assignment)."""
    for k in range(rows.shape[0]):
        if block[rows[k], cols[k]] > 0:
            owner[cols[k]] = rows[k] // num_views


def cluster_views(affinity: np.ndarray, view: np.ndarray, min_pair: float, min_linkage: float) -> list[list[int]]:
    """Group detections of different views into people (multi-way matching).

    affinity (D, D) symmetric pairwise affinity (0 for same-view pairs); view (D,) view index ->
    clusters as lists of detection indices (singletons included), each with at most one detection
    per view. Edges >= min_pair are visited from strongest; the two clusters they join merge when
    their views are disjoint and the mean affinity over all their cross pairs is >= min_linkage.
    """
    D = len(view)
    members: dict[int, list[int]] = {i: [i] for i in range(D)}
    root = list(range(D))
    iu, ju = np.triu_indices(D, k=1)
    strength = affinity[iu, ju]
    keep = strength >= min_pair
    order = np.argsort(-strength[keep], kind="stable")
    for i, j in zip(iu[keep][order], ju[keep][order]):
        a, b = root[i], root[j]
        if a == b:
            continue
        ma, mb = members[a], members[b]
        if set(view[ma].tolist()) & set(view[mb].tolist()):
            continue
        if affinity[np.ix_(ma, mb)].mean() < min_linkage:
            continue
        members[a] = ma + mb
        for k in mb:
            root[k] = a
        del members[b]
    return [sorted(m) for m in members.values()]


def reference_view_matching(affinity: np.ndarray, view: np.ndarray, min_affinity: float, reference: int = 0) -> list[list[int]]:
    """The paper's scheme: each view matched to the reference view by Hungarian on the pair affinity.

    affinity (D, D), view (D,) -> clusters (lists of detection indices). A detection not matched to
    a reference detection (including every detection when the reference view has none) is a singleton.
    """
    ref = np.flatnonzero(view == reference)
    clusters = {int(r): [int(r)] for r in ref}
    matched: set[int] = set(ref.tolist())
    for v in np.unique(view):
        if v == reference:
            continue
        other = np.flatnonzero(view == v)
        for r, c in gated_assignment(affinity[np.ix_(ref, other)], min_affinity):
            clusters[int(ref[r])].append(int(other[c]))
            matched.add(int(other[c]))
    out = [sorted(m) for m in clusters.values()]
    out += [[int(i)] for i in range(len(view)) if i not in matched]
    return out
