"""Pose and shape priors for fitting: pure, batched torch functions (no gated data needed).

Conventions: SMPL-X parameters, axis-angle, each joint's rotation expressed in its rest frame,
which for every model in streamcap is parallel to the model frame at rest (y up, facing +z,
subject's left +x; T-pose with palms down). See docs/BODY_MODELS.md for the tables and sources.

- `joint_limit_penalty(pose (B,55,3)) -> (B,)`: squared excess over per-axis anatomical limits.
- `body_pose_prior(body_pose (B,63), prior=None) -> (B,)`: Gaussian-mixture cost learned by
  tools/learn_pose_prior.py from real motion capture (CMU Graphics Lab Motion Capture Database:
  sitting, crouching, kneeling, bending, reaching, lying, walking; ships as data/pose_prior.npz).
- `l2_prior(x (B,...)) -> (B,)` for hands, jaw/eyes, shape and expression.
- `VPoser` / `load_vposer(path)`: a user-supplied VPoser v2 checkpoint (our own implementation of
  its encoder/decoder; human_body_prior is not imported).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch
from torch import nn

from streamcap.body.rotations import matrix_to_axis_angle, rotation_6d_to_matrix
from streamcap.body.skeleton import JOINT_NAMES, NUM_JOINTS

POSE_PRIOR_PATH = Path(__file__).parent / "data" / "pose_prior.npz"

# Per-axis limits (radians) on the rotation-vector components (x, y, z) of the subject's LEFT
# joints and the midline joints; right joints are the mirror image (x kept, y and z negated and
# swapped). Axes at rest: x = subject's left, y = up, z = forward. Sign rules (right-hand rule):
# knee flexion +x, hip flexion -x, hip abduction (left) +z, spine/neck flexion +x, ankle
# plantarflexion +x, arm elevation above the T-pose (left) +z, arm forward (left) -y, elbow
# flexion (left) -y, wrist/finger flexion (left, palm down) -z, jaw opening +x.
# Ranges follow normal adult active range of motion (AAOS, "Joint Motion: Method of Measuring and
# Recording", 1965; Norkin & White, "Measurement of Joint Motion", 5th ed.), widened by ~10 deg
# because a rotation vector only approximates a joint's anatomical angles and mocap fits need
# slack; SMPL-X spreads trunk and neck motion over several joints, so those ranges are split.
# Widened where real motion capture goes further (CMU clips, tools/learn_pose_prior.py
# suggest_limits: the category-balanced 0.5..99.5th percentile of clean clips plus 0.1 rad, rounded
# out to 0.05; never narrowed): hip flexion (deep squats, floor sitting), extension of the neck and
# head (looking ahead from a bent trunk), knee flexion (kneeling, squatting), ankle dorsiflexion and
# toe-out (squats, crouched walking), arm backwards (shoulder y), forearm twist at the wrist (x).
_LEFT_AND_MIDLINE_LIMITS: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    "pelvis": ((-math.pi, math.pi),) * 3,  # global orientation: free
    "left_hip": ((-2.6, 0.6), (-0.9, 1.05), (-0.65, 1.3)),
    "spine1": ((-0.4, 0.7), (-0.4, 0.4), (-0.4, 0.4)),
    "left_knee": ((-0.1, 2.85), (-0.3, 0.3), (-0.15, 0.15)),
    "spine2": ((-0.4, 0.6), (-0.4, 0.4), (-0.4, 0.4)),
    "left_ankle": ((-0.85, 1.0), (-0.7, 0.85), (-0.6, 0.6)),
    "spine3": ((-0.4, 0.6), (-0.4, 0.4), (-0.4, 0.4)),
    "left_foot": ((-0.9, 0.6), (-0.2, 0.2), (-0.2, 0.2)),
    "neck": ((-0.7, 0.8), (-0.8, 0.8), (-0.6, 0.6)),
    "left_collar": ((-0.3, 0.3), (-0.5, 0.4), (-0.3, 0.6)),
    "head": ((-0.7, 0.6), (-0.7, 0.7), (-0.5, 0.5)),
    "left_shoulder": ((-1.7, 1.7), (-2.4, 1.05), (-1.8, 1.7)),
    "left_elbow": ((-1.7, 1.7), (-2.7, 0.15), (-0.3, 0.3)),
    "left_wrist": ((-1.2, 1.65), (-0.5, 0.7), (-1.5, 1.3)),
    "jaw": ((-0.1, 0.6), (-0.2, 0.2), (-0.15, 0.15)),
    "left_eye": ((-0.6, 0.6), (-0.8, 0.8), (-0.15, 0.15)),
    # Finger joints: 1 = MCP (flexion and spread), 2/3 = PIP/DIP (flexion only).
    **{f"left_{f}1": ((-0.3, 0.3), (-0.45, 0.45), (-1.8, 0.5)) for f in ("index", "middle", "ring", "pinky")},
    **{f"left_{f}{k}": ((-0.2, 0.2), (-0.15, 0.15), (-2.0, 0.2)) for f in ("index", "middle", "ring", "pinky") for k in (2, 3)},
    # The thumb's rest axes are oblique to the model axes: generous box.
    "left_thumb1": ((-1.2, 1.2), (-1.2, 1.2), (-1.2, 1.2)),
    "left_thumb2": ((-1.0, 1.0), (-1.0, 1.0), (-1.0, 1.0)),
    "left_thumb3": ((-1.0, 1.0), (-1.0, 1.0), (-1.0, 1.0)),
}


def _limit_table() -> np.ndarray:
    """(55, 3, 2) [lower, upper] per joint and axis, in skeleton.JOINT_NAMES order."""
    table = np.zeros((NUM_JOINTS, 3, 2))
    for j, name in enumerate(JOINT_NAMES):
        if name.startswith("right_"):
            (x, y, z) = _LEFT_AND_MIDLINE_LIMITS["left_" + name[len("right_"):]]
            table[j] = (x, (-y[1], -y[0]), (-z[1], -z[0]))
        else:
            table[j] = _LEFT_AND_MIDLINE_LIMITS[name]
    return table


JOINT_LIMITS = _limit_table()


def joint_limit_penalty(pose: torch.Tensor, limits: np.ndarray | torch.Tensor = JOINT_LIMITS) -> torch.Tensor:
    """pose (B, 55, 3) axis-angle -> (B,) sum over joints and axes of squared excess (rad^2) beyond
    `limits` (55, 3, 2); zero inside the box, C1-smooth."""
    lim = torch.as_tensor(limits, dtype=pose.dtype, device=pose.device)
    if pose.shape[-2:] != lim.shape[:2]:
        raise ValueError(f"pose must be (B, {lim.shape[0]}, 3) axis-angle, got {tuple(pose.shape)}")
    below = torch.relu(lim[..., 0] - pose)
    above = torch.relu(pose - lim[..., 1])
    return (below * below + above * above).flatten(1).sum(1)


def l2_prior(x: torch.Tensor, mean: torch.Tensor | None = None, sigma: float | torch.Tensor = 1.0) -> torch.Tensor:
    """x (B, ...) -> (B,) sum of ((x - mean) / sigma)^2 over all but the batch dimension.

    The L2 prior for hands, jaw, eyes, betas (unit-variance shape space: sigma 1) and expression."""
    d = x if mean is None else x - mean
    return ((d / sigma) ** 2).flatten(1).sum(1)


@dataclass(frozen=True)
class GaussianMixturePrior:
    """weights (K,), means (K, D), precisions_cholesky (K, D, D) with precision = L L^T,
    log_det_precision (K,), provenance."""

    weights: torch.Tensor
    means: torch.Tensor
    precisions_cholesky: torch.Tensor
    log_det_precision: torch.Tensor
    provenance: str = ""

    def to(self, dtype: torch.dtype, device: torch.device | str | None = None) -> "GaussianMixturePrior":
        t = lambda a: a.to(dtype=dtype, device=device)  # noqa: E731
        return GaussianMixturePrior(t(self.weights), t(self.means), t(self.precisions_cholesky),
                                    t(self.log_det_precision), self.provenance)


def load_pose_prior(path: str | Path = POSE_PRIOR_PATH) -> GaussianMixturePrior:
    """Read a pose-prior .npz written by tools/learn_pose_prior.py (float32 tensors)."""
    path = Path(path)
    keys = ("weights", "means", "precisions_cholesky", "log_det_precision")
    try:
        with np.load(path) as f:
            missing = [k for k in keys if k not in f]
            if missing:
                raise ValueError(f"{path}: missing fields {missing}; expected {list(keys)} "
                                 "(written by tools/learn_pose_prior.py)")
            arrays = {k: torch.from_numpy(np.asarray(f[k], dtype=np.float32)) for k in keys}
            provenance = str(f["provenance"]) if "provenance" in f else ""
    except FileNotFoundError:
        raise FileNotFoundError(f"pose prior file not found: {path} (run tools/learn_pose_prior.py)") from None
    k, d = arrays["means"].shape
    if arrays["precisions_cholesky"].shape != (k, d, d) or arrays["weights"].shape != (k,):
        raise ValueError(f"{path}: inconsistent shapes: means {tuple(arrays['means'].shape)}, "
                         f"precisions_cholesky {tuple(arrays['precisions_cholesky'].shape)}, "
                         f"weights {tuple(arrays['weights'].shape)}; expected (K,D), (K,D,D), (K,)")
    return GaussianMixturePrior(provenance=provenance, **arrays)


@lru_cache(maxsize=1)
def _default_pose_prior() -> GaussianMixturePrior:
    return load_pose_prior()


def gmm_cost(x: torch.Tensor, prior: GaussianMixturePrior) -> torch.Tensor:
    """x (B, D) -> (B,) max-mixture negative log-likelihood (as SMPLify), shifted so its minimum,
    at the mean of the most probable component, is 0:
    min_k [0.5 |L_k^T (x - mu_k)|^2 - log w_k - 0.5 log det P_k] - min_k [-log w_k - 0.5 log det P_k]."""
    p = prior.to(x.dtype, x.device)
    d = x[:, None, :] - p.means[None]  # (B, K, D)
    z = torch.einsum("bkd,kde->bke", d, p.precisions_cholesky)  # rows of (x - mu)^T L
    const = -torch.log(p.weights) - 0.5 * p.log_det_precision  # (K,)
    return (0.5 * (z * z).sum(-1) + const).min(dim=1).values - const.min()


def body_pose_prior(body_pose: torch.Tensor, prior: GaussianMixturePrior | None = None) -> torch.Tensor:
    """body_pose (B, 63) axis-angle (SMPL-X joints 1..21) -> (B,) learned pose cost (>= 0, 0 at the
    most probable mode); `prior` defaults to the shipped data/pose_prior.npz."""
    if body_pose.dim() != 2 or body_pose.shape[1] != 63:
        raise ValueError(f"body_pose must be (B, 63) axis-angle, got {tuple(body_pose.shape)}")
    return gmm_cost(body_pose, prior if prior is not None else _default_pose_prior())


class VPoser(nn.Module):
    """VPoser v2 (Pavlakos et al. 2019; human_body_prior V02_05 layout): encoder body_pose (B,63) ->
    latent Normal(mu, sigma) (B,32); decoder latent -> body_pose (B,63) axis-angle. Module names
    match the checkpoint's `encoder_net.*` / `decoder_net.*` keys."""

    def __init__(self, num_neurons: int = 512, latent_dim: int = 32, num_joints: int = 21):
        super().__init__()
        n_in = num_joints * 3
        self.num_joints = num_joints
        self.latent_dim = latent_dim
        self.encoder_net = nn.Sequential(
            nn.Flatten(),
            nn.BatchNorm1d(n_in),
            nn.Linear(n_in, num_neurons),
            nn.LeakyReLU(),
            nn.BatchNorm1d(num_neurons),
            nn.Dropout(0.1),
            nn.Linear(num_neurons, num_neurons),
            nn.Linear(num_neurons, num_neurons),
            _NormalHead(num_neurons, latent_dim),
        )
        self.decoder_net = nn.Sequential(
            nn.Linear(latent_dim, num_neurons),
            nn.LeakyReLU(),
            nn.Dropout(0.1),
            nn.Linear(num_neurons, num_neurons),
            nn.LeakyReLU(),
            nn.Linear(num_neurons, num_joints * 6),
        )

    def encode(self, body_pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """body_pose (B, 63) -> (mu (B, L), sigma (B, L)) of the latent posterior."""
        return self.encoder_net(body_pose)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """z (B, L) -> body_pose (B, 63) axis-angle."""
        out = self.decoder_net(z).reshape(-1, self.num_joints, 3, 2)
        # VPoser's 6D layout is the 3x2 matrix row-major; columns are the two basis vectors.
        rot = rotation_6d_to_matrix(torch.cat((out[..., 0], out[..., 1]), dim=-1))
        return matrix_to_axis_angle(rot).reshape(-1, self.num_joints * 3)


class _NormalHead(nn.Module):
    def __init__(self, n_in: int, latent_dim: int):
        super().__init__()
        self.mu = nn.Linear(n_in, latent_dim)
        self.logvar = nn.Linear(n_in, latent_dim)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.mu(x), nn.functional.softplus(self.logvar(x))


def load_vposer(path: str | Path) -> VPoser:
    """Load a VPoser v2 checkpoint (a PyTorch Lightning .ckpt with `state_dict` whose keys start with
    `vp_model.`, or a bare state dict) into an eval-mode `VPoser`; layer sizes are read from it."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"VPoser checkpoint not found: {path} (VPoser v2 comes from "
                                "https://smpl-x.is.tue.mpg.de, registration required)")
    raw = torch.load(path, map_location="cpu", weights_only=False)
    state = raw.get("state_dict", raw) if isinstance(raw, dict) else None
    if not isinstance(state, dict):
        raise ValueError(f"{path}: expected a state dict or a checkpoint with 'state_dict', got {type(raw).__name__}")
    state = {k.removeprefix("vp_model."): v for k, v in state.items()
             if k.removeprefix("vp_model.").startswith(("encoder_net.", "decoder_net."))}
    try:
        num_neurons, latent_dim = state["decoder_net.0.weight"].shape
        num_joints = state["decoder_net.5.weight"].shape[0] // 6
    except KeyError as e:
        raise ValueError(f"{path}: missing VPoser v2 key {e.args[0]!r} (expected decoder_net.0/3/5 and "
                         "encoder_net.* weights)") from None
    model = VPoser(num_neurons=num_neurons, latent_dim=latent_dim, num_joints=num_joints)
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    if missing or unexpected:
        raise ValueError(f"{path}: not a VPoser v2 checkpoint: missing {missing[:5]}, unexpected {unexpected[:5]}")
    return model.eval()


def vposer_prior(model: VPoser, body_pose: torch.Tensor) -> torch.Tensor:
    """body_pose (B, 63) -> (B,) squared norm of the VPoser posterior mean (the latent prior
    |z|^2 evaluated at the pose's encoding); for latent-space fitting use l2_prior(z) and
    model.decode(z)."""
    mu, _ = model.encode(body_pose)
    return (mu * mu).sum(1)
