"""A rig as torch tensors, and its batched projection with the analytic Jacobian (OpenCV model).

Convention (docs/CONVENTIONS.md): x_cam = R X + t; pixel = K distort(x_cam / z), distortion
(k1, k2, p1, p2, k3). Points at or behind z = `MIN_DEPTH` are flagged invalid.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from streamcap.cameras.camera import Rig

MIN_DEPTH = 1e-3


@dataclass(frozen=True)
class RigTensors:
    """K (V, 3, 3), R (V, 3, 3), t (V, 3), dist (V, 5) of a rig; names in rig order; derived: KR, Kt
    and `distorted` (False: every view is a pinhole camera, `project` takes its fast path)."""

    K: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    dist: torch.Tensor
    names: tuple[str, ...]
    KR: torch.Tensor = field(init=False, repr=False)  # K R (V, 3, 3)
    Kt: torch.Tensor = field(init=False, repr=False)  # K t (V, 3)
    distorted: bool = field(init=False)  # any view with nonzero distortion

    @classmethod
    def from_rig(cls, rig: Rig, dtype: torch.dtype = torch.float64) -> "RigTensors":
        st = lambda xs: torch.as_tensor(np.stack(xs), dtype=dtype)  # noqa: E731
        cams = rig.cameras
        return cls(st([c.K for c in cams]), st([c.R for c in cams]), st([c.t for c in cams]),
                   st([c.dist for c in cams]), tuple(rig.names))

    def __post_init__(self):
        # constants of the pinhole fast path
        object.__setattr__(self, "KR", self.K @ self.R)
        object.__setattr__(self, "Kt", (self.K @ self.t.unsqueeze(-1)).squeeze(-1))
        object.__setattr__(self, "distorted", bool((self.dist != 0).any()))

    def __len__(self) -> int:
        return self.K.shape[0]


def project(X: torch.Tensor, rig: RigTensors):
    """X (B, N, 3) world -> uv (B, V, N, 2) pixels, valid (B, V, N) bool (in front of the camera)
    (differentiable; the streaming solver's Jacobian is `streamcap.fitting.energy_kernels`' own). A rig
    without distortion takes the pinhole path (a few ops instead of ~150; same numbers)."""
    if rig.distorted:
        return project_distorted(X, rig)
    uvw = torch.einsum("vij,bnj->bvni", rig.KR, X) + rig.Kt[None, :, None, :]
    z = uvw[..., 2]
    valid = z > MIN_DEPTH
    iz = (1.0 / torch.where(valid, z, torch.ones_like(z))).unsqueeze(-1)
    return uvw[..., :2] * iz, valid


def project_distorted(X: torch.Tensor, rig: RigTensors):
    """`project` with the full OpenCV distortion model (any rig)."""
    xc = torch.einsum("vij,bnj->bvni", rig.R, X) + rig.t[None, :, None, :]
    z = xc[..., 2]
    valid = z > MIN_DEPTH
    zs = torch.where(valid, z, torch.ones_like(z))
    x, y = xc[..., 0] / zs, xc[..., 1] / zs
    d = rig.dist[None, :, None, :]
    k1, k2, p1, p2, k3 = d.unbind(-1)
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    K = rig.K[None, :, None]
    fx, fy, sk, cx, cy = K[..., 0, 0], K[..., 1, 1], K[..., 0, 1], K[..., 0, 2], K[..., 1, 2]
    return torch.stack((fx * xd + sk * yd + cx, fy * yd + cy), dim=-1), valid
