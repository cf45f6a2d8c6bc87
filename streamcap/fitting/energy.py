"""The terms of the paper's fitting energy (Eq. 8-13), each a pure function over batched persons.

    E = sum_v E_J (data, Eq. 9-10) + E_p (priors, Eq. 11) + lambda_c E_c (collision, Eq. 12)
        + mu E_t (temporal shape, Eq. 13) [+ pose smoothness: ours, off in paper mode]

Shapes: B persons, V views, K = 135 wholebody135 keypoints; poses are SMPL-X axis-angle
(B, 55, 3). Every function returns (B,) energies so solvers can sum or inspect them per person.
The collision term lives in `streamcap.body.collision` (it needs the proxies).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from streamcap.body.priors import JOINT_LIMITS, GaussianMixturePrior, body_pose_prior, joint_limit_penalty, l2_prior
from streamcap.keypoints import wholebody135 as wb

PART_BODY, PART_HANDS, PART_FACE = 0, 1, 2
KEYPOINT_PART = torch.tensor([PART_BODY] * 25 + [PART_HANDS] * 42 + [PART_FACE] * 68)
assert KEYPOINT_PART.numel() == wb.NUM_KEYPOINTS

BODY_POSE = slice(1, 22)
HANDS = slice(25, 55)
JAW_EYES = slice(22, 25)


def squared_norm(x: torch.Tensor) -> torch.Tensor:
    """(..., D) -> (...) |x|^2 over the last axis, as a product with a ones vector: several times
    faster than .sum(-1) on CPU for the short (2, 3) axes of residuals and points."""
    return (x * x) @ x.new_ones(x.shape[-1])


def geman_mcclure(sq_error: torch.Tensor, sigma: float = 100.0) -> torch.Tensor:
    """(...) squared residual norms e^2 -> (...) rho(e) = e^2 / (sigma^2 + e^2) (Eq. 10), in [0, 1)."""
    return sq_error / (sigma * sigma + sq_error)


def part_weights(body: float, hands: float, face: float, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """Per-part gamma (Eq. 9) -> (135,) per-keypoint weights."""
    return torch.tensor([body, hands, face], dtype=dtype)[KEYPOINT_PART]


def data_term(uv: torch.Tensor, valid: torch.Tensor, observed: torch.Tensor, keypoint_weight: torch.Tensor,
              sigma: float = 100.0) -> torch.Tensor:
    """Eq. 9 summed over views: uv (B, V, K, 2) projected model keypoints, valid (B, V, K) bool (in
    front of the camera and a model keypoint), observed (B, V, K, 3) detections (x, y, conf; conf 0 =
    missing), keypoint_weight (K,) gamma -> (B,) sum_v sum_i gamma_i conf_i rho(|uv - obs|)."""
    w = observed[..., 2] * keypoint_weight * valid
    r = torch.where(valid[..., None], uv - observed[..., :2], torch.zeros_like(uv))
    return (w * geman_mcclure(squared_norm(r), sigma)).flatten(1).sum(1)


_LIMITS: dict[torch.dtype, torch.Tensor] = {}


def joint_limits(dtype: torch.dtype) -> torch.Tensor:
    """`streamcap.body.priors.JOINT_LIMITS` (55, 3, 2) as a tensor of dtype (converted once)."""
    if dtype not in _LIMITS:
        with torch.inference_mode(False):  # a plain tensor: autograd may save it later
            _LIMITS[dtype] = torch.as_tensor(JOINT_LIMITS, dtype=dtype)
    return _LIMITS[dtype]


@dataclass
class PriorWeights:
    """lambda of Eq. 11: body pose (learned GMM), joint limits, hand pose, jaw + eyes, shape,
    expression. Values are relative to the data term (which is <= 1 per keypoint and view)."""

    body_pose: float = 0.01
    joint_limits: float = 1.0
    hands: float = 0.005
    jaw_eyes: float = 0.05
    betas: float = 0.01
    expression: float = 0.01

    def scaled(self, factor: float) -> "PriorWeights":
        return PriorWeights(*(factor * v for v in vars(self).values()))


def prior_term(pose: torch.Tensor, betas: torch.Tensor, expression: torch.Tensor, weights: PriorWeights,
               pose_prior: GaussianMixturePrior | None = None) -> torch.Tensor:
    """Eq. 11: pose (B, 55, 3), betas (B, S), expression (B, E) -> (B,) weighted sum of the learned
    body-pose prior, joint-limit penalty, and L2 priors on hands, jaw/eyes, shape and expression."""
    B = pose.shape[0]
    e = weights.body_pose * body_pose_prior(pose[:, BODY_POSE].reshape(B, 63), pose_prior)
    e = e + weights.joint_limits * joint_limit_penalty(pose, joint_limits(pose.dtype))
    e = e + weights.hands * l2_prior(pose[:, HANDS])
    e = e + weights.jaw_eyes * l2_prior(pose[:, JAW_EYES])
    e = e + weights.betas * l2_prior(betas)
    if expression.shape[1]:
        e = e + weights.expression * l2_prior(expression)
    return e


SHAPE_NORM_EPS = 0.01


def temporal_shape_term(betas: torch.Tensor, reference: torch.Tensor | None, mu: float | torch.Tensor = 50.0,
                        eps: float = SHAPE_NORM_EPS) -> torch.Tensor:
    """Eq. 13 times mu: betas (B, S), reference (B, S) (the previous frame's or the track's consensus
    shape; None = no history), mu a float or (B,) per person (0: no history) -> (B,)
    mu (sqrt(|d|^2 + eps^2) - eps), d = betas - reference: the
    Euclidean norm (not squared) of Eq. 13, smoothed within eps of d = 0 so that it has a gradient
    and a bounded curvature there (mu / eps) for Gauss-Newton."""
    if reference is None:
        return betas.new_zeros(betas.shape[0])
    d = betas - reference
    return mu * (torch.sqrt((d * d).sum(1) + eps * eps) - eps)


def pose_smoothness_term(pose: torch.Tensor, transl: torch.Tensor, ref_pose: torch.Tensor | None,
                         ref_transl: torch.Tensor | None, weight: float | torch.Tensor,
                         transl_weight: float | torch.Tensor) -> torch.Tensor:
    """Ours (not in the paper): pose (B, 55, 3), transl (B, 3) vs a predicted reference ->
    (B,) weight |pose - ref_pose|^2 + transl_weight |transl - ref_transl|^2 (weights: floats or (B,)
    per person); zero without reference."""
    if ref_pose is None:
        return pose.new_zeros(pose.shape[0])
    dp = (pose - ref_pose).flatten(1)
    dt = transl - ref_transl
    return weight * (dp * dp).sum(1) + transl_weight * (dt * dt).sum(1)
