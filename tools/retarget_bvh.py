"""Example retargeting client: subscribe to a session's body streams and write one BVH per person.

    .venv/bin/python tools/retarget_bvh.py zenoh://demo@tcp/127.0.0.1:7447 --out out/bvh   # live
    .venv/bin/python tools/retarget_bvh.py out/demo.mcap --out out/bvh                      # a recording

Stops after --idle-timeout seconds without a body frame (live) or at the end of the recording,
then writes out/bvh/track_<id>.bvh. Two cases, chosen per track from what the engine sent:

- fitted body frames (local_rotations present): the 55-joint SMPL-X hierarchy with the track's
  rest offsets (its latest SkeletonDefinition), joint rotations straight from the stream;
- triangulated keypoints only (the engine ran without a fit): a BODY_25 skeleton whose bone
  lengths are the track's median lengths, joint rotations solved per frame from the keypoints
  (swing of each bone onto its observed direction; hips and chest get full orientations from
  their side and up vectors). A joint whose keypoints are missing keeps its last rotation.

Both use one joint naming scheme (BVH_NAMES: Hips, Spine, LeftUpLeg, LeftArm, LeftHandIndex1, ...,
the names Blender, Mixamo-style rigs and Unity's humanoid auto-mapping recognise). End Sites sit
where the body ends: toe tips, fingertips, chin, eye surfaces (from the track's keypoints, in the
leaf joint's frame, median over frames), the nose and wrists for the BODY_25 skeleton. One BVH
frame per source frame from the track's first to its last, at the source's frame rate (from the
capture timestamps); a frame the track missed holds its previous pose.

BVH frame: y up, metres x --scale (100: centimetres); the world's floor (up coordinate 0) is the
BVH's y = 0, so the character stands on it. The world's up axis is SessionInfo.world_up when set,
else --up (z for Shelf, Pose2Sim and the studio).

A fitted track's BVH joints are the engine's fitted joints for the frames posed with the track's
latest skeleton revision (BodyFrame.skeleton_revision): earlier frames, while the fitter was still
estimating the body's shape, had other bone lengths. Facial expression moves the head, jaw and eye
joints (and, by fractions of a millimetre, neck and collars) in the body model's rest pose, so
their offsets change per frame: those joints get position channels (Xposition Yposition
Zposition: the joint's offset in its parent's frame that frame, replacing its OFFSET, which is
the expression-neutral rest offset), computed from the frame's BodyFrame.expression and the body
model (--body-model, default the session's: SessionInfo.body_model).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation
from streamcap.console import run_tool

# BODY_25 skeleton for keypoint retargeting: (joint, keypoint index, parent joint, rest direction
# in the BVH frame: y up, subject facing +z, subject's left +x). Leaves become End Sites.
KEYPOINT_SKELETON = (
    ("Hips", 8, None, None),
    ("RightUpLeg", 9, "Hips", (-1, 0, 0)), ("RightLeg", 10, "RightUpLeg", (0, -1, 0)),
    ("RightFoot", 11, "RightLeg", (0, -1, 0)), ("RightToe", 22, "RightFoot", (0, 0, 1)),
    ("LeftUpLeg", 12, "Hips", (1, 0, 0)), ("LeftLeg", 13, "LeftUpLeg", (0, -1, 0)),
    ("LeftFoot", 14, "LeftLeg", (0, -1, 0)), ("LeftToe", 19, "LeftFoot", (0, 0, 1)),
    ("Neck", 1, "Hips", (0, 1, 0)), ("Head", 0, "Neck", (0, 1, 0)),
    ("RightArm", 2, "Neck", (-1, 0, 0)), ("RightForeArm", 3, "RightArm", (-1, 0, 0)), ("RightHand", 4, "RightForeArm", (-1, 0, 0)),
    ("LeftArm", 5, "Neck", (1, 0, 0)), ("LeftForeArm", 6, "LeftArm", (1, 0, 0)), ("LeftHand", 7, "LeftForeArm", (1, 0, 0)),
)
# The one BVH naming scheme: SMPL-X joint -> BVH joint. The BODY_25 skeleton above uses the same
# names (its Neck hangs off the Hips; the ankle joint is "Foot", the toe joint "Toe").
_SIDES = (("left_", "Left"), ("right_", "Right"))
BVH_NAMES = {
    "pelvis": "Hips", "spine1": "Spine", "spine2": "Spine1", "spine3": "Spine2", "neck": "Neck", "head": "Head",
    "jaw": "Jaw",
    **{f"{s}{a}": f"{S}{b}" for s, S in _SIDES for a, b in (
        ("hip", "UpLeg"), ("knee", "Leg"), ("ankle", "Foot"), ("foot", "Toe"), ("collar", "Shoulder"),
        ("shoulder", "Arm"), ("elbow", "ForeArm"), ("wrist", "Hand"), ("eye", "Eye"))},
    **{f"{s}{f}{k}": f"{S}Hand{f.title()}{k}" for s, S in _SIDES for f in ("thumb", "index", "middle", "ring", "pinky")
       for k in (1, 2, 3)},
}
# SMPL-X leaf joint -> the wholebody135 keypoints whose mean is its End Site
END_SITE_KEYPOINTS = {
    **{f"{s}foot": (f"{s}big_toe", f"{s}small_toe") for s, _ in _SIDES},
    "jaw": ("face_08",),  # the chin
    "left_eye": tuple(f"face_{i}" for i in range(42, 48)), "right_eye": tuple(f"face_{i}" for i in range(36, 42)),
    **{f"{s}{f}3": (f"{s}hand_{f}4",) for s, _ in _SIDES for f in ("thumb", "index", "middle", "ring", "pinky")},
}

# joints oriented from two vectors (side: from the right child to the left child; up: to the up child)
FRAME_JOINTS = {"Hips": ("RightUpLeg", "LeftUpLeg", "Neck"), "Neck": ("RightArm", "LeftArm", "Head")}


def world_to_bvh(up: str | np.ndarray) -> np.ndarray:
    """(3, 3) rotation taking world coordinates to the BVH frame (world up -> +y)."""
    u = np.asarray({"z": (0, 0, 1), "y": (0, 1, 0)}[up] if isinstance(up, str) else up, dtype=np.float64)
    u = u / np.linalg.norm(u)
    y = np.array([0.0, 1.0, 0.0])
    if np.allclose(u, y):
        return np.eye(3)
    if np.allclose(u, -y):
        return np.diag([1.0, -1.0, -1.0])
    axis = np.cross(u, y)
    angle = np.arccos(np.clip(u @ y, -1, 1))
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()


def swing(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) smallest rotation taking direction a onto direction b."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0, 0]) if abs(a[0]) < 0.9 else np.cross(a, [0, 1.0, 0])
        return Rotation.from_rotvec(perp / np.linalg.norm(perp) * np.pi).as_matrix()
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c)).as_matrix()


def frame_from(side: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(3, 3) orthonormal frame, columns (x = side, y = up made orthogonal, z = x × y)."""
    x = side / np.linalg.norm(side)
    y = up - (up @ x) * x
    y /= np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def _euler_zxy(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3) degrees for BVH channels "Zrotation Xrotation Yrotation" (R = Rz Rx Ry)."""
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_euler("ZXY", degrees=True).reshape(R.shape[:-2] + (3,))


def _write(names, parents, offsets, root_pos, rotations, frame_time: float, leaves: dict[int, np.ndarray],
           moving: dict[int, np.ndarray] | None = None) -> str:
    """BVH text. names/parents (J,), offsets (J, 3) (root: 0), root_pos (T, 3), rotations (T, J, 3, 3)
    local; leaves: joint index -> End Site offset; moving: non-root joint index -> (T, 3) its offset
    per frame (position channels)."""
    moving = moving or {}
    children: dict[int, list[int]] = {j: [] for j in range(len(names))}
    for j, p in enumerate(parents):
        if p >= 0:
            children[p].append(j)
    lines = ["HIERARCHY"]
    order: list[int] = []  # motion channels follow the hierarchy's depth-first order

    def emit(j: int, depth: int) -> None:
        order.append(j)
        pad = "  " * depth
        kind = "ROOT" if parents[j] < 0 else "JOINT"
        lines.append(f"{pad}{kind} {names[j]}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}  OFFSET {offsets[j][0]:.6f} {offsets[j][1]:.6f} {offsets[j][2]:.6f}")
        ch = "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation" if parents[j] < 0 or j in moving \
            else "CHANNELS 3 Zrotation Xrotation Yrotation"
        lines.append(f"{pad}  {ch}")
        for c in children[j]:
            emit(c, depth + 1)
        if j in leaves:
            e = leaves[j]
            lines.extend([f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET {e[0]:.6f} {e[1]:.6f} {e[2]:.6f}", f"{pad}  }}"])
        lines.append(f"{pad}}}")

    emit(0, 0)
    angles = _euler_zxy(rotations)  # (T, J, 3)
    columns = [root_pos, angles[:, 0]]
    for j in order[1:]:
        columns += [moving[j], angles[:, j]] if j in moving else [angles[:, j]]
    lines += ["MOTION", f"Frames: {len(root_pos)}", f"Frame Time: {frame_time:.8f}"]
    for row in np.concatenate(columns, axis=1):
        lines.append(" ".join(f"{v:.5f}" for v in row))
    return "\n".join(lines) + "\n"


def contiguous(samples: list) -> tuple[list, float]:
    """A track's samples (frame_index, timestamp_ns) -> (one sample per source frame from its first
    to its last frame, a missed frame holding the previous sample; the source's frame period in s,
    the median over the track of timestamp step / frame-index step; 1/30 s with a single frame)."""
    samples = sorted(samples, key=lambda s: s.frame_index)
    idx = np.array([s.frame_index for s in samples])
    ts = np.array([s.timestamp_ns for s in samples], dtype=np.float64)
    steps = np.diff(idx)
    period = float(np.median(np.diff(ts)[steps > 0] / steps[steps > 0]) / 1e9) if np.any(steps > 0) else 1 / 30
    held = [samples[np.searchsorted(idx, f, side="right") - 1] for f in range(idx[0], idx[-1] + 1)]
    return held, period


def _forward(parents: np.ndarray, offsets: np.ndarray, root: np.ndarray, local: np.ndarray):
    """offsets (T, J, 3), root (T, 3), local (T, J, 3, 3) -> world rotations (T, J, 3, 3), positions (T, J, 3)."""
    W, P = np.empty_like(local), np.empty(local.shape[:2] + (3,))
    for j, p in enumerate(parents):
        if p < 0:
            W[:, j], P[:, j] = local[:, j], root + offsets[:, j]
        else:
            W[:, j] = W[:, p] @ local[:, j]
            P[:, j] = P[:, p] + np.einsum("tik,tk->ti", W[:, p], offsets[:, j])
    return W, P


# a joint whose offset moves by more than this over the take (metres) gets position channels
MOVING_OFFSET_M = 1e-5


def expression_offsets(data, skeleton: dict) -> np.ndarray:
    """(J, 3, E) how each joint's rest offset (model frame, metres; the root's row zero: the root
    position is the stream's) moves per unit of each expression coefficient, for BodyModelData
    `data`: the joint regressor applied to its expression blend shapes. Raises ValueError when
    `data`'s rest joints for the skeleton's betas are not the skeleton's (another body model)."""
    betas = np.asarray(skeleton["betas"], dtype=np.float64)
    j_reg = np.asarray(data.J_regressor, dtype=np.float64)
    rest = j_reg @ (data.v_template + np.asarray(data.shapedirs)[:, :, :betas.size] @ betas)
    gap = np.abs(rest - skeleton["rest_joints"]).max()
    if gap > 1e-4:
        raise ValueError(f"body model {data.name!r} is not the one the skeleton was made with "
                         f"(rest joints {gap * 1000:.1f} mm apart)")
    joints = np.einsum("jv,vkl->jkl", j_reg, np.asarray(data.exprdirs, dtype=np.float64))
    parents = np.asarray(skeleton["parents"])
    out = joints - joints[np.maximum(parents, 0)]
    out[parents < 0] = 0
    return out


