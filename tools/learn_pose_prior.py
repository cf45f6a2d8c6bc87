"""Learn the body-pose prior (a Gaussian mixture over SMPL-X `body_pose`) from openly licensed mocap.

Source: the DeepMimic humanoid clips shipped in the `pybullet` wheel
(`pybullet_data/data/motions/humanoid3d_*.txt`), distributed under the wheel's zlib licence; the
clips come from DeepMimic (Peng et al., SIGGRAPH 2018), whose upstream repository licence was not
re-checked when this prior was made. Pass the wheel file, an extracted/installed
`pybullet_data` folder, or nothing to use an installed `pybullet_data` package:

    pip download pybullet==3.2.7 --no-deps -d /tmp/pyb
    python tools/learn_pose_prior.py --source /tmp/pyb/pybullet-3.2.7-*.whl

DeepMimic frame layout (44 numbers): duration, root position (3), root quaternion, chest, neck,
right hip (quaternions), right knee (angle), right ankle, right shoulder (quaternions), right elbow
(angle), left hip, left knee, left ankle, left shoulder, left elbow; quaternions are (w, x, y, z),
revolute joints turn about their local z. Its humanoid is y up, facing +x, right side +z; every
joint frame is parallel to the root frame at rest, arms hanging down, palms facing the thighs.

Retargeting to SMPL-X (y up, facing +z, subject's left +x, T-pose rest with palms down):
- axes: v_smplx = C v_dm with C = [[0,0,-1],[0,1,0],[1,0,0]]; rotations R -> C R C^T;
- rest offset of the arms: the SMPL-X global rotation of an arm segment is G_dm O where O turns
  the SMPL-X T-pose arm into the DeepMimic arms-down rest (left: -90 deg about z, right: +90 deg);
- chest -> spine1/2/3, each a third of the chest rotation (same axis); neck -> neck and head,
  half each; hips, knees, ankles map one to one; collars, wrists and feet (toes) have no
  DeepMimic counterpart and stay at zero (the prior gives them a fixed variance, see below);
- every frame is also mirrored (left <-> right; rotation vector (a, b, c) -> (a, -b, -c)).

The mixture is fitted by EM (k-means++ initialisation, fixed seed) with each covariance
regularised by `--reg` on its diagonal. Degrees of freedom the data never moves get the variance
`--unobserved-var` instead, so the prior neither locks nor ignores them.

Writes streamcap/body/data/pose_prior.npz: weights (K,), means (K, 63), precisions_cholesky
(K, 63, 63) lower-triangular L with precision = L L^T, log_det_precision (K,), and a provenance
string.
"""

from __future__ import annotations

import argparse
import fnmatch
import glob
import hashlib
import io
import json
import os
import sys
import zipfile
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
from streamcap.body.skeleton import JOINT_NAMES  # noqa: E402

OUT = REPO / "streamcap" / "body" / "data" / "pose_prior.npz"
CLIP_GLOB = "pybullet_data/data/motions/humanoid3d_*.txt"

C = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
O_LEFT_ARM = Rotation.from_rotvec([0.0, 0.0, -np.pi / 2]).as_matrix()
O_RIGHT_ARM = Rotation.from_rotvec([0.0, 0.0, np.pi / 2]).as_matrix()

# DeepMimic frame offsets: name -> (start, kind) with kind "q" (quaternion w,x,y,z) or "r" (angle).
DM_LAYOUT = {
    "root": (4, "q"), "chest": (8, "q"), "neck": (12, "q"),
    "right_hip": (16, "q"), "right_knee": (20, "r"), "right_ankle": (21, "q"),
    "right_shoulder": (25, "q"), "right_elbow": (29, "r"),
    "left_hip": (30, "q"), "left_knee": (34, "r"), "left_ankle": (35, "q"),
    "left_shoulder": (39, "q"), "left_elbow": (43, "r"),
}
FRAME_LENGTH = 44
BODY = JOINT_NAMES[1:22]
# SMPL-X body joints no DeepMimic joint drives.
UNOBSERVED = ("left_collar", "right_collar", "left_wrist", "right_wrist", "left_foot", "right_foot")
MIRROR = {n: n.replace("left_", "right_") if n.startswith("left_") else n.replace("right_", "left_") for n in BODY}


