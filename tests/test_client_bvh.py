"""tools/retarget_bvh.py: the BVH it writes, read back by an independent parser and forward
kinematics, puts every joint where the stream said it was."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from engine_scene import people_at
from streamcap.body import BodyModel, load_model_data
from streamcap.body.skeleton import PARENTS
from streamcap.io.convert import rest_offsets_from_joints, skeleton_arrays, skeleton_to_proto

REPO = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("retarget_bvh", REPO / "tools" / "retarget_bvh.py")
bvh = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bvh)


def elementary(axis: str, deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return {"X": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), "Y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "Z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def parse_and_pose(text: str) -> tuple[list[str], np.ndarray]:
    """Minimal BVH reader + forward kinematics: (joint names incl. 'End Site of X', positions (T, N, 3)).
    A joint's position channels are its translation in its parent's frame, in place of its OFFSET
    (how Blender's and three.js's importers read them)."""
    tokens = text.split("MOTION")
    nodes, stack = [], []  # (name, parent index, offset, channels)
    for line in tokens[0].splitlines():
        w = line.split()
        if not w:
            continue
        if w[0] in ("ROOT", "JOINT") or w[:2] == ["End", "Site"]:
            name = w[1] if w[0] != "End" else f"End Site of {nodes[stack[-1]][0]}"
            nodes.append([name, stack[-1] if stack else -1, None, []])
            stack.append(len(nodes) - 1)
        elif w[0] == "OFFSET":
            nodes[stack[-1]][2] = np.array([float(v) for v in w[1:4]])
        elif w[0] == "CHANNELS":
            nodes[stack[-1]][3] = w[2:]
        elif w[0] == "}":
            stack.pop()
    motion = [list(map(float, l.split())) for l in tokens[1].splitlines()[3:] if l.strip()]
    out = np.zeros((len(motion), len(nodes), 3))
    for t, values in enumerate(motion):
        k = 0
        R = [None] * len(nodes)
        for n, (name, parent, offset, channels) in enumerate(nodes):
            Rp = R[parent] if parent >= 0 else np.eye(3)
            translation = offset.copy() if not any(ch.endswith("position") for ch in channels) else np.zeros(3)
            local = np.eye(3)
            for ch in channels:
                v = values[k]
                k += 1
                if ch.endswith("position"):
                    translation["XYZ".index(ch[0])] = v
                else:
                    local = local @ elementary(ch[0], v)
            R[n] = Rp @ local
            out[t, n] = (out[t, parent] if parent >= 0 else 0) + Rp @ translation
    return [n[0] for n in nodes], out


def test_keypoint_retargeting_reproduces_the_skeleton():
    samples = []
    for f in range(20):
        kp = np.zeros((135, 4))
        kp[:25, :3] = people_at(f)[1]
        kp[:25, 3] = 1
        samples.append(SimpleNamespace(keypoints3d=kp, frame_index=f, timestamp_ns=f * 33_333_333))
    w2b = bvh.world_to_bvh("z")
    names, pos = parse_and_pose(bvh.bvh_from_keypoints(samples, w2b, scale=100.0))
    kp_of = {j[0]: j[1] for j in bvh.KEYPOINT_SKELETON}
    joint_of_end = {"End Site of RightFoot": "RightToe", "End Site of LeftFoot": "LeftToe", "End Site of Neck": "Head",
                    "End Site of RightForeArm": "RightHand", "End Site of LeftForeArm": "LeftHand"}
    for n, name in enumerate(names):
        joint = joint_of_end.get(name, name)
        expected = np.stack([w2b @ s.keypoints3d[kp_of[joint], :3] for s in samples]) * 100
        np.testing.assert_allclose(pos[:, n], expected, atol=1e-2, err_msg=name)  # 0.1 mm
    assert "MOTION" in bvh.bvh_from_keypoints(samples, w2b) and len(pos) == 20


def _posed_joints(quats: np.ndarray, root: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """World joint positions of the 55-joint chain from local rotations, the root's position and the
    joints' offsets in their parents' frames (world frame = model frame here: w2b = identity)."""
    Rl = Rotation.from_quat(quats).as_matrix()
    W, P = [None] * 55, np.zeros((55, 3))
    for j in range(55):
        if PARENTS[j] < 0:
            W[j], P[j] = Rl[j], root
        else:
            W[j] = W[PARENTS[j]] @ Rl[j]
            P[j] = P[PARENTS[j]] + W[PARENTS[j]] @ offsets[j]
    return P


def test_fitted_retargeting_follows_the_stream_rotations(rng):
    rest = np.cumsum(rng.normal(0, 0.1, (55, 3)), axis=0)  # any rest pose will do
    offsets = rest.copy()
    offsets[1:] = rest[1:] - rest[PARENTS[1:]]
    skeleton = {"parents": PARENTS, "rest_offsets": offsets, "joint_names": [f"j{i}" for i in range(55)]}
    samples, expected = [], []
    for f in range(5):
        q = Rotation.from_rotvec(rng.normal(0, 0.4, (55, 3))).as_quat()
        root = rng.normal(0, 1, 3)
        samples.append(SimpleNamespace(local_rotations=q, root_translation=root, keypoints3d=np.zeros((135, 4)),
                                       frame_index=f, timestamp_ns=f * 10**7))
        expected.append(_posed_joints(q, root, offsets))
    names, pos = parse_and_pose(bvh.bvh_from_fitted(skeleton, samples, np.eye(3), scale=1.0))
    expected = np.stack(expected)
    for n, name in enumerate(names):
        if not name.startswith("End Site"):  # the file lists joints depth first
            np.testing.assert_allclose(pos[:, n], expected[:, int(name[1:])], atol=1e-4, err_msg=name)


def test_joints_whose_offset_moves_with_expression_get_position_channels_that_follow_it(rng):
    rest = np.cumsum(rng.normal(0, 0.1, (55, 3)), axis=0)
    offsets = rest.copy()
    offsets[1:] = rest[1:] - rest[PARENTS[1:]]
    skeleton = {"parents": PARENTS, "rest_offsets": offsets, "joint_names": [f"j{i}" for i in range(55)]}
    dirs = np.zeros((55, 3, 4))
    moved = (15, 22, 23)  # head, jaw, left eye
    dirs[list(moved)] = rng.normal(0, 0.01, (len(moved), 3, 4))
    samples, expected = [], []
    for f in range(6):
        q = Rotation.from_rotvec(rng.normal(0, 0.4, (55, 3))).as_quat()
        root, expression = rng.normal(0, 1, 3), rng.normal(0, 1.5, 4)
        samples.append(SimpleNamespace(local_rotations=q, root_translation=root, keypoints3d=np.zeros((135, 4)),
                                       frame_index=f, timestamp_ns=f * 10**7, params={"expression": expression}))
        frame_offsets = offsets + dirs @ expression
        expected.append(_posed_joints(q, root, frame_offsets))
    text = bvh.bvh_from_fitted(skeleton, samples, np.eye(3), scale=1.0, expression_dirs=dirs)
    names, pos = parse_and_pose(text)
    for n, name in enumerate(names):
        if not name.startswith("End Site"):
            np.testing.assert_allclose(pos[:, n], np.stack(expected)[:, int(name[1:])], atol=1e-4, err_msg=name)
    joints = [line.split()[1] for line in text.split("MOTION")[0].splitlines() if line.split()[0] in ("ROOT", "JOINT")]
    channels = [line for line in text.split("MOTION")[0].splitlines() if "CHANNELS" in line]
    with_positions = [j for j, c in zip(joints, channels) if "Xposition" in c]
    assert with_positions == ["j0", "j15", "j22", "j23"]  # the root and the moved joints only


def test_expression_offsets_are_the_body_models(rng):
    data = load_model_data("default")
    model = BodyModel(data, dtype=torch.float64)
    betas, expression = rng.normal(0, 0.8, (1, 10)), rng.normal(0, 1.0, (1, data.num_expression))
    with torch.no_grad():  # the zero pose: the posed joints are the rest joints
        neutral = model.forward(betas=torch.as_tensor(betas), keypoints_only=True).joints[0].numpy()
        moved = model.forward(betas=torch.as_tensor(betas), expression=torch.as_tensor(expression), keypoints_only=True).joints[0].numpy()
    skeleton = skeleton_arrays(skeleton_to_proto("default", neutral, betas=betas[0]))
    dirs = bvh.expression_offsets(data, skeleton)
    got = skeleton["rest_offsets"] + dirs @ expression[0]
    want = rest_offsets_from_joints(moved, PARENTS)
    np.testing.assert_allclose(got[1:], want[1:], atol=1e-5)
    shift = np.linalg.norm(want - rest_offsets_from_joints(neutral, PARENTS), axis=1)
    assert shift[[15, 22]].min() > 1e-3 and dirs[0].max() == 0  # head and jaw move mm, the root row is the stream's
    wrong = dict(skeleton, rest_joints=skeleton["rest_joints"] + 0.01)
    with pytest.raises(ValueError, match="not the one the skeleton was made with"):
        bvh.expression_offsets(data, wrong)


def test_world_up_mapping():
    np.testing.assert_allclose(bvh.world_to_bvh("z") @ [0, 0, 1], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(bvh.world_to_bvh("y"), np.eye(3))
    np.testing.assert_allclose(bvh.world_to_bvh(np.array([0, -1.0, 0])) @ [0, -1, 0], [0, 1, 0], atol=1e-12)


def test_fitted_bvh_of_a_recording_names_joints_like_the_keypoint_bvh_and_ends_where_the_body_ends():
    from streamcap.client import open_stream
    from streamcap.keypoints.wholebody135 import NAMES

    with open_stream(str(REPO / "recordings" / "demo.mcap")) as stream:
        samples = [b for b in stream if b.track_id == 0]
        skeleton = stream.skeleton(0)
    w2b = bvh.world_to_bvh("z")
    text = bvh.bvh_from_fitted(skeleton, samples, w2b, scale=100.0,
                               expression_dirs=bvh.expression_offsets(load_model_data("default"), skeleton))
    names, pos = parse_and_pose(text)
    keypoint_names = {j[0] for j in bvh.KEYPOINT_SKELETON}
    assert keypoint_names - {"Head", "RightHand", "LeftHand", "RightToe", "LeftToe"} < set(names)  # one scheme
    assert {"Hips", "Spine2", "LeftHandIndex3", "RightHandThumb1", "Jaw", "LeftEye"} < set(names)
    # End Sites: where the fitted body's toe tips, fingertips and chin are (skinned vertices, so not
    # rigidly on the leaf's frame: within 1.5 cm; the chin also moves with expression against the
    # jaw joint, which an End Site, fixed in its joint's frame, cannot follow: within 2 cm)
    kp = np.stack([s.keypoints3d[:, :3] for s in samples]) @ w2b.T * 100
    for leaf, keypoints, bound_cm in (("LeftToe", ("left_big_toe", "left_small_toe"), 1.5),
                                      ("RightHandIndex3", ("right_hand_index4",), 1.5), ("Jaw", ("face_08",), 2.0)):
        end = pos[:, names.index(f"End Site of {leaf}")]
        target = kp[:, [NAMES.index(k) for k in keypoints]].mean(axis=1)
        assert np.linalg.norm(end - target, axis=1).max() < bound_cm, leaf
    assert text.count("End Site") == 2 + 1 + 2 + 10  # toes, jaw, eyes, fingertips


def test_a_missed_frame_holds_the_pose_and_the_frame_rate_is_the_sources():
    kp = np.zeros((135, 4))
    kp[:25, :3] = people_at(0)[1]
    kp[:25, 3] = 1
    frames = [0, 1, 2, 5, 6]  # the track was not seen in frames 3 and 4
    samples = [SimpleNamespace(keypoints3d=kp, frame_index=f, timestamp_ns=1_000 + f * 40_000_000) for f in frames]
    text = bvh.bvh_from_keypoints(samples, bvh.world_to_bvh("z"))
    assert "Frames: 7\n" in text and "Frame Time: 0.04000000\n" in text
    held, period = bvh.contiguous(samples)
    assert [s.frame_index for s in held] == [0, 1, 2, 2, 2, 5, 6] and period == 0.04


def test_export_fbx_without_blender_says_how_to_get_it(tmp_path):
    from conftest import load_tool

    export = load_tool("export_fbx")
    with pytest.raises(SystemExit, match="no Blender Python at .*make blender"):
        export.main([str(REPO / "recordings" / "demo.mcap"), "--out", str(tmp_path), "--blender", str(tmp_path / "nope")])
    assert not list(tmp_path.iterdir())  # nothing written before the check


def test_a_body_model_that_is_not_the_sessions_is_a_clear_error(tmp_path):
    with pytest.raises(RuntimeError, match=r"track 0: body model '.*nope.npz'.*pass --body-model"):
        bvh.main([str(REPO / "recordings" / "demo.mcap"), "--out", str(tmp_path), "--body-model", str(tmp_path / "nope.npz")])
