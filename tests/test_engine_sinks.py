"""Sinks: one encoding for all of them, associations, per-track skeletons, npz and JSON Lines."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from conftest import ring_rig

from streamcap.engine.metrics import SessionMetrics
from streamcap.frames import Detection2D, MultiViewFrame
from streamcap.io.foxglove_scene import BONES, skeleton_entity
from streamcap.keypoints import evidence as ev
from streamcap.io.jsonl import read_keypoints_jsonl
from streamcap.io.schema import pb
from streamcap.io import convert, recording as R
from streamcap.io.sinks import Fanout, JsonlSink, McapSink, NpzSink
from streamcap.results import FitStatus, FrameTiming, PersonFit, ProcessedFrame, now_ns


class Collect:
    def __init__(self):
        self.frames, self.stats, self.closed = [], [], False

    def write(self, result, encoded):
        self.frames.append(encoded)

    def write_stats(self, stats):
        self.stats.append(stats)

    def close(self):
        self.closed = True


def result(index: int, people: list[PersonFit], tracked=None) -> ProcessedFrame:
    det = Detection2D(np.ones((135, 3)))
    frame = MultiViewFrame(index=index, timestamp_ns=index * 1000, views={"a": [det, det], "b": [det]})
    r = ProcessedFrame(frame=frame, timing=FrameTiming(received_ns=now_ns(), stage_ms={"sync": 1.0, "track": 2.0, "fit": 3.0}))
    r.people = people
    r.tracked = tracked if tracked is not None else [SimpleNamespace(track_id=p.track_id, status="confirmed", detections=p.detections) for p in people]
    return r


def person(track_id: int, value: float, **kw) -> PersonFit:
    kp = np.full((135, 4), value)
    kp[100:, 3] = 0  # face missing
    return PersonFit(track_id=track_id, keypoints3d=kp, status=kw.pop("status", FitStatus.FITTED), **kw)


def test_one_encoding_feeds_every_sink_with_associations_and_latency():
    a, b = Collect(), Collect()
    fan = Fanout([a, b], "s", ["a", "b"])
    tracked = [SimpleNamespace(track_id=3, status="confirmed", detections={"a": 1, "b": 0}),
               SimpleNamespace(track_id=9, status="tentative", detections={"a": 0})]
    fan.write(result(5, [person(3, 0.5, detections={"a": 1, "b": 0})], tracked))
    e = a.frames[0]
    assert e is b.frames[0]  # the same messages, not a re-encoding per sink
    assert [t for t, _ in e.body_bytes] == [3]
    body = pb.BodyFrame.FromString(e.body_bytes[0][1])
    assert body.frame_index == 5 and body.timestamp_ns == 5000 and body.session_id == "s"
    assert body.quality.status == pb.FIT_STATUS_FITTED
    assert {l.stage: l.duration_ns for l in body.latency}["fit"] == 3_000_000
    people = {p.track_id: list(p.detection_index) for p in e.associations.people}
    assert people == {3: [1, 0], 9: [0, -1]}
    assert list(e.associations.unassigned) == []  # every detection is owned
    fan.write_stats(SessionMetrics(), {"track": (1, 4)})
    assert a.stats[0].queues[0].depth == 1 and a.stats[0] is b.stats[0]


class FailingStream(Collect):
    """A live stream whose network send fails on odd frames."""

    def write(self, result, encoded):
        if result.frame.index % 2:
            raise OSError(f"send of frame {result.frame.index} failed")
        super().write(result, encoded)


def test_a_failing_stream_costs_the_recording_no_frame(tmp_path):
    # the live streams go before the files (a client does not wait for the recording): a stream's
    # failure must still leave the recording, written after it, every frame in full
    rig = ring_rig(2)
    path = tmp_path / "rec.mcap"
    stream = FailingStream()
    fan = Fanout([stream, McapSink(path, convert.session_info_to_proto("s", 0, rig), pb.SkeletonDefinition())], "s", list(rig.names))
    tracked = [SimpleNamespace(track_id=3, status="confirmed", detections={"cam0": 1})]
    for i in range(4):
        if i % 2:
            with pytest.raises(OSError, match=f"frame {i} failed"):
                fan.write(result(i, [person(3, 0.5, detections={"cam0": 1})], tracked))
        else:
            fan.write(result(i, [person(3, 0.5, detections={"cam0": 1})], tracked))
    fan.close()
    assert [e.frame_index for e in stream.frames] == [0, 2]
    with R.RecordingReader(path) as reader:
        inputs = [m.message for m in reader.messages(R.TOPIC_INPUT_FRAMES)]
        assoc = [m.message for m in reader.messages(R.TOPIC_ASSOCIATIONS)]
        bodies = [m.message for m in reader.messages(R.TOPIC_BODY)]
        scenes = list(reader.messages(R.TOPIC_SCENE))
    assert [m.frame_index for m in inputs] == [0, 1, 2, 3]
    assert [len(v.detections) for v in inputs[1].views] == [2, 1]  # the input frame in full (views a, b of result())
    assert [{p.track_id: list(p.detection_index) for p in a.people} for a in assoc] == [{3: [1, -1]}] * 4
    assert [(b.frame_index, b.track_id) for b in bodies] == [(0, 3), (1, 3), (2, 3), (3, 3)]
    assert len(scenes) == 4


def test_per_track_skeleton_revisions():
    sink = Collect()
    template = pb.SkeletonDefinition(model_name="m", num_betas=10, num_expression=0)
    fan = Fanout([sink], "s", ["a", "b"], template=template)
    rest = np.arange(165, dtype=float).reshape(55, 3) / 100
    fan.write(result(0, [person(1, 0.1)]))
    fan.write(result(1, [person(1, 0.1, rest_joints=rest, params={"betas": np.ones(10)})]))
    fan.write(result(2, [person(1, 0.1)]))
    fan.write(result(3, [person(1, 0.1, rest_joints=rest * 1.1)]))
    revs = [pb.BodyFrame.FromString(f.body_bytes[0][1]).skeleton_revision for f in sink.frames]
    assert revs == [0, 1, 1, 2]
    sk = [s for f in sink.frames for s in f.skeletons]
    assert [(s.track_id, s.revision, s.model_name) for s in sk] == [(1, 1, "m"), (1, 2, "m")]
    assert list(sk[0].betas) == [1.0] * 10 and sk[0].num_betas == 10


def test_scene_draws_only_bones_between_present_keypoints():
    kp = np.ones((135, 4))
    kp[4, 3] = 0  # right wrist missing
    e = skeleton_entity(2, kp, 10**9 + 5)
    line = e.lines[0]
    pts = np.array([[p.x, p.y, p.z] for p in line.points])
    assert len(line.indices) == 2 * np.sum((BONES != 4).all(axis=1))
    assert len(pts) == len(np.unique(BONES[(BONES != 4).all(axis=1)]))
    assert e.id == "person/2" and e.timestamp.seconds == 1 and e.timestamp.nanos == 5
    # with evidence, a keypoint placed by the body model (confidence 0) is drawn; a missing one is not
    kp[4, 3] = 0.0
    evidence = np.full(135, ev.MEASURED, dtype=np.uint8)
    evidence[4] = ev.MODEL
    assert len(skeleton_entity(2, kp, 0, evidence=evidence).lines[0].indices) == 2 * len(BONES)
    evidence[4] = ev.MISSING
    assert len(skeleton_entity(2, kp, 0, evidence=evidence).lines[0].indices) == 2 * np.sum((BONES != 4).all(axis=1))


def test_npz_per_track_and_jsonl(tmp_path):
    npz, jsonl = NpzSink(tmp_path / "npz"), JsonlSink(tmp_path / "k.jsonl")
    fan = Fanout([npz, jsonl], "s", ["a", "b"])
    fan.write(result(0, [person(1, 0.1, params={"body_pose": np.full(63, 0.2)}), person(2, 0.3, status=FitStatus.TRIANGULATED)]))
    fan.write(result(1, [person(1, 0.4)]))
    fan.close()
    t1 = np.load(tmp_path / "npz" / "track_1.npz")
    assert list(t1["frame_index"]) == [0, 1] and t1["keypoints3d"].shape == (2, 135, 4)
    assert t1["body_pose"].shape == (2, 63) and np.all(t1["body_pose"][0] == np.float32(0.2)) and np.isnan(t1["body_pose"][1]).all()
    t2 = np.load(tmp_path / "npz" / "track_2.npz")
    assert list(t2["status"]) == ["triangulated"] and "body_pose" not in t2
    lines = list(read_keypoints_jsonl(tmp_path / "k.jsonl"))
    assert [(l.frame, sorted(l.people)) for l in lines] == [(0, [1, 2]), (1, [1])]
    np.testing.assert_allclose(lines[1].people[1][:100, :3], 0.4)
    assert np.all(lines[1].people[1][100:, 3] == 0)
