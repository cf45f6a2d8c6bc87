"""A rig as torch tensors, and its batched projection with the analytic Jacobian (OpenCV model).

Convention (docs/CONVENTIONS.md): x_cam = R X + t; pixel = K distort(x_cam / z), distortion
(k1, k2, p1, p2, k3). Points at or behind z = `MIN_DEPTH` are flagged invalid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from streamcap.cameras.camera import Rig

MIN_DEPTH = 1e-3


@dataclass(frozen=True)
class RigTensors:
    """K (V, 3, 3), R (V, 3, 3), t (V, 3), dist (V, 5) of a rig; names in rig order."""

    K: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    dist: torch.Tensor
    names: tuple[str, ...]

    @classmethod
    def from_rig(cls, rig: Rig, dtype: torch.dtype = torch.float64) -> "RigTensors":
        st = lambda xs: torch.as_tensor(np.stack(xs), dtype=dtype)  # noqa: E731
        cams = rig.cameras
        return cls(st([c.K for c in cams]), st([c.R for c in cams]), st([c.t for c in cams]),
                   st([c.dist for c in cams]), tuple(rig.names))

    def __len__(self) -> int:
        return self.K.shape[0]


def project(X: torch.Tensor, rig: RigTensors, with_jacobian: bool = False):
    """X (B, N, 3) world -> uv (B, V, N, 2) pixels, valid (B, V, N) bool (in front of the camera),
    and with_jacobian: d uv / d X (B, V, N, 2, 3) (else None)."""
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
    uv = torch.stack((fx * xd + sk * yd + cx, fy * yd + cy), dim=-1)
    if not with_jacobian:
        return uv, valid, None
    dradial = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
    j00 = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
    j01 = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
    j11 = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
    # d pixel / d (x, y) normalized: K[:2,:2] @ d(xd, yd)/d(x, y)
    a00 = fx * j00 + sk * j01
    a01 = fx * j01 + sk * j11
    a10 = fy * j01
    a11 = fy * j11
    # d (x, y) / d xc = [[1/z, 0, -x/z], [0, 1/z, -y/z]]
    iz = 1.0 / zs
    zero = torch.zeros_like(iz)
    dn = torch.stack((torch.stack((iz, zero, -x * iz), -1), torch.stack((zero, iz, -y * iz), -1)), -2)
    a = torch.stack((torch.stack((a00, a01), -1), torch.stack((a10, a11), -1)), -2)  # (B, V, N, 2, 2)
    jac = a @ dn @ rig.R[None, :, None]
    return uv, valid, jac
