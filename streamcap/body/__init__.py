"""Body models: one skinning engine (`BodyModel`) over SMPL-X files or the embedded default.

Imports are lazy so that `streamcap.body.skeleton` (names, parents) stays cheap to import
without pulling in torch.
"""

from __future__ import annotations

import dataclasses
import importlib
import os

import numpy as np

_LAZY = {
    "BodyModel": "streamcap.body.model", "BodyOutput": "streamcap.body.model",
    "hand_pca_to_pose": "streamcap.body.model", "BodyModelData": "streamcap.body.model_data",
    "SMPLXFileError": "streamcap.body.smplx_file", "load_smplx_data": "streamcap.body.smplx_file",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'streamcap.body' has no attribute {name!r}")


def load_model_data(spec: str | os.PathLike = "default", num_betas: int | None = None,
                    num_expression: int | None = None, gender: str = "neutral"):
    """BodyModelData for spec "default" (the embedded open model) or a path (SMPL-X file or folder)."""
    if isinstance(spec, str) and spec == "default":
        try:
            from streamcap.body.default_model import load_default_model_data  # lazy: torch, scipy and model data only when a model is loaded
        except ImportError as e:
            raise RuntimeError("the embedded default body model is not available in this build "
                               "(streamcap.body.default_model missing); pass an SMPL-X file path instead") from e
        data = load_default_model_data()
        if num_betas is not None or num_expression is not None:
            data = _truncate(data, num_betas, num_expression)
        return openpose_torso_keypoints(data)
    from streamcap.body.smplx_file import load_smplx_data  # lazy: torch, scipy and model data only when a model is loaded

    return openpose_torso_keypoints(load_smplx_data(spec, gender=gender, num_betas=num_betas, num_expression=num_expression))


# BODY_25 indices: neck, right/left shoulder, mid hip, right/left hip
_NECK, _RSHOULDER, _LSHOULDER, _MIDHIP, _RHIP, _LHIP = 1, 2, 5, 8, 9, 12


def openpose_torso_keypoints(data):
    """BodyModelData with OpenPose's definitions of the neck and mid-hip keypoints: the midpoint
    of the two shoulder keypoints and of the two hip keypoints (how OpenPose's training data
    defines them, and Panoptic's ground truth too). The model's neck and pelvis joints sit 5 cm
    and 8 cm higher (docs/FITTING.md, "Keypoint definitions"), a bias a fit to OpenPose cannot
    remove."""
    kvw = np.array(data.keypoint_vertex_weights, dtype=np.float64)
    kjw = np.array(data.keypoint_joint_weights, dtype=np.float64)
    for target, (a, b) in ((_NECK, (_RSHOULDER, _LSHOULDER)), (_MIDHIP, (_RHIP, _LHIP))):
        kvw[target] = 0.5 * (kvw[a] + kvw[b])
        kjw[target] = 0.5 * (kjw[a] + kjw[b])
    return dataclasses.replace(data, keypoint_vertex_weights=kvw.astype(data.keypoint_vertex_weights.dtype),
                               keypoint_joint_weights=kjw.astype(data.keypoint_joint_weights.dtype))


def _truncate(data, num_betas: int | None, num_expression: int | None):
    nb = data.num_betas if num_betas is None else num_betas
    ne = data.num_expression if num_expression is None else num_expression
    if not (0 < nb <= data.num_betas and 0 <= ne <= data.num_expression):
        raise ValueError(f"body model {data.name!r} has {data.num_betas} betas / {data.num_expression} "
                         f"expression components; asked for {nb} / {ne}")
    return dataclasses.replace(data, shapedirs=data.shapedirs[:, :, :nb], exprdirs=data.exprdirs[:, :, :ne])


def load_model(spec: str | os.PathLike = "default", dtype=None, num_betas: int | None = None,
               num_expression: int | None = None, device=None, gender: str = "neutral"):
    """`BodyModel` (dtype default torch.float32) for "default" or an SMPL-X .npz/.pkl file or folder."""
    import torch

    from streamcap.body.model import BodyModel  # lazy: torch, scipy and model data only when a model is loaded

    return BodyModel(load_model_data(spec, num_betas, num_expression, gender),
                     dtype=torch.float32 if dtype is None else dtype, device=device)


__all__ = ["BodyModel", "BodyModelData", "BodyOutput", "SMPLXFileError", "hand_pca_to_pose",
           "load_model", "load_model_data", "load_smplx_data"]