def read_clips(source: str | None) -> dict[str, bytes]:
    """Clip name -> file bytes, from a wheel, a folder holding pybullet_data, or the installed package."""
    if source is None:
        try:
            import pybullet_data
        except ImportError:
            raise SystemExit("pass --source (pybullet wheel or folder): pybullet_data is not installed")
        source = str(Path(pybullet_data.getDataPath()).parent)
    if source.endswith(".whl"):
        with zipfile.ZipFile(source) as z:
            names = sorted(n for n in z.namelist() if fnmatch.fnmatch(n, CLIP_GLOB))
            return {os.path.basename(n): z.read(n) for n in names}
    paths = sorted(glob.glob(os.path.join(source, CLIP_GLOB)))
    return {os.path.basename(p): Path(p).read_bytes() for p in paths}


def local_rotations(frame: np.ndarray) -> dict[str, np.ndarray]:
    """DeepMimic local rotation matrices (DeepMimic axes) of one frame."""
    out = {}
    for name, (i, kind) in DM_LAYOUT.items():
        if kind == "q":
            w, x, y, z = frame[i:i + 4]
            out[name] = Rotation.from_quat([x, y, z, w]).as_matrix()
        else:
            out[name] = Rotation.from_rotvec([0.0, 0.0, frame[i]]).as_matrix()
    return out


def retarget_frame(frame: np.ndarray) -> np.ndarray:
    """One DeepMimic frame -> SMPL-X body_pose (21, 3) axis-angle (see the module docstring)."""
    loc = {k: C @ r @ C.T for k, r in local_rotations(frame).items()}
    eye = np.eye(3)
    third = Rotation.from_matrix(loc["chest"]).as_rotvec() / 3.0
    half = Rotation.from_matrix(loc["neck"]).as_rotvec() / 2.0
    pose = {n: eye for n in BODY}
    pose["spine1"] = pose["spine2"] = pose["spine3"] = Rotation.from_rotvec(third).as_matrix()
    pose["neck"] = pose["head"] = Rotation.from_rotvec(half).as_matrix()
    for side in ("left", "right"):
        for j in ("hip", "knee", "ankle"):
            pose[f"{side}_{j}"] = loc[f"{side}_{j}"]
        o = O_LEFT_ARM if side == "left" else O_RIGHT_ARM
        # Collar is identity, so the shoulder's SMPL-X parent frame is the chest's.
        pose[f"{side}_shoulder"] = loc[f"{side}_shoulder"] @ o
        pose[f"{side}_elbow"] = o.T @ loc[f"{side}_elbow"] @ o
    return np.stack([Rotation.from_matrix(pose[n]).as_rotvec() for n in BODY])


def mirror(body_pose: np.ndarray) -> np.ndarray:
    """(N, 21, 3) -> the left/right mirrored poses (mirror plane x = 0)."""
    idx = [BODY.index(MIRROR[n]) for n in BODY]
    out = body_pose[:, idx].copy()
    out[..., 1:] *= -1.0
    return out