def end_sites(names, parents, W: np.ndarray, P: np.ndarray, targets: dict[int, np.ndarray], offsets: np.ndarray):
    """Leaf joint -> End Site offset in its own frame: the median over frames of where `targets[leaf]`
    (T, 3) lies (NaN rows: not seen); a leaf with no target continues its parent bone by half."""
    out = {}
    for j in range(len(names)):
        if j in set(parents.tolist()):
            continue
        t = targets.get(j)
        ok = np.isfinite(t).all(axis=1) if t is not None else np.zeros(len(W), bool)
        out[j] = (np.median(np.einsum("tji,tj->ti", W[ok, j], t[ok] - P[ok, j]), axis=0) if ok.any()
                  else 0.5 * offsets[j])
    return out


def bvh_from_fitted(skeleton: dict, samples: list, w2b: np.ndarray, scale: float = 100.0,
                    expression_dirs: np.ndarray | None = None) -> str:
    """SMPL-X hierarchy from skeleton arrays (streamcap.io.convert.skeleton_arrays) and BodySamples
    with frame_index, timestamp_ns, local_rotations (55, 4) xyzw, root_translation (3,),
    keypoints3d (135, 4) (NaN or conf-0-without-position rows: missing; for the End Sites) and
    params["expression"] (E,). expression_dirs (J, 3, E') (expression_offsets): the offsets' change
    per expression coefficient; None: the offsets do not depend on expression."""
    from streamcap.keypoints.wholebody135 import NAMES

    frames, period = contiguous(samples)
    parents = np.asarray(skeleton["parents"])
    offsets = np.asarray(skeleton["rest_offsets"], dtype=np.float64) * scale
    offsets[0] = 0
    T = len(frames)
    per_frame = np.repeat(offsets[None], T, axis=0)  # (T, J, 3)
    if expression_dirs is not None:
        expression = np.zeros((T, expression_dirs.shape[2]))
        for t, s in enumerate(frames):
            e = np.asarray(s.params.get("expression", ()), dtype=np.float64)[:expression.shape[1]]
            expression[t, :e.size] = e
        per_frame += np.einsum("jkl,tl->tjk", expression_dirs, expression) * scale
    moving = {j: per_frame[:, j] for j in range(1, len(parents))
              if np.abs(per_frame[:, j] - offsets[j]).max() > MOVING_OFFSET_M * scale}
    R = Rotation.from_quat(np.stack([s.local_rotations for s in frames]).reshape(-1, 4)).as_matrix().reshape(T, -1, 3, 3)
    R[:, 0] = w2b @ R[:, 0]  # joint 0's local rotation is global_orient: model frame -> world
    root = np.stack([w2b @ s.root_translation for s in frames]) * scale
    W, P = _forward(parents, per_frame, root, R)
    smplx_names = list(skeleton["joint_names"])
    kp = np.stack([np.asarray(s.keypoints3d, dtype=np.float64) for s in frames])  # (T, 135, 4)
    evidence = [getattr(s, "keypoint_evidence", None) for s in frames]
    for t, ev in enumerate(evidence):  # without evidence, conf 0 means missing (docs/SCHEMA.md)
        kp[t, (ev == 0) if ev is not None else ~(kp[t, :, 3] > 0), :3] = np.nan
    targets = {smplx_names.index(j): np.mean(np.stack([kp[:, NAMES.index(k), :3] for k in ks]), axis=0) @ w2b.T * scale
               for j, ks in END_SITE_KEYPOINTS.items() if j in smplx_names}
    leaves = end_sites(smplx_names, parents, W, P, targets, offsets)
    return _write([BVH_NAMES.get(n, n) for n in smplx_names], parents, offsets, root, R, period, leaves, moving)


