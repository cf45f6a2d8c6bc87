"""Collision proxies: capsules per body part, derived from a body model and its shape, posed with
the skeleton, with a differentiable penetration measure between people and within one person.

A capsule belongs to one joint (the part whose vertices that joint skins most): its two end points
are fixed in that joint's rest frame and its radius is the median distance of the part's rest
vertices from the axis (the axis is the part's principal direction, clipped to where its vertices
are). Posed: end = G_j (end_rest - J_j^rest) + P_j, exactly how LBS moves a vertex skinned only
by joint j. Between two people every capsule pair counts; within one person pairs that are close in
the kinematic tree (<= 2 edges) or already overlap at rest are excluded. Penetration of a pair is
max(0, r_a + r_b - distance between the axes) (metres); the energy is its square summed.

The validation metric `mesh_penetration` is mesh based: a vertex of A is inside B when it lies behind
B's nearest vertex along that vertex's normal (the sign of the nearest-vertex signed distance, exact
in the limit of a dense closed mesh); its depth is the distance to that vertex.
"""

from __future__ import annotations

from dataclasses import dataclass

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


_OWNER_CACHE: dict[int, tuple[object, np.ndarray]] = {}


def _owner(data: BodyModelData) -> np.ndarray:
    """(V,) the joint that skins each vertex most (cached per model data)."""
    hit = _OWNER_CACHE.get(id(data))
    if hit is None or hit[0] is not data:
        hit = (data, np.asarray(data.lbs_weights).argmax(axis=1))
        _OWNER_CACHE[id(data)] = hit
    return hit[1]


def build_capsules(data: BodyModelData, betas: np.ndarray | None = None, parts: tuple[str, ...] = BODY_PARTS,
                   dtype: torch.dtype = torch.float64) -> Capsules:
    """Capsules of `parts` for the rest mesh of `data` with shape `betas` (S,) (None = mean shape)."""
    v = np.asarray(data.v_template, dtype=np.float64)
    if betas is not None:
        b = np.asarray(betas, dtype=np.float64).ravel()
        v = v + np.asarray(data.shapedirs[:, :, : b.size], dtype=np.float64) @ b
    j_rest = np.asarray(data.J_regressor, dtype=np.float64) @ v
    owner = _owner(data)
    joints, ends, radii, names = [], [], [], []
    for name in parts:
        j = JOINT_NAMES.index(name)
        pts = v[owner == j]
        if len(pts) < 8:
            continue
        center = pts.mean(0)
        _, _, vt = np.linalg.svd(pts - center, full_matrices=False)
        axis = vt[0]
        s = (pts - center) @ axis
        perp = np.linalg.norm((pts - center) - s[:, None] * axis, axis=1)
        r = float(np.percentile(perp, 70))
        lo, hi = np.percentile(s, [5, 95])
        # the capsule's round caps cover the last radius of the axis
        lo, hi = min(lo + r, 0.5 * (lo + hi)), max(hi - r, 0.5 * (lo + hi))
        e = np.stack([center + lo * axis, center + hi * axis]) - j_rest[j]
        joints.append(j)
        ends.append(e)
        radii.append(r)
        names.append(name)
    n = len(names)
    joint = np.array(joints, dtype=np.int64)
    ends_a = np.array(ends).reshape(n, 2, 3)
    radius = np.array(radii)
    tree = _tree_distance()[np.ix_(joint, joint)]
    world = ends_a + j_rest[joint][:, None]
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