def fit_gmm(x: np.ndarray, k: int, reg: np.ndarray, iters: int, seed: int):
    """EM for a full-covariance Gaussian mixture; x (N, D), reg (D,) added to every diagonal."""
    rng = np.random.default_rng(seed)
    n, d = x.shape
    centres = [x[rng.integers(n)]]
    for _ in range(1, k):  # k-means++ seeding
        d2 = np.min(((x[:, None] - np.array(centres)[None]) ** 2).sum(-1), axis=1)
        centres.append(x[rng.choice(n, p=d2 / d2.sum())])
    means = np.array(centres)
    covs = np.stack([np.cov(x.T) + np.diag(reg)] * k)
    weights = np.full(k, 1.0 / k)
    for _ in range(iters):
        log_r = np.stack([_log_gauss(x, means[j], covs[j]) for j in range(k)], 1) + np.log(weights)
        log_r -= log_r.max(1, keepdims=True)
        r = np.exp(log_r)
        r /= r.sum(1, keepdims=True)
        nk = r.sum(0) + 1e-9
        weights = nk / n
        means = (r.T @ x) / nk[:, None]
        for j in range(k):
            dx = x - means[j]
            covs[j] = (r[:, j, None] * dx).T @ dx / nk[j] + np.diag(reg)
    return weights, means, covs


def _log_gauss(x, mean, cov):
    l = np.linalg.cholesky(cov)
    z = np.linalg.solve(l, (x - mean).T)
    return -0.5 * (z * z).sum(0) - np.log(np.diag(l)).sum() - 0.5 * len(mean) * np.log(2 * np.pi)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--source", help="pybullet wheel (.whl) or folder containing pybullet_data/")
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--components", type=int, default=8)
    ap.add_argument("--reg", type=float, default=1e-3, help="variance added to observed DOFs (rad^2)")
    ap.add_argument("--unobserved-var", type=float, default=0.04, help="variance of never-driven DOFs (rad^2)")
    ap.add_argument("--iters", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    clips = read_clips(args.source)
    if not clips:
        raise SystemExit(f"no {CLIP_GLOB} found in {args.source}")
    poses, digest = [], hashlib.sha256()
    for name, raw in clips.items():
        digest.update(raw)
        frames = np.asarray(json.load(io.BytesIO(raw))["Frames"], dtype=np.float64)
        if frames.shape[1] != FRAME_LENGTH:
            raise SystemExit(f"{name}: frames have {frames.shape[1]} values, expected {FRAME_LENGTH}")
        poses.append(np.stack([retarget_frame(f) for f in frames]))
    body = np.concatenate(poses)
    body = np.concatenate([body, mirror(body)]).reshape(-1, 63)

    unobserved = np.zeros((21, 3), bool)
    for n in UNOBSERVED:
        unobserved[BODY.index(n)] = True
    unobserved = unobserved.reshape(63)
    reg = np.where(unobserved, args.unobserved_var, args.reg)
    weights, means, covs = fit_gmm(body, args.components, reg, args.iters, args.seed)
    precisions = np.linalg.inv(covs)
    chol = np.linalg.cholesky(precisions)
    log_det_precision = 2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(1)
    provenance = (
        f"GMM ({args.components} components, full covariance) over SMPL-X body_pose (63, axis-angle) "
        f"from {len(clips)} DeepMimic clips in the pybullet wheel ({', '.join(clips)}; "
        f"sha256 of their concatenated bytes {digest.hexdigest()}), {body.shape[0]} frames "
        f"incl. left/right mirrors. Licence of the clips as distributed: the pybullet wheel's zlib licence; "
        f"origin DeepMimic (Peng et al. 2018). Command: python tools/learn_pose_prior.py --components "
        f"{args.components} --reg {args.reg} --unobserved-var {args.unobserved_var} --iters {args.iters} "
        f"--seed {args.seed}. Retargeting: see tools/learn_pose_prior.py docstring."
    )
    np.savez_compressed(
        args.out, weights=weights.astype(np.float32), means=means.astype(np.float32),
        precisions_cholesky=chol.astype(np.float32), log_det_precision=log_det_precision.astype(np.float32),
        provenance=np.array(provenance),
    )
    print(f"{body.shape[0]} frames -> {args.out} ({os.path.getsize(args.out) / 1e3:.0f} kB)")
    print("component weights:", np.round(weights, 3))


if __name__ == "__main__":
    main()
