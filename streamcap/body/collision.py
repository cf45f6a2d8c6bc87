"""Collision proxies: capsules per body part, derived from a body model and its shape, posed with
the skeleton, with a differentiable penetration measure between people and within one person.

A capsule belongs to one joint (the part whose vertices that joint skins most): its two end points
are fixed in that joint's rest frame and its radius is the median distance of the part's rest
vertices from the axis (the axis is the part's principal direction, clipped to where its vertices
are). Posed: end = G_j (end_rest - J_j^rest) + P_j, exactly how LBS moves a vertex skinned only
by joint j. Between two people every capsule pair counts; within one person pairs that are close in
the kinematic tree (<= 2 edges) or already overlap at rest are excluded. Penetration of a pair is
max(0, r_a + r_b - distance between the axes) (metres); the energy is its square summed. The
closest points of every capsule pair come from compiled (numba) kernels; the distances are
differentiable in torch from them where autograd needs it (at the closest points the distance's
derivative along the segment parameters is zero or they sit at a bound).

The validation metric `mesh_penetration` is mesh based: a vertex of A is inside B when it lies behind
B's nearest vertex along that vertex's normal (the sign of the nearest-vertex signed distance, exact
in the limit of a dense closed mesh); its depth is the distance to that vertex.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import torch

from streamcap.body.model_data import BodyModelData
from streamcap.body.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS

# Parts that get a capsule: the 22 body joints (hips..wrists, head) minus the pelvis (its vertices
# are covered by the hips' and spine's capsules it would duplicate) plus the jaw. Fingers are left
# out of the default set (many tiny pairs for little effect at body scale); pass `parts` to add them.
BODY_PARTS: tuple[str, ...] = tuple(n for n in JOINT_NAMES[:22] if n != "pelvis") + ("jaw",)


@dataclass(frozen=True)
class Capsules:
    """joint (N,) int64 owning joint; ends (N, 2, 3) rest-frame end points relative to the joint's
    rest position (metres); radius (N,); names (N,); self_pairs (N, N) bool pairs that count within
    one person."""

    joint: torch.Tensor
    ends: torch.Tensor
    radius: torch.Tensor
    names: tuple[str, ...]
    self_pairs: torch.Tensor

    def __len__(self) -> int:
        return len(self.names)


def _tree_distance() -> np.ndarray:
    """(55, 55) number of edges between joints in the SMPL-X tree."""
    d = np.full((NUM_JOINTS, NUM_JOINTS), 99, dtype=np.int64)
    for i in range(NUM_JOINTS):
        d[i, i] = 0
        p = PARENTS[i]
        if p >= 0:
            d[i, p] = d[p, i] = 1
    for k in range(NUM_JOINTS):  # Floyd-Warshall on 55 nodes
        d = np.minimum(d, d[:, k:k + 1] + d[k:k + 1, :])
    return d


_TREE_DISTANCE = _tree_distance()


@dataclass(frozen=True)
class _ModelParts:
    """What build_capsules needs of a model that does not depend on the shape, in float64: the rest
    template and shape directions (V*3 rows), and per joint the indices of the vertices it skins most."""

    v_template: np.ndarray  # (V, 3)
    shapedirs: np.ndarray  # (S, V * 3): the first b rows of it are one contiguous block
    J_regressor: np.ndarray  # (J, V)
    vertices: dict[int, np.ndarray]  # joint -> vertex indices it owns


_PARTS_CACHE: dict[int, tuple[object, _ModelParts]] = {}


def _model_parts(data: BodyModelData) -> _ModelParts:
    """_ModelParts of `data` (cached per model data: a birth and a shape freeze build capsules in the
    fit of a live frame, and converting the model's arrays cost more than the capsules themselves)."""
    hit = _PARTS_CACHE.get(id(data))
    if hit is None or hit[0] is not data:
        shapedirs = np.asarray(data.shapedirs, dtype=np.float64)
        owner = np.asarray(data.lbs_weights).argmax(axis=1)  # the joint that skins each vertex most
        hit = (data, _ModelParts(np.asarray(data.v_template, dtype=np.float64),
                                 np.ascontiguousarray(shapedirs.reshape(-1, shapedirs.shape[2]).T),
                                 np.asarray(data.J_regressor, dtype=np.float64),
                                 {j: np.flatnonzero(owner == j) for j in range(owner.max() + 1)}))
        _PARTS_CACHE[id(data)] = hit
    return hit[1]


def _percentiles(a: np.ndarray, q: list[float]) -> np.ndarray:
    """np.percentile(a, q) of a 1-D array (its default "linear" method, the same numbers) by one
    partition: np.percentile's own overhead was most of the capsules' cost."""
    virtual = np.asarray(q, dtype=np.float64) / 100 * (a.size - 1)
    lower = np.floor(virtual).astype(np.intp)
    upper = np.minimum(lower + 1, a.size - 1)
    part = np.partition(a, np.unique(np.concatenate([lower, upper])))
    lo, hi = part[lower], part[upper]
    t = virtual - lower
    return np.where(t >= 0.5, hi - (hi - lo) * (1 - t), lo + (hi - lo) * t)


def build_capsules(data: BodyModelData, betas: np.ndarray | None = None, parts: tuple[str, ...] = BODY_PARTS,
                   dtype: torch.dtype = torch.float64) -> Capsules:
    """Capsules of `parts` for the rest mesh of `data` with shape `betas` (S,) (None = mean shape)."""
    model = _model_parts(data)
    v = model.v_template
    if betas is not None:
        b = np.asarray(betas, dtype=np.float64).ravel()
        v = v + (b @ model.shapedirs[: b.size]).reshape(v.shape)
    joints, ends, radii, names = [], [], [], []
    for name in parts:
        j = JOINT_NAMES.index(name)
        pts = v[model.vertices.get(j, np.zeros(0, dtype=np.int64))]
        if len(pts) < 8:
            continue
        center = pts.mean(0)
        _, _, vt = np.linalg.svd(pts - center, full_matrices=False)
        axis = vt[0]
        s = (pts - center) @ axis
        perp = np.linalg.norm((pts - center) - s[:, None] * axis, axis=1)
        r = float(_percentiles(perp, [70])[0])
        lo, hi = _percentiles(s, [5, 95])
        # the capsule's round caps cover the last radius of the axis
        lo, hi = min(lo + r, 0.5 * (lo + hi)), max(hi - r, 0.5 * (lo + hi))
        e = np.stack([center + lo * axis, center + hi * axis]) - model.J_regressor[j] @ v
        joints.append(j)
        ends.append(e)
        radii.append(r)
        names.append(name)
    n = len(names)
    joint = np.array(joints, dtype=np.int64)
    ends_a = np.array(ends).reshape(n, 2, 3)
    radius = np.array(radii)
    tree = _TREE_DISTANCE[np.ix_(joint, joint)]
    world = ends_a + (model.J_regressor[joint] @ v)[:, None]
    d, _, _ = segment_distance(*(torch.as_tensor(x) for x in (world[:, None, 0], world[:, None, 1], world[None, :, 0], world[None, :, 1])))
    rest_overlap = d.numpy() < radius[:, None] + radius[None, :]
    self_pairs = (tree > 2) & ~rest_overlap
    self_pairs = np.triu(self_pairs, 1)
    return Capsules(torch.as_tensor(joint), torch.as_tensor(ends_a, dtype=dtype), torch.as_tensor(radius, dtype=dtype),
                    tuple(names), torch.as_tensor(self_pairs))


def pose_capsules(capsules: Capsules, rot_world: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
    """rot_world (B, J, 3, 3), joints (B, J, 3) world -> capsule end points (B, N, 2, 3) world."""
    g = rot_world[:, capsules.joint]  # (B, N, 3, 3)
    return torch.einsum("bnij,nej->bnei", g, capsules.ends.to(rot_world.dtype)) + joints[:, capsules.joint, None]


_STACKED: dict[tuple[int, ...], tuple] = {}


def _stacked(capsules: list[Capsules]) -> tuple:
    """B persons' capsules (same parts) stacked: (capsules, ends (B, N, 2, 3), radius (B, N),
    radius float64 numpy, self_pairs (B, N, N) numpy, joint (N,) int64 numpy, ends float64 numpy), cached (a fitter's tracks keep their
    Capsules across frames; the last few lists are kept)."""
    key = tuple(id(c) for c in capsules)
    hit = _STACKED.get(key)
    if hit is None or any(a is not b for a, b in zip(hit[0], capsules)):
        with torch.inference_mode(False):  # plain tensors: autograd may save them later
            radius = torch.stack([c.radius for c in capsules])
            ends = torch.stack([c.ends for c in capsules])
            hit = (list(capsules), ends, radius, np.ascontiguousarray(radius.numpy(), dtype=np.float64),
                   np.stack([c.self_pairs.numpy() for c in capsules]), capsules[0].joint.numpy().astype(np.int64),
                   np.ascontiguousarray(ends.numpy(), dtype=np.float64))
        if len(_STACKED) >= 16:
            _STACKED.pop(next(iter(_STACKED)))
        _STACKED[key] = hit
    return hit


def pose_capsules_batch(capsules: list[Capsules], rot_world: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
    """One `Capsules` per person (same parts), rot_world (B, J, 3, 3), joints (B, J, 3) -> (B, N, 2, 3).
    Differentiable (torch) when autograd records and an input requires grad; else one compiled
    kernel (same numbers; the streaming solver's path)."""
    joint = capsules[0].joint
    stacked = _stacked(capsules)
    if not (torch.is_grad_enabled() and (rot_world.requires_grad or joints.requires_grad)) and rot_world.dtype == torch.float64:
        f64 = lambda x: np.ascontiguousarray(x.detach().numpy(), dtype=np.float64)  # noqa: E731
        return torch.from_numpy(_pose_ends(f64(rot_world), f64(joints), stacked[5], stacked[6]))
    ends = stacked[1].to(rot_world.dtype)  # (B, N, 2, 3)
    return torch.einsum("bnij,bnej->bnei", rot_world[:, joint], ends) + joints[:, joint, None]


@numba.njit(cache=True, nogil=True)
def _pose_ends(rot_world, joints, joint, ends):
    """rot_world (B, J, 3, 3), joints (B, J, 3) m, joint (N,) owning joints, ends (B, N, 2, 3) rest-frame
    end points m -> (B, N, 2, 3) posed end points G_j end + P_j."""
    B, N = ends.shape[0], ends.shape[1]
    out = np.empty((B, N, 2, 3))
    for b in range(B):
        for i in range(N):
            j = joint[i]
            for e in range(2):
                for r in range(3):
                    out[b, i, e, r] = (joints[b, j, r] + rot_world[b, j, r, 0] * ends[b, i, e, 0]
                                       + rot_world[b, j, r, 1] * ends[b, i, e, 1] + rot_world[b, j, r, 2] * ends[b, i, e, 2])
    return out


@numba.njit(cache=True, nogil=True, inline="always")  # inlined into the pair loops (a call there costs more than it)
def _closest(a0, a1, b0, b1):
    """End points (3,) of segments a0-a1, b0-b1 -> (s, t) in [0, 1]: the closest points' parameters
    a0 + s (a1 - a0), b0 + t (b1 - b0) (Ericson, Real-Time Collision Detection, 5.1.9; degenerate
    segments handled)."""
    eps = 1e-12
    d1x, d1y, d1z = a1[0] - a0[0], a1[1] - a0[1], a1[2] - a0[2]
    d2x, d2y, d2z = b1[0] - b0[0], b1[1] - b0[1], b1[2] - b0[2]
    rx, ry, rz = a0[0] - b0[0], a0[1] - b0[1], a0[2] - b0[2]
    a = d1x * d1x + d1y * d1y + d1z * d1z
    e = d2x * d2x + d2y * d2y + d2z * d2z
    f = d2x * rx + d2y * ry + d2z * rz
    c = d1x * rx + d1y * ry + d1z * rz
    b = d1x * d2x + d1y * d2y + d1z * d2z
    if a <= eps:
        sm = 0.0
        tm = f / e if e > eps else 0.0
    elif e <= eps:  # b is a point: the closest point of a to it
        sm = min(max(-c / a, 0.0), 1.0)
        tm = 0.0
    else:
        denom = a * e - b * b
        # (nearly) parallel axes: start from s = 0; a relative threshold keeps s from cancellation noise
        sm = min(max((b * f - c * e) / denom, 0.0), 1.0) if denom > 1e-9 * a * e + eps else 0.0
        tm = (b * sm + f) / e
        # t outside [0, 1]: clamp it and recompute s for the clamped t
        if tm < 0.0:
            sm = min(max(-c / a, 0.0), 1.0)
        elif tm > 1.0:
            sm = min(max((b - c) / a, 0.0), 1.0)
    return sm, min(max(tm, 0.0), 1.0)


@numba.njit(cache=True, nogil=True)
def _closest_parameters(a0, a1, b0, b1, s, t):
    """(M, 3) segment end points a0-a1, b0-b1 -> fills s, t (M,) (see _closest)."""
    for m in range(a0.shape[0]):
        s[m], t[m] = _closest(a0[m], a1[m], b0[m], b1[m])


@numba.njit(cache=True, nogil=True)
def _capsule_contacts(ends, other, radius, self_pairs, self_collision, s, t, depth):
    """ends (B, N, 2, 3) m own capsules, other (B, N, 2, 3) the others', radius (B, N) m, self_pairs
    (B, N, N) -> fills, per [a, b, i, j] (b == a: a's own pairs, only if self_collision and
    self_pairs), the penetration depth max(0, r_a + r_b - axis distance) (B, B, N, N) m and the
    closest points' parameters s, t (B, B, N, N) (left as given where the bounding spheres are apart:
    depth 0 there)."""
    B, N = ends.shape[0], ends.shape[1]
    # bounding spheres (centre, half length + radius) of every capsule: a pair whose spheres are
    # apart has axis distance >= centre distance - half lengths >= r_a + r_b, i.e. depth 0 exactly
    centre = np.empty((2, B, N, 3))
    reach = np.empty((2, B, N))
    for side in range(2):
        src = ends if side == 0 else other
        for b in range(B):
            for i in range(N):
                h2 = 0.0
                for c in range(3):
                    centre[side, b, i, c] = 0.5 * (src[b, i, 0, c] + src[b, i, 1, c])
                    h2 += (src[b, i, 1, c] - src[b, i, 0, c]) ** 2
                reach[side, b, i] = 0.5 * np.sqrt(h2) + radius[b, i]
    for a_ in range(B):
        for b_ in range(B):
            side = 0 if a_ == b_ else 1
            for i in range(N):
                for j in range(N):
                    if a_ == b_ and not (self_collision and self_pairs[a_, i, j]):
                        continue
                    d2c = 0.0
                    for c in range(3):
                        d2c += (centre[0, a_, i, c] - centre[side, b_, j, c]) ** 2
                    rr = reach[0, a_, i] + reach[side, b_, j]
                    if d2c >= rr * rr:
                        continue
                    e0, e1 = ends[a_, i, 0], ends[a_, i, 1]
                    o0 = ends[a_, j, 0] if a_ == b_ else other[b_, j, 0]
                    o1 = ends[a_, j, 1] if a_ == b_ else other[b_, j, 1]
                    sm, tm = _closest(e0, e1, o0, o1)
                    s[a_, b_, i, j] = sm
                    t[a_, b_, i, j] = tm
                    d2 = 0.0
                    for c in range(3):
                        dc = e0[c] + sm * (e1[c] - e0[c]) - o0[c] - tm * (o1[c] - o0[c])
                        d2 += dc * dc
                    depth[a_, b_, i, j] = max(0.0, radius[a_, i] + radius[b_, j] - np.sqrt(d2 + 1e-18))


def segment_distance(a0: torch.Tensor, a1: torch.Tensor, b0: torch.Tensor, b1: torch.Tensor):
    """Closest points of segments a0-a1 and b0-b1, (..., 3) each (broadcast) -> (distance (...),
    s (...), t (...)) with the closest points a0 + s (a1 - a0), b0 + t (b1 - b0), s, t in [0, 1].
    s, t come from the compiled kernel (no gradient: at the closest points the distance's
    derivative along s and t is zero or they sit at a bound), the distance from them in torch, so
    it is differentiable in the end points."""
    a0, a1, b0, b1 = torch.broadcast_tensors(a0, a1, b0, b1)
    shape = a0.shape[:-1]
    flat = [np.ascontiguousarray(x.detach().reshape(-1, 3).numpy(), dtype=np.float64) for x in (a0, a1, b0, b1)]
    s_np = np.empty(flat[0].shape[0])
    t_np = np.empty(flat[0].shape[0])
    _closest_parameters(*flat, s_np, t_np)
    s = torch.from_numpy(s_np).to(a0.dtype).reshape(shape)
    t = torch.from_numpy(t_np).to(a0.dtype).reshape(shape)
    diff = a0 + s[..., None] * (a1 - a0) - b0 - t[..., None] * (b1 - b0)
    dist = torch.sqrt((diff * diff).sum(-1) + 1e-18)
    return dist, s, t


def capsule_penetration(ends_a: torch.Tensor, radius_a: torch.Tensor, ends_b: torch.Tensor, radius_b: torch.Tensor) -> torch.Tensor:
    """ends_a (B, N, 2, 3), radius_a (N,), ends_b (B, M, 2, 3), radius_b (M,) -> (B, N, M) penetration
    depth max(0, r_a + r_b - axis distance), metres."""
    d, _, _ = segment_distance(ends_a[:, :, None, 0], ends_a[:, :, None, 1], ends_b[:, None, :, 0], ends_b[:, None, :, 1])
    return torch.relu(radius_a[:, None] + radius_b[None, :] - d)


def pairwise_penetration(ends: torch.Tensor, capsules: list[Capsules], obstacles: torch.Tensor | None = None,
                         self_collision: bool = True):
    """ends (B, N, 2, 3) posed capsules of B people (one layout, per-person radii and self pairs from
    `capsules`); obstacles (B, N, 2, 3): where the *other* people's capsules are taken from (None:
    `ends`; a solver passes the others' capsules frozen at the start of an iteration).
    -> (pen, s, t), each (B, B, N, N): [a, b, i, j] = penetration depth of a's capsule i into b's
    capsule j (b == a: a's own non-neighbouring pairs, zero unless self_collision) and the closest
    points' parameters along i and j (0 where two capsules' bounding spheres are apart)."""
    B, N = ends.shape[:2]
    if B == 1 and not self_collision:  # nobody to collide with
        zero = ends.new_zeros(1, 1, N, N)
        return zero, zero, zero
    other = ends if obstacles is None else obstacles
    _, _, radius, radius_np, self_pairs, _, _ = _stacked(capsules)
    radius = radius.to(ends.dtype)  # (B, N)
    s_np, t_np, depth_np = np.zeros((B, B, N, N)), np.zeros((B, B, N, N)), np.zeros((B, B, N, N))
    f64 = lambda x: np.ascontiguousarray(x.detach().numpy(), dtype=np.float64)  # noqa: E731
    _capsule_contacts(f64(ends), f64(other), radius_np, self_pairs, self_collision, s_np, t_np, depth_np)
    s, t = torch.from_numpy(s_np).to(ends.dtype), torch.from_numpy(t_np).to(ends.dtype)
    if not (torch.is_grad_enabled() and (ends.requires_grad or other.requires_grad or radius.requires_grad)):
        return torch.from_numpy(depth_np).to(ends.dtype), s, t
    # differentiable in the end points: the overlapping pairs' depth again in torch with s, t held
    # (at the closest points the distance's derivative along them is zero or they sit at a bound)
    idx = tuple(torch.from_numpy(x) for x in np.nonzero(depth_np > 0))
    a_, b_, i, j = idx
    sa, tb = s[idx][:, None], t[idx][:, None]
    ob = torch.where((a_ == b_)[:, None, None], ends[a_, j], other[b_, j])
    diff = ends[a_, i, 0] + sa * (ends[a_, i, 1] - ends[a_, i, 0]) - ob[:, 0] - tb * (ob[:, 1] - ob[:, 0])
    depth = torch.relu(radius[a_, i] + radius[b_, j] - torch.sqrt((diff * diff).sum(-1) + 1e-18))
    return ends.new_zeros(B, B, N, N).index_put(idx, depth), s, t


def collision_term(ends: torch.Tensor, capsules: list[Capsules] | Capsules, self_collision: bool = True,
                   obstacles: torch.Tensor | None = None) -> torch.Tensor:
    """ends (B, N, 2, 3) posed capsules of B people (one layout; per-person radii via a list of B
    `Capsules`, or one shared) -> (B,) per person: sum of squared penetrations (m^2) against every
    other person plus, if self_collision, its own non-neighbouring pairs (see pairwise_penetration)."""
    caps = capsules if isinstance(capsules, list) else [capsules] * ends.shape[0]
    pen, _, _ = pairwise_penetration(ends, caps, obstacles, self_collision)
    return (pen * pen).flatten(1).sum(1)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) vertices, (F, 3) faces -> (V, 3) unit area-weighted vertex normals (outward for CCW faces)."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def mesh_penetration(vertices_a: np.ndarray, vertices_b: np.ndarray, faces: np.ndarray) -> dict[str, float]:
    """Validation metric between two posed meshes (V, 3) sharing `faces` (F, 3): every vertex of A
    inside B, judged by its nearest B vertex and that vertex's normal ((p - v) . n < 0), depth = distance
    to that vertex -> {"inside_fraction", "max_depth_m", "mean_depth_m"} (0 when none inside)."""
    from scipy.spatial import cKDTree

    lo, hi = vertices_b.min(0), vertices_b.max(0)
    cand = vertices_a[np.all((vertices_a >= lo) & (vertices_a <= hi), axis=1)]
    none = {"inside_fraction": 0.0, "max_depth_m": 0.0, "mean_depth_m": 0.0}
    if len(cand) == 0:
        return none
    dist, idx = cKDTree(vertices_b).query(cand)
    normals = vertex_normals(vertices_b, faces)
    inside = ((cand - vertices_b[idx]) * normals[idx]).sum(1) < 0
    if not inside.any():
        return none
    depth = dist[inside]
    return {"inside_fraction": float(inside.sum() / len(vertices_a)), "max_depth_m": float(depth.max()),
            "mean_depth_m": float(depth.mean())}
