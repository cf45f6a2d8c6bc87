"""Round trips between in-memory types / numpy arrays and the wire schema, through bytes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from streamcap.body.skeleton import JOINT_NAMES, PARENTS
from streamcap.cameras import Camera, Rig
from streamcap.frames import Detection2D, MultiViewFrame
from streamcap.io import convert
from streamcap.io.schema import SCHEMA_VERSION, pb
from streamcap.keypoints.wholebody135 import NAMES


def _wire(msg):
    """Serialize and parse back, so every test goes through the bytes a peer would receive."""
    return type(msg).FromString(msg.SerializeToString())


def _random_rig(rng, n=3) -> Rig:
    cams = []
    for i in range(n):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        R = q * np.sign(np.linalg.det(q))
        K = np.array([[1000 + 50 * i, 0.3, 640.5], [0, 1001.25, 360.125], [0, 0, 1]])
        cams.append(Camera(f"cam_{i:02d}", K, rng.normal(scale=0.05, size=5), R, rng.normal(size=3), (1280, 720)))
    return Rig(tuple(cams))


def _random_detection(rng, with_extras: bool) -> Detection2D:
    kp = np.column_stack([rng.uniform(0, 1920, 135), rng.uniform(0, 1080, 135), rng.uniform(0, 1, 135)])
    kp[rng.random(135) < 0.2] = 0.0  # missing keypoints
    if not with_extras:
        return Detection2D(kp)
    return Detection2D(kp, bbox=np.array([10.5, 20.25, 300.0, 700.75]), descriptor=rng.normal(size=64).astype(np.float32), source_index=3)


def test_rig_round_trip_is_exact(rng):
    rig = _random_rig(rng)
    msg = _wire(convert.rig_to_proto(rig))
    assert msg.schema_version == SCHEMA_VERSION
    back = convert.rig_from_proto(msg)
    assert back.names == rig.names
    for a, b in zip(rig, back):
        for field in ("K", "dist", "R", "t"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
        assert a.size == b.size


def test_rig_from_proto_names_camera_and_field():
    msg = pb.CameraRig(cameras=[pb.Camera(name="left", k=[1, 0, 0, 0, 1, 0, 0, 0, 1], r=[1, 0, 0, 0, 1, 0, 0, 0, 1], t=[0, 0], width=10, height=10)])
    with pytest.raises(ValueError, match=r"rec\.mcap.*'left'.*t: expected 3 values"):
        convert.rig_from_proto(msg, where="rec.mcap")
    with pytest.raises(ValueError, match="at least one camera"):
        convert.rig_from_proto(pb.CameraRig())


def test_multiview_frame_round_trip(rng):
    frame = MultiViewFrame(
        index=42,
        timestamp_ns=1_700_000_000_123_456_789,
        views={
            "cam_00": [_random_detection(rng, True), _random_detection(rng, False)],
            "cam_01": [],  # reported, saw nobody
            "cam_03": [_random_detection(rng, False)],
        },
        rejected=["cam_02: NaN in pose_keypoints_2d"],
    )
    back = convert.frame_from_proto(_wire(convert.frame_to_proto(frame)))
    assert (back.index, back.timestamp_ns, back.rejected) == (frame.index, frame.timestamp_ns, frame.rejected)
    assert list(back.views) == list(frame.views)
    for cam, dets in frame.views.items():
        assert len(back.views[cam]) == len(dets)
        for a, b in zip(dets, back.views[cam]):
            # float32 on the wire: relative error below 2^-24
            np.testing.assert_allclose(b.keypoints, a.keypoints, rtol=6e-8, atol=0)
            assert b.source_index == a.source_index
            if a.bbox is None:
                assert b.bbox is None and b.descriptor is None
            else:
                np.testing.assert_allclose(b.bbox, a.bbox, rtol=6e-8)
                np.testing.assert_array_equal(b.descriptor, a.descriptor)


def test_frame_from_proto_rejects_wrong_keypoint_count():
    msg = pb.MultiViewFrame(frame_index=7, views=[pb.View(camera="c1", detections=[pb.Detection2D(keypoints=[0.0] * 75)])])
    with pytest.raises(ValueError, match=r"MultiViewFrame 7 .*'c1'.*detections\[0\].*keypoints: expected 405 values \(135×3\), got 75"):
        convert.frame_from_proto(msg)


@pytest.mark.parametrize("bad, what", [(float("nan"), "finite values"), (float("inf"), "finite values"),
                                       (-1.0, "confidences >= 0")])
def test_frame_from_proto_rejects_nonfinite_keypoints_and_negative_confidence(bad, what):
    kp = np.zeros((135, 3))
    kp[3, 2 if bad == -1.0 else 0] = bad
    msg = pb.MultiViewFrame(frame_index=3, views=[pb.View(camera="c1", detections=[pb.Detection2D(keypoints=kp.ravel())])])
    with pytest.raises(ValueError, match=rf"MultiViewFrame 3 .*'c1'.*detections\[0\].*keypoints: expected {what}"):
        convert.frame_from_proto(msg)


@pytest.mark.parametrize("bad, what", [(float("nan"), "finite values"), (-0.5, "confidences >= 0")])
def test_detection_built_in_python_rejects_what_the_wire_rejects(bad, what):
    kp = np.zeros((135, 3))
    kp[7, 2 if bad == -0.5 else 1] = bad
    with pytest.raises(ValueError, match=rf"Detection2D.keypoints: expected {what}"):
        Detection2D(kp)


def test_skeleton_round_trip_recovers_rest_joints(rng):
    rest_joints = rng.normal(scale=0.3, size=(55, 3))
    valid = rng.random(135) > 0.1
    msg = _wire(convert.skeleton_to_proto("default", rest_joints, betas=rng.normal(size=10), num_expression=10,
                                          keypoint_valid=valid, track_id=0, revision=2))
    arrays = convert.skeleton_arrays(msg)
    assert arrays["joint_names"] == JOINT_NAMES and arrays["keypoint_names"] == NAMES
    np.testing.assert_array_equal(arrays["parents"], PARENTS)
    np.testing.assert_allclose(arrays["rest_joints"], rest_joints, atol=2e-6)  # float32 offsets, summed down the tree
    for j in (18, 47):  # left elbow, a right pinky joint: offset is from the parent
        np.testing.assert_allclose(arrays["rest_offsets"][j], rest_joints[j] - rest_joints[PARENTS[j]], atol=1e-6)
    np.testing.assert_array_equal(arrays["keypoint_valid"], valid)
    assert arrays["track_id"] == 0 and arrays["revision"] == 2  # track 0 is a track, not the template
    assert arrays["num_betas"] == 10 and arrays["num_expression"] == 10


def test_skeleton_template_has_no_track_id():
    msg = _wire(convert.skeleton_to_proto("default", np.zeros((55, 3))))
    assert not msg.HasField("track_id")
    assert convert.skeleton_arrays(msg)["track_id"] is None


def test_skeleton_arrays_rejects_children_before_parents():
    msg = convert.skeleton_to_proto("default", np.zeros((55, 3)))
    msg.parents[1] = 5
    with pytest.raises(ValueError, match="SkeletonDefinition.parents"):
        convert.skeleton_arrays(msg)


def _body_arrays(rng) -> dict[str, np.ndarray]:
    q = rng.normal(size=(55, 4))
    return {
        "global_orient": rng.normal(size=(1, 3)),
        "body_pose": rng.normal(size=(21, 3)),
        "left_hand_pose": rng.normal(size=45),
        "right_hand_pose": rng.normal(size=(15, 3)),
        "jaw_pose": rng.normal(size=3),
        "leye_pose": rng.normal(size=3),
        "reye_pose": rng.normal(size=3),
        "betas": rng.normal(size=10),
        "expression": rng.normal(size=10),
        "transl": rng.normal(size=3),
        "keypoints3d": rng.normal(size=(135, 4)),
        "local_rotations": q / np.linalg.norm(q, axis=1, keepdims=True),
        "root_translation": rng.normal(size=3),
    }


def test_body_frame_round_trip(rng):
    arrays = _body_arrays(rng)
    msg = _wire(convert.body_frame_to_proto(
        session_id="s1", track_id=3, frame_index=99, timestamp_ns=123_456_789_012, skeleton_revision=1,
        track_state="confirmed",
        quality={"reprojection_body_px": 2.5, "reprojection_hands_px": float("nan"), "reprojection_face_px": 4.0,
                 "views_used": 7, "iterations": 4, "converged": True, "status": "rolled_back"},
        latency_ns={"sync": 120_000, "fit": 6_500_000, "total": 8_000_000},
        **arrays,
    ))
    out = convert.body_frame_arrays(msg)
    assert (out["session_id"], out["track_id"], out["frame_index"], out["timestamp_ns"]) == ("s1", 3, 99, 123_456_789_012)
    assert out["status"] == "rolled_back" and out["skeleton_revision"] == 1
    assert msg.track_state == pb.TRACK_STATE_CONFIRMED
    assert list(out["latency_ns"].items()) == [("sync", 120_000), ("fit", 6_500_000), ("total", 8_000_000)]
    assert np.isnan(msg.quality.reprojection_hands_px) and msg.quality.views_used == 7 and msg.quality.converged
    for name, value in arrays.items():
        expected_shape = convert.BODY_FRAME_ARRAYS[name] or value.shape
        assert out[name].shape == expected_shape, name
        np.testing.assert_allclose(out[name].ravel(), value.ravel(), rtol=6e-8, atol=1e-7, err_msg=name)


def test_body_frame_absent_arrays_stay_absent():
    msg = _wire(convert.body_frame_to_proto(track_id=1, frame_index=0, timestamp_ns=0, keypoints3d=np.zeros((135, 4))))
    out = convert.body_frame_arrays(msg)
    assert "keypoints3d" in out and "body_pose" not in out and "betas" not in out
    assert out["status"] == "unspecified"


def test_body_frame_bad_input_names_the_field():
    with pytest.raises(ValueError, match=r"BodyFrame.body_pose: expected 63 values"):
        convert.body_frame_to_proto(track_id=1, frame_index=0, timestamp_ns=0, body_pose=np.zeros((22, 3)))
    with pytest.raises(ValueError, match="unknown array field"):
        convert.body_frame_to_proto(track_id=1, frame_index=0, timestamp_ns=0, pose=np.zeros(3))
    with pytest.raises(ValueError, match="FitQuality.status"):
        convert.body_frame_to_proto(track_id=1, frame_index=0, timestamp_ns=0, quality={"status": "great"})
    msg = pb.BodyFrame(track_id=4, frame_index=8, local_rotations=[0.0] * 54 * 4)
    with pytest.raises(ValueError, match=r"track 4 frame 8: local_rotations: expected 220 values \(55×4\)"):
        convert.body_frame_arrays(msg)


def test_associations_round_trip():
    people = {0: {"cam_00": 1, "cam_02": 0}, 7: {"cam_01": 0, "cam_02": 2}}
    unassigned = {"cam_00": [0, 2], "cam_02": [1]}
    msg = _wire(convert.associations_to_proto(5, 1000, ["cam_00", "cam_01", "cam_02"], people, unassigned))
    assert list(msg.people[0].detection_index) == [1, -1, 0]
    back_people, back_unassigned = convert.associations_from_proto(msg)
    assert back_people == people and back_unassigned == unassigned
    with pytest.raises(ValueError, match="unknown camera 'cam_09'"):
        convert.associations_to_proto(5, 1000, ["cam_00"], {1: {"cam_09": 0}})


def test_pipeline_stats_round_trip():
    samples = np.arange(1, 101) * 1000  # 1..100 µs: p50 50.5 µs, p99 99.01 µs (linear interpolation)
    msg = _wire(convert.pipeline_stats_to_proto(
        timestamp_ns=5, frames_in=120, frames_processed=100, dropped_by_reason={"late": 15, "queue_full": 5},
        rejected_by_reason={"nan_keypoints": 3}, queues={"fit": (2, 4)}, latency_samples_ns={"fit": samples, "idle": []},
        window_ns=10**9, tracked_people=2, frames_per_second=99.5,
    ))
    assert (msg.frames_in, msg.frames_processed, msg.frames_dropped, msg.tracked_people) == (120, 100, 20, 2)
    assert {r.reason: r.count for r in msg.dropped_by_reason} == {"late": 15, "queue_full": 5}
    assert {r.reason: r.count for r in msg.rejected_by_reason} == {"nan_keypoints": 3}
    assert (msg.queues[0].queue, msg.queues[0].depth, msg.queues[0].capacity) == ("fit", 2, 4)
    (fit,) = msg.latency  # a stage with no samples is left out
    assert (fit.stage, fit.p50_ns, fit.p99_ns, fit.max_ns, fit.samples) == ("fit", 50_500, 99_010, 100_000, 100)
    assert msg.frames_per_second == pytest.approx(99.5)


def test_session_info_round_trip(rng):
    rig = _random_rig(rng, 2)
    config = {"source": {"kind": "openpose", "layout": "body25b"}, "fit": {"iterations": 4}}
    msg = _wire(convert.session_info_to_proto("sess-1", 17, rig, body_model="SMPLX_NEUTRAL.npz", config=config,
                                              source="openpose:/data/x", world_up=(0, 0, 1)))
    import streamcap

    assert msg.schema_version == SCHEMA_VERSION and msg.streamcap_version == streamcap.__version__
    assert (msg.session_id, msg.start_time_ns, msg.body_model, msg.source) == ("sess-1", 17, "SMPLX_NEUTRAL.npz", "openpose:/data/x")
    assert json.loads(msg.config_json) == config and list(msg.world_up) == [0, 0, 1]
    assert msg.keypoint_layout == "wholebody135"
    np.testing.assert_array_equal(convert.rig_from_proto(msg.rig)[1].K, rig[1].K)


def test_joint_count_matches_the_skeleton():
    from streamcap.body.skeleton import NUM_JOINTS

    assert convert.NUM_JOINTS == NUM_JOINTS


def test_conversions_and_recordings_do_not_need_torch():
    # A retargeting client or a replay reads frames without the body-model stack.
    import subprocess
    import sys

    code = "import sys, streamcap.io.convert, streamcap.io.recording; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