def bvh_from_keypoints(samples: list, w2b: np.ndarray, scale: float = 100.0) -> str:
    """BODY_25 hierarchy with rotations solved from each frame's (135, 4) keypoints (samples with
    frame_index, timestamp_ns, keypoints3d)."""
    samples, period = contiguous(samples)
    names = [j[0] for j in KEYPOINT_SKELETON]
    index = {n: i for i, n in enumerate(names)}
    kp_of = np.array([j[1] for j in KEYPOINT_SKELETON])
    parents = np.array([-1 if j[2] is None else index[j[2]] for j in KEYPOINT_SKELETON])
    rest_dir = np.array([(0, 0, 0) if j[3] is None else j[3] for j in KEYPOINT_SKELETON], dtype=np.float64)
    pts = np.stack([w2b @ s.keypoints3d[:, :3].T for s in samples]).transpose(0, 2, 1)[:, kp_of] * scale  # (T, J, 3)
    ok = np.stack([s.keypoints3d[kp_of, 3] > 0 for s in samples]) & np.isfinite(pts).all(-1)
    J = len(names)
    lengths = np.zeros(J)
    for j in range(1, J):
        both = ok[:, j] & ok[:, parents[j]]
        d = np.linalg.norm(pts[:, j] - pts[:, parents[j]], axis=-1)[both]
        lengths[j] = np.median(d) if d.size else 10.0
    offsets = rest_dir * lengths[:, None]
    kids = {j: [c for c in range(J) if parents[c] == j] for j in range(J)}
    T = len(samples)
    # hips and chest: their local frame is the observed (side, up) frame; their children's rest
    # offsets are the track's median offsets in that frame (hips sit below the pelvis centre, ...)
    observed_frames = {}
    for name, (rn, ln, un) in FRAME_JOINTS.items():
        j, r, l, u = index[name], index[rn], index[ln], index[un]
        valid = ok[:, [j, r, l, u]].all(axis=1)
        F = np.tile(np.eye(3), (T, 1, 1))
        for t in np.flatnonzero(valid):
            F[t] = frame_from(pts[t, l] - pts[t, r], pts[t, u] - pts[t, j])
        observed_frames[j] = (F, valid)
        for c in kids[j]:
            use = valid & ok[:, c]
            if use.any():
                offsets[c] = np.median(np.einsum("tji,tj->ti", F[use], pts[use, c] - pts[use, j]), axis=0)
    # a joint's rotation turns its child bone; leaves (no child) become End Sites of their parent
    leaves_set = [j for j in range(J) if not kids[j]]
    world = np.tile(np.eye(3), (T, J, 1, 1))
    local = np.tile(np.eye(3), (T, J, 1, 1))
    root = np.zeros((T, 3))
    for t in range(T):
        root[t] = pts[t, 0] if ok[t, 0] else (root[t - 1] if t else 0)
        for j in range(J):
            p = parents[j]
            Wp = world[t, p] if p >= 0 else np.eye(3)
            prev = local[t - 1, j] if t else np.eye(3)
            if j in observed_frames:
                F, valid = observed_frames[j]
                local[t, j] = Wp.T @ F[t] if valid[t] else prev
                world[t, j] = Wp @ local[t, j]
            elif kids[j]:
                c = kids[j][0]
                if ok[t, j] and ok[t, c]:
                    world[t, j] = swing(Wp @ rest_dir[c], pts[t, c] - pts[t, j]) @ Wp
                    local[t, j] = Wp.T @ world[t, j]
                else:
                    local[t, j] = prev
                    world[t, j] = Wp @ prev
            else:
                world[t, j] = Wp
    keep = [j for j in range(J) if j not in leaves_set]
    remap = {j: k for k, j in enumerate(keep)}
    leaves = {remap[parents[j]]: offsets[j] for j in leaves_set}
    return _write([names[j] for j in keep], np.array([remap.get(parents[j], -1) for j in keep]), offsets[keep], root,
                  local[:, keep], period, leaves)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("uri", help="zenoh://<session>@<endpoint> or a recording path")
    p.add_argument("--out", default="out/bvh", help="output folder")
    p.add_argument("--since", type=int, default=None, help="live: also fetch frames >= N from the engine's history")
    p.add_argument("--idle-timeout", type=float, default=5.0, help="live: stop after this many seconds without a frame")
    p.add_argument("--wait", type=float, default=30.0, help="live: seconds to wait for the engine")
    p.add_argument("--up", choices=("z", "y"), default="z", help="world up axis when the session does not say")
    p.add_argument("--scale", type=float, default=100.0, help="BVH units per metre (100: centimetres)")
    p.add_argument("--min-frames", type=int, default=10, help="skip tracks with fewer frames")
    p.add_argument("--body-model", help="the session's body model (\"default\" or its SMPL-X file), for the "
                                        "expression-dependent head, jaw and eye offsets (default: SessionInfo.body_model)")
    args = p.parse_args(argv)

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from streamcap.body import load_model_data
    from streamcap.client import open_stream

    live = args.uri.startswith("zenoh:")
    kwargs = {"since": args.since, "idle_timeout_s": args.idle_timeout, "wait_s": args.wait} if live else {}
    tracks: dict[int, list] = {}
    received, shown_at = 0, 0.0
    with open_stream(args.uri, **kwargs) as stream:
        info = stream.session_info
        up = np.asarray(info.world_up) if len(info.world_up) == 3 else args.up
        for body in stream:
            tracks.setdefault(body.track_id, []).append(body)
            received += 1
            if live and time.monotonic() - shown_at >= 0.5:  # a status line while the session runs
                shown_at = time.monotonic()
                print(f"\rreceived {received} body frames from {len(tracks)} people", end="", file=sys.stderr, flush=True)
        skeletons = {t: stream.skeleton(t) for t in tracks}
    if live and shown_at:
        print(f"\rreceived {received} body frames from {len(tracks)} people", file=sys.stderr)  # the final count, then a new line
    if not tracks:
        raise RuntimeError(f"no body frames from {args.uri}")
    w2b = world_to_bvh(up)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    model = None
    for track_id, samples in sorted(tracks.items()):
        if len(samples) < args.min_frames:
            print(f"track {track_id}: {len(samples)} frames, skipped (< --min-frames)")
            continue
        fitted = all(s.local_rotations is not None and s.root_translation is not None for s in samples)
        if fitted:
            spec = args.body_model or info.body_model or "default"
            try:
                model = model or load_model_data(spec)
                dirs = expression_offsets(model, skeletons[track_id])
            except Exception as e:  # a missing file, another model: say which and how to name the right one
                raise RuntimeError(f"track {track_id}: body model {spec!r}: {e}; pass --body-model with the session's "
                                   f"model (its expression moves the head, jaw and eye joints)") from e
            text = bvh_from_fitted(skeletons[track_id], samples, w2b, args.scale, dirs)
        else:
            text = bvh_from_keypoints(samples, w2b, args.scale)
        path = out / f"track_{track_id}.bvh"
        path.write_text(text)
        print(f"track {track_id}: {len(samples)} frames -> {path} ({'SMPL-X rotations' if fitted else 'solved from keypoints'})")
    return 0


if __name__ == "__main__":
    sys.exit(run_tool("tools/retarget_bvh.py", main))
