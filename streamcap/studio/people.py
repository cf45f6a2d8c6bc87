"""People in the studio: scripted motion -> SMPL-X parameters -> posed 3D keypoints (one batched forward).

Feet are put on the floor (z = 0) frame by frame at the model's own toe and heel keypoints, before
the arm reaches are solved, so that reach targets on another person's body are where that body is.
`people_from_params` skins given per-frame SMPL-X parameters instead (e.g. retargeted mocap) and
puts each frame's lowest vertex on the floor (so seated, kneeling and lying bodies rest on it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import torch

from streamcap.body.model import BodyModel
from streamcap.keypoints import wholebody135 as wb
from streamcap.studio.kinematics import J, RestSkeleton, forward_kinematics
from streamcap.studio.motion import PAIR_PRESETS, apply_reaches, build_scripts, synthesize_poses, to_smplx_params

FOOT_KEYPOINTS = [wb.index(n) for n in ("left_big_toe", "left_small_toe", "left_heel", "right_big_toe",
                                         "right_small_toe", "right_heel")]
# (joint, foot keypoints it carries)
_FOOT_RIGS = ((J["left_ankle"], [wb.index("left_heel")]), (J["right_ankle"], [wb.index("right_heel")]),
              (J["left_foot"], [wb.index("left_big_toe"), wb.index("left_small_toe")]),
              (J["right_foot"], [wb.index("right_big_toe"), wb.index("right_small_toe")]))
BETA_STD = 0.7  # shape spread between people (in units of the model's shape components)
NUM_SHAPE_VARIED = 10


@dataclass
class People:
    """Ground truth of every person over the whole take (P people, F frames):
    keypoints (P, F, 135, 3) m world; keypoint_valid (135,) bool; joints (P, F, 55, 3);
    present (P, F) bool (in the capture area); params: per person SMPL-X-named arrays with a
    leading frame axis (betas (F, S) repeated); vertices (P, F, V, 3) or None."""

    keypoints: np.ndarray
    keypoint_valid: np.ndarray
    joints: np.ndarray
    present: np.ndarray
    params: list[dict[str, np.ndarray]]
    vertices: np.ndarray | None = None

    @property
    def num_people(self) -> int:
        return int(self.keypoints.shape[0])


def _forward(model: BodyModel, params: list[dict[str, np.ndarray]], keypoints_only: bool):
    """Run the model once over all people x frames -> BodyOutput with batch P*F."""
    names = params[0].keys()
    batch = {k: torch.as_tensor(np.concatenate([p[k] for p in params]), dtype=model_dtype(model)) for k in names}
    with torch.no_grad():
        return model.forward(**batch, keypoints_only=keypoints_only)


def model_dtype(model: BodyModel) -> torch.dtype:
    return next(iter(model.buffers())).dtype


def simulate_people(preset: str, num_people: int, num_frames: int, fps: float, rng: np.random.Generator,
                    model: BodyModel, with_vertices: bool = False) -> People:
    """Script, pose and skin `num_people` people for a preset (see streamcap.studio.motion.PRESETS).
    A pair preset with one person simulates the partner too but leaves them out (a handshake with
    nobody), so that single-person tests still get the gesture."""
    if preset in PAIR_PRESETS and num_people == 1:
        both = simulate_people(preset, 2, num_frames, fps, rng, model, with_vertices)
        return People(both.keypoints[:1], both.keypoint_valid, both.joints[:1], both.present[:1], both.params[:1],
                      None if both.vertices is None else both.vertices[:1])
    if num_frames < 1:
        raise ValueError(f"render_scene: num_frames must be >= 1, got {num_frames}")
    if fps <= 0:
        raise ValueError(f"render_scene: fps must be > 0, got {fps}")
    shape_rng, motion_rng, style_rng = rng.spawn(3)
    S, E = model.num_betas, model.num_expression
    betas = np.zeros((num_people, S))
    k = min(S, NUM_SHAPE_VARIED)
    betas[:, :k] = np.clip(shape_rng.normal(0, BETA_STD, (num_people, k)), -2, 2)
    with torch.no_grad():
        rest_out = model.forward(betas=torch.as_tensor(betas, dtype=model_dtype(model)), keypoints_only=True)
    rests = [RestSkeleton.from_joints(j) for j in rest_out.joints.double().numpy()]

    scripts = build_scripts(preset, num_people, num_frames, fps, motion_rng, rests)
    style_rngs = style_rng.spawn(num_people)
    poses = [synthesize_poses(s, r, fps, g, E) for s, r, g in zip(scripts, rests, style_rngs)]

    # feet on the floor before the reaches are solved (their targets sit on other people's bodies):
    # toe and heel points ride rigidly on the foot and ankle joints, close enough to LBS here; the
    # residual (millimetres) is removed exactly after skinning
    rest_kp = rest_out.keypoints.double().numpy()
    for p, r, kp in zip(poses, rests, rest_kp):
        G, X = forward_kinematics(r, p["global_rot"], p["transl"], p["local"])
        feet = [X[:, j, None] + np.einsum("fij,nj->fni", G[:, j], kp[idx] - r.joints[j]) for j, idx in _FOOT_RIGS]
        p["transl"][:, 2] -= np.concatenate(feet, axis=1)[..., 2].min(axis=1)

    apply_reaches(scripts, rests, poses)
    params = [to_smplx_params(p, b) for p, b in zip(poses, betas)]
    out = _forward(model, params, keypoints_only=not with_vertices)
    keypoints = out.keypoints.double().numpy().reshape(num_people, num_frames, -1, 3)
    joints = out.joints.double().numpy().reshape(num_people, num_frames, -1, 3)
    vertices = None if out.vertices is None else out.vertices.double().numpy().reshape(num_people, num_frames, -1, 3)
    residual = keypoints[:, :, FOOT_KEYPOINTS, 2].min(axis=2)  # (P, F)
    for p, param in enumerate(params):
        param["transl"][:, 2] -= residual[p].astype(param["transl"].dtype)
    keypoints[..., 2] -= residual[..., None]
    joints[..., 2] -= residual[..., None]
    if vertices is not None:
        vertices[..., 2] -= residual[..., None]
    return People(keypoints=keypoints, keypoint_valid=out.keypoint_valid.numpy().astype(bool), joints=joints,
                  present=np.stack([s.present for s in scripts]), params=params, vertices=vertices)


SMPLX_PARAM_SIZES = {"global_orient": 3, "body_pose": 63, "jaw_pose": 3, "leye_pose": 3, "reye_pose": 3,
                     "left_hand_pose": 45, "right_hand_pose": 45, "transl": 3}


def people_from_params(model: BodyModel, motion: Sequence[Mapping[str, np.ndarray]], present: np.ndarray | None = None,
                       floor: bool = True, with_vertices: bool = False) -> People:
    """Skin given motion: one SMPL-X-named dict per person of per-frame arrays (F, D) in the
    studio's world (z up, metres; global_orient maps the model frame to the world), betas (S,) or
    (F, S), expression likewise; missing names are zeros, all people have the same F.
    floor: shift each person's transl along z, frame by frame, so that the lowest mesh vertex
    touches z = 0 (seated, kneeling, lying people rest on the floor; jumps are flattened).
    present (P, F) bool: in the capture area (default: always)."""
    if not motion:
        raise ValueError("render_scene: motion must hold at least one person")
    P = len(motion)
    frames = {int(np.asarray(m["body_pose"] if "body_pose" in m else m["global_orient"]).shape[0]) for m in motion}
    if len(frames) != 1 or min(frames) < 1:
        raise ValueError(f"render_scene: every person's motion needs the same number (>= 1) of frames, got {sorted(frames)}")
    F = frames.pop()
    S, E = model.num_betas, model.num_expression
    params = []
    for m in motion:
        unknown = set(m) - set(SMPLX_PARAM_SIZES) - {"betas", "expression"}
        if unknown:
            raise ValueError(f"render_scene: unknown motion parameters {sorted(unknown)}")
        out = {}
        for name, size in {**SMPLX_PARAM_SIZES, "betas": S, "expression": E}.items():
            a = np.zeros(size) if name not in m else np.asarray(m[name], dtype=np.float64)
            if a.ndim == 1:
                a = np.broadcast_to(a, (F, a.size))
            if a.shape[0] != F:
                raise ValueError(f"render_scene: motion {name!r} has {a.shape[0]} frames, expected {F}")
            if name in ("betas", "expression"):  # fewer coefficients than the model: zero-padded
                a = np.concatenate([a[:, :size], np.zeros((F, max(0, size - a.shape[1])))], axis=1)
            elif a.shape[1] != size:
                raise ValueError(f"render_scene: motion {name!r} must be (F, {size}), got {a.shape}")
            out[name] = np.ascontiguousarray(a, dtype=np.float32)
        params.append(out)
    res = _forward(model, params, keypoints_only=not (floor or with_vertices))
    keypoints = res.keypoints.double().numpy().reshape(P, F, -1, 3)
    joints = res.joints.double().numpy().reshape(P, F, -1, 3)
    vertices = None if res.vertices is None else res.vertices.double().numpy().reshape(P, F, -1, 3)
    if floor:
        lowest = vertices[..., 2].min(axis=2)  # (P, F)
        for p, param in enumerate(params):
            param["transl"][:, 2] -= lowest[p].astype(np.float32)
        keypoints[..., 2] -= lowest[..., None]
        joints[..., 2] -= lowest[..., None]
        vertices[..., 2] -= lowest[..., None]
    present = np.ones((P, F), bool) if present is None else np.asarray(present, bool).reshape(P, F)
    return People(keypoints=keypoints, keypoint_valid=res.keypoint_valid.numpy().astype(bool), joints=joints,
                  present=present, params=params, vertices=vertices if with_vertices else None)