def pose_capsules_batch(capsules: list[Capsules], rot_world: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
    """One `Capsules` per person (same parts), rot_world (B, J, 3, 3), joints (B, J, 3) -> (B, N, 2, 3)."""
    joint = capsules[0].joint
    ends = torch.stack([c.ends for c in capsules]).to(rot_world.dtype)  # (B, N, 2, 3)
    return torch.einsum("bnij,bnej->bnei", rot_world[:, joint], ends) + joints[:, joint, None]


_ONES: dict[tuple, torch.Tensor] = {}


def _dot(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """(..., 3) x (..., 3) -> (...) dot products; a product with a ones vector, which is several
    times faster than .sum(-1) over a length-3 last axis on CPU."""
    w = u * v
    key = (w.dtype, w.device)
    ones = _ONES.get(key)
    if ones is None:
        with torch.inference_mode(False):  # a plain tensor: autograd may save it later
            ones = _ONES[key] = torch.ones(3, dtype=w.dtype, device=w.device)
    return w @ ones


def segment_distance(a0: torch.Tensor, a1: torch.Tensor, b0: torch.Tensor, b1: torch.Tensor):
    """Closest points of segments a0-a1 and b0-b1, (..., 3) each (broadcast) -> (distance (...),
    s (...), t (...)) with the closest points a0 + s (a1 - a0), b0 + t (b1 - b0), s, t in [0, 1]
    (Ericson, Real-Time Collision Detection, 5.1.9; degenerate segments handled)."""
    d1, d2, r = a1 - a0, b1 - b0, a0 - b0
    a = _dot(d1, d1)
    e = _dot(d2, d2)
    f = _dot(d2, r)
    c = _dot(d1, r)
    b = _dot(d1, d2)
    eps = 1e-12
    denom = a * e - b * b
    # (nearly) parallel axes: start from s = 0; a relative threshold keeps s from cancellation noise
    general = denom > 1e-9 * a * e + eps
    s = torch.where(general, ((b * f - c * e) / torch.where(general, denom, torch.ones_like(denom))).clamp(0, 1),
                    torch.zeros_like(denom))
    es = torch.where(e > eps, e, torch.ones_like(e))
    t = torch.where(e > eps, (b * s + f) / es, torch.zeros_like(e))
    # t outside [0, 1]: clamp it and recompute s for the clamped t
    as_ = torch.where(a > eps, a, torch.ones_like(a))
    s = torch.where(t < 0, (-c / as_).clamp(0, 1), torch.where(t > 1, ((b - c) / as_).clamp(0, 1), s))
    s = torch.where(e > eps, s, (-c / as_).clamp(0, 1))  # b is a point: closest point of a to it
    s = torch.where(a > eps, s, torch.zeros_like(s))
    t = t.clamp(0, 1)
    p = a0 + s[..., None] * d1
    q = b0 + t[..., None] * d2
    diff = p - q
    dist = torch.sqrt(_dot(diff, diff) + 1e-18)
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
    points' parameters along i and j."""
    B, N = ends.shape[:2]
    if B == 1 and not self_collision:  # nobody to collide with
        zero = ends.new_zeros(1, 1, N, N)
        return zero, zero, zero
    other = ends if obstacles is None else obstacles
    radius = torch.stack([c.radius.to(ends.dtype) for c in capsules])  # (B, N)
    d, s, t = segment_distance(ends[:, None, :, None, 0], ends[:, None, :, None, 1],
                               other[None, :, None, :, 0], other[None, :, None, :, 1])
    eye = torch.eye(B, dtype=torch.bool)[:, :, None, None]
    if self_collision:
        # self pairs always use the person's own (moving) capsules
        ds, ss, ts = segment_distance(ends[:, :, None, 0], ends[:, :, None, 1], ends[:, None, :, 0], ends[:, None, :, 1])
        d = torch.where(eye, ds[:, None], d)
        s = torch.where(eye, ss[:, None], s)
        t = torch.where(eye, ts[:, None], t)
        self_mask = torch.stack([c.self_pairs for c in capsules])
    else:
        self_mask = torch.zeros(B, N, N, dtype=torch.bool)
    mask = torch.where(eye, self_mask[:, None], torch.ones_like(self_mask[:, None]))
    pen = torch.relu(radius[:, None, :, None] + radius[None, :, None, :] - d) * mask
    return pen, s, t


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
