"""Batched rotation conversions in torch (axis-angle, matrices, quaternions xyzw, 6D).

All functions are pure, work on any leading batch shape, keep dtype/device, and are safe to
differentiate (including at zero angle) and to use under torch.func (no data-dependent Python
control flow: small-angle cases use Taylor series selected with torch.where).
"""

from __future__ import annotations

import torch

# Below this squared angle the closed forms lose precision; their Taylor series are exact to
# float64 rounding there.
_SMALL_ANGLE_SQ = 1e-6


_EYE3: dict = {}


def _eye3(like: torch.Tensor) -> torch.Tensor:
    """Cached 3x3 identity with like's dtype and device (saves an allocation per call)."""
    key = (like.dtype, like.device)
    eye = _EYE3.get(key)
    if eye is None:
        eye = _EYE3[key] = torch.eye(3, dtype=like.dtype, device=like.device)
    return eye


def skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrix [v]_x."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack((o, -z, y, z, o, -x, -y, x, o), dim=-1).reshape(v.shape[:-1] + (3, 3))


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle (unit axis times angle, radians) -> (..., 3, 3) rotation (Rodrigues)."""
    theta_sq = (axis_angle * axis_angle).sum(-1, keepdim=True)  # (..., 1)
    small = theta_sq < _SMALL_ANGLE_SQ
    # The safe value keeps the unused branch (and its gradient) finite at zero angle.
    theta_sq_safe = torch.where(small, 1.0, theta_sq)
    theta = torch.sqrt(theta_sq_safe)
    # sin(t)/t and (1 - cos t)/t^2; their series' next terms are below 1e-14 here.
    a = torch.where(small, 1.0 - theta_sq / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta_sq / 24.0, (1.0 - torch.cos(theta)) / theta_sq_safe)
    # R = I + a K + b K^2 = cos(t) I + a K + b r r^T, built elementwise (no tiny batched matmuls).
    cos = (1.0 - b * theta_sq).unsqueeze(-1)
    br = (b * axis_angle).unsqueeze(-1)
    return cos * _eye3(axis_angle) + skew(a * axis_angle) + br * axis_angle.unsqueeze(-2)


def quaternion_to_matrix(quaternion: torch.Tensor) -> torch.Tensor:
    """(..., 4) quaternion (x, y, z, w), any norm > 0 -> (..., 3, 3) rotation."""
    x, y, z, w = quaternion.unbind(-1)
    s = 2.0 / (quaternion * quaternion).sum(-1)
    m = torch.stack(
        (
            1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w),
            s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w),
            s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y),
        ),
        dim=-1,
    )
    return m.reshape(quaternion.shape[:-1] + (3, 3))


def matrix_to_quaternion(matrix: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation -> (..., 4) unit quaternion (x, y, z, w) with w >= 0."""
    m = matrix
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # Four candidate solutions, each well conditioned when its largest component is large
    # (Shepperd's method); pick per element the one with the largest component.
    q_abs_sq = torch.stack(
        (1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22, 1 + m00 + m11 + m22), dim=-1
    )
    q_abs = torch.sqrt(torch.clamp(q_abs_sq, min=1e-12))  # 2*|x|, 2*|y|, 2*|z|, 2*|w|
    m21_m12 = m[..., 2, 1] - m[..., 1, 2]
    m02_m20 = m[..., 0, 2] - m[..., 2, 0]
    m10_m01 = m[..., 1, 0] - m[..., 0, 1]
    m10p01 = m[..., 1, 0] + m[..., 0, 1]
    m02p20 = m[..., 0, 2] + m[..., 2, 0]
    m21p12 = m[..., 2, 1] + m[..., 1, 2]
    cand = torch.stack(
        (
            torch.stack((q_abs[..., 0] ** 2, m10p01, m02p20, m21_m12), dim=-1),
            torch.stack((m10p01, q_abs[..., 1] ** 2, m21p12, m02_m20), dim=-1),
            torch.stack((m02p20, m21p12, q_abs[..., 2] ** 2, m10_m01), dim=-1),
            torch.stack((m21_m12, m02_m20, m10_m01, q_abs[..., 3] ** 2), dim=-1),
        ),
        dim=-2,
    ) / (2.0 * q_abs[..., :, None])
    best = q_abs.argmax(dim=-1, keepdim=True)  # (..., 1)
    q = torch.gather(cand, -2, best[..., None].expand(best.shape[:-1] + (1, 4))).squeeze(-2)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., 3:4] < 0, -q, q)


def quaternion_to_axis_angle(quaternion: torch.Tensor) -> torch.Tensor:
    """(..., 4) unit quaternion (x, y, z, w) -> (..., 3) axis-angle with angle in [0, pi]."""
    q = torch.where(quaternion[..., 3:4] < 0, -quaternion, quaternion)
    v = q[..., :3]
    w = q[..., 3:4]
    s_sq = (v * v).sum(-1, keepdim=True)
    small = s_sq < _SMALL_ANGLE_SQ
    s = torch.sqrt(torch.where(small, torch.ones_like(s_sq), s_sq))
    # angle / sin(angle/2) with angle = 2 atan2(s, w); near zero its series in s (w ~ 1).
    factor = torch.where(small, 2.0 / w - (2.0 / 3.0) * s_sq / (w * w * w), 2.0 * torch.atan2(s, w) / s)
    return v * factor


def matrix_to_axis_angle(matrix: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation -> (..., 3) axis-angle with angle in [0, pi]."""
    return quaternion_to_axis_angle(matrix_to_quaternion(matrix))


def axis_angle_to_quaternion(axis_angle: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle -> (..., 4) unit quaternion (x, y, z, w)."""
    theta_sq = (axis_angle * axis_angle).sum(-1, keepdim=True)
    small = theta_sq < _SMALL_ANGLE_SQ
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta_sq), theta_sq))
    half_sinc = torch.where(small, 0.5 - theta_sq / 48.0, torch.sin(0.5 * theta) / theta)
    w = torch.where(small, 1.0 - theta_sq / 8.0, torch.cos(0.5 * theta))
    return torch.cat((axis_angle * half_sinc, w), dim=-1)


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """(..., 6) first two matrix columns (Zhou et al. 2019) -> (..., 3, 3) via Gram-Schmidt."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = a1 / torch.linalg.vector_norm(a1, dim=-1, keepdim=True)
    a2p = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2p / torch.linalg.vector_norm(a2p, dim=-1, keepdim=True)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), dim=-1)


def matrix_to_rotation_6d(matrix: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation -> (..., 6) its first two columns concatenated."""
    return torch.cat((matrix[..., :, 0], matrix[..., :, 1]), dim=-1)
