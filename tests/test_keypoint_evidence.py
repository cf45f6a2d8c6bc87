"""Keypoint evidence from PersonFit to every output: BodyFrame (Zenoh/MCAP), the client, JSON Lines,
npz; frames without evidence keep working everywhere; INCONSISTENT reaches the wire and `inspect`."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import ring_rig
from streamcap.client import BodySample, open_recording
from streamcap.client.__main__ import main as client_main
from streamcap.engine.stages import TriangulatedPassThrough
from streamcap.results import FitStatus, FrameTiming, PersonFit, ProcessedFrame, now_ns
from streamcap.frames import Detection2D, MultiViewFrame
from streamcap.io import convert
from streamcap.io.jsonl import KeypointsFrame, frame_to_json, read_keypoints_jsonl, write_keypoints_jsonl
from streamcap.io.schema import pb
from streamcap.io.sinks import NPZ_EVIDENCE_UNKNOWN, Fanout, JsonlSink, McapSink, NpzSink, body_frame_message
from streamcap.keypoints import evidence as E
from streamcap.keypoints.wholebody135 import BODY, FACE, LEFT_HAND, RIGHT_HAND

N = 135


def fitted_person(track_id: int, seed: int, status: FitStatus = FitStatus.FITTED) -> PersonFit:
    """A fitted body as the lead's fitter will publish it: body measured (a few joints predicted),
    the left hand seen in >= 2 views, right hand and face placed by the model only, two keypoints
    with no position. The producer left a confidence on one MODEL keypoint (writers must zero it)."""
    rng = np.random.default_rng(seed)
    kp = np.column_stack([rng.normal(size=(N, 3)), rng.uniform(0.3, 1.0, N)])
    ev = np.full(N, E.MODEL, np.uint8)
    ev[BODY] = E.MEASURED
    ev[[4, 7]] = E.PREDICTED
    ev[LEFT_HAND] = E.MEASURED
    kp[ev == E.MODEL, 3] = 0.0
    kp[RIGHT_HAND.start, 3] = 0.8  # inconsistent producer: MODEL with a confidence
    ev[[FACE.start, FACE.start + 1]] = E.MISSING
    kp[[FACE.start, FACE.start + 1], :3] = np.nan
    kp[[FACE.start, FACE.start + 1], 3] = 0.0
    return PersonFit(track_id=track_id, keypoints3d=kp, status=status, keypoint_evidence=ev,
                     params={"body_pose": rng.normal(size=63)}, joints3d=rng.normal(size=(55, 3)),
                     quality={"views_used": 4, "iterations": 3, "converged": True, "reprojection_body_px": 1.5})


def old_person(track_id: int, seed: int) -> PersonFit:
    """A PersonFit from a producer that does not say (evidence None): conf 0 = missing."""
    rng = np.random.default_rng(seed)
    kp = np.column_stack([rng.normal(size=(N, 3)), rng.uniform(0.3, 1.0, N)])
    kp[25:, :3] = np.nan
    kp[25:, 3] = 0.0
    return PersonFit(track_id=track_id, keypoints3d=kp, status=FitStatus.TRIANGULATED)


CAMERAS = ["cam0", "cam1"]  # conftest.ring_rig(2)'s names


def result(index: int, people: list[PersonFit]) -> ProcessedFrame:
    det = Detection2D(np.ones((N, 3)))
    frame = MultiViewFrame(index=index, timestamp_ns=index * 33_333_333, views={c: [det] * len(people) for c in CAMERAS})
    r = ProcessedFrame(frame=frame, timing=FrameTiming(received_ns=now_ns(), stage_ms={"fit": 1.0}))
    r.people = people
    r.tracked = [SimpleNamespace(track_id=p.track_id, status="confirmed", detections={c: i for c in CAMERAS})
                 for i, p in enumerate(people)]
    return r


def expected_keypoints(p: PersonFit) -> np.ndarray:
    """What every output must say for `p`: MODEL and MISSING keypoints confidence 0, MISSING xyz NaN."""
    kp = np.array(p.keypoints3d, dtype=np.float64)
    kp[p.keypoint_evidence <= E.MODEL, 3] = 0.0
    kp[p.keypoint_evidence == E.MISSING, :3] = np.nan
    return kp


def wire(person: PersonFit, index: int = 3) -> pb.BodyFrame:
    msg = body_frame_message(person, result(index, [person]), "s", {"fit": 1})
    return pb.BodyFrame.FromString(msg.SerializeToString())


def test_person_fit_to_body_frame_and_back_keeps_evidence():
    p = fitted_person(2, seed=1)
    msg = wire(p)
    assert msg.keypoint_evidence == p.keypoint_evidence.tobytes() and len(msg.keypoint_evidence) == N
    kp_wire = np.asarray(msg.keypoints3d, np.float32).reshape(N, 4)
    exp = expected_keypoints(p)
    assert kp_wire[RIGHT_HAND.start, 3] == 0.0  # the stray MODEL confidence is not published
    np.testing.assert_array_equal(kp_wire[FACE.start], [0, 0, 0, 0])  # missing: zeros on the wire
    np.testing.assert_allclose(kp_wire[RIGHT_HAND, :3], p.keypoints3d[RIGHT_HAND, :3], rtol=1e-6)  # model xyz kept

    sample = BodySample.from_message(msg, "test")
    assert sample.keypoint_evidence.dtype == np.uint8
    np.testing.assert_array_equal(sample.keypoint_evidence, p.keypoint_evidence)

    back = convert.person_fit_from_body_frame(msg)
    np.testing.assert_array_equal(back.keypoint_evidence, p.keypoint_evidence)
    assert back.status is FitStatus.FITTED and back.track_id == 2
    np.testing.assert_allclose(back.keypoints3d, exp, rtol=1e-6, atol=1e-7)  # NaN at the same places
    np.testing.assert_allclose(back.params["body_pose"], p.params["body_pose"], rtol=1e-6)
    np.testing.assert_allclose(back.joints3d[0], p.joints3d[0], rtol=1e-6)
    assert back.quality["views_used"] == 4 and back.quality["converged"]
    assert p.keypoints3d[RIGHT_HAND.start, 3] == 0.8  # the producer's PersonFit is not modified


def test_inconsistent_status_reaches_the_wire_and_back():
    msg = wire(fitted_person(1, seed=2, status=FitStatus.INCONSISTENT))
    assert msg.quality.status == pb.FIT_STATUS_INCONSISTENT == 5
    assert convert.body_frame_arrays(msg)["status"] == "inconsistent"
    assert BodySample.from_message(msg).status == "inconsistent"
    assert convert.person_fit_from_body_frame(msg).status is FitStatus.INCONSISTENT


def test_frame_without_evidence_still_works_everywhere(tmp_path):
    p = old_person(5, seed=3)
    msg = wire(p)
    assert msg.keypoint_evidence == b""
    assert "keypoint_evidence" not in convert.body_frame_arrays(msg)
    assert BodySample.from_message(msg).keypoint_evidence is None
    back = convert.person_fit_from_body_frame(msg)
    assert back.keypoint_evidence is None and np.isnan(back.keypoints3d[25:, :3]).all()
    np.testing.assert_allclose(back.keypoints3d[:25], p.keypoints3d[:25], rtol=1e-6)

    fan = Fanout([NpzSink(tmp_path / "npz"), JsonlSink(tmp_path / "k.jsonl")], "s", CAMERAS)
    fan.write(result(0, [p]))
    fan.close()
    track = np.load(tmp_path / "npz" / "track_5.npz")
    assert "keypoint_evidence" not in track
    np.testing.assert_array_equal(track["keypoints3d"][0], p.keypoints3d.astype(np.float32))
    person = json.loads((tmp_path / "k.jsonl").read_text())["people"][0]
    assert "evidence" not in person and person["keypoints3d"][25] is None and person["keypoints3d"][0] is not None
    line = next(read_keypoints_jsonl(tmp_path / "k.jsonl"))
    assert line.evidence == {} and np.isnan(line.people[5][25:, :3]).all()


def test_jsonl_writes_model_keypoints_with_conf_0_and_reads_evidence_back(tmp_path):
    p = fitted_person(4, seed=4)
    other = old_person(9, seed=5)
    path = tmp_path / "k.jsonl"
    sink = JsonlSink(path)
    sink.write(result(7, [p, other]), None)
    sink.close()
    obj = json.loads(path.read_text())
    first, second = obj["people"]
    assert first["evidence"] == E.to_letters(p.keypoint_evidence) and len(first["evidence"]) == N
    assert first["evidence"][:25] == "mmmmpmmpmmmmmmmmmmmmmmmmm" and first["evidence"][FACE.start:FACE.start + 3] == "--i"
    rows = first["keypoints3d"]
    assert rows[FACE.start] is None and rows[FACE.start + 1] is None
    assert all(rows[j] is not None for j in range(N) if p.keypoint_evidence[j] != E.MISSING)
    model_row = rows[RIGHT_HAND.start + 3]  # a model keypoint: its xyz, confidence 0
    np.testing.assert_allclose(model_row[:3], p.keypoints3d[RIGHT_HAND.start + 3, :3], atol=1e-6)
    assert model_row[3] == 0 and rows[RIGHT_HAND.start][3] == 0
    assert "evidence" not in second  # a person without evidence, in the same line

    back = next(read_keypoints_jsonl(path))
    assert back.frame == 7 and sorted(back.evidence) == [4]
    np.testing.assert_array_equal(back.evidence[4], p.keypoint_evidence)
    np.testing.assert_allclose(back.people[4], expected_keypoints(p), atol=1e-6)

    # KeypointsFrame round trip (the studio's writer path)
    again = tmp_path / "again.jsonl"
    write_keypoints_jsonl(again, [back])
    assert again.read_text() == path.read_text()


def test_jsonl_reader_names_file_line_and_field_for_bad_evidence(tmp_path):
    rows = [[0.0, 0.0, 1.0, 0.9]] * N
    good = {"id": 1, "keypoints3d": rows, "evidence": "m" * N}
    path = tmp_path / "bad.jsonl"

    def check(person, pattern):
        path.write_text(json.dumps({"frame": 0, "timestamp_ns": 0, "people": [good]}) + "\n"
                        + json.dumps({"frame": 1, "timestamp_ns": 1, "people": [person]}) + "\n")
        with pytest.raises(ValueError, match=pattern):
            list(read_keypoints_jsonl(path))

    check({**good, "evidence": "m" * 134}, r"bad.jsonl:2: people\[0\].evidence must be a string of 135 letters .*got 134 letters")
    check({**good, "evidence": 3}, r"bad.jsonl:2: people\[0\].evidence must be a string of 135 letters .*got int")
    check({**good, "evidence": "m" * 10 + "x" + "m" * 124}, r"bad.jsonl:2: people\[0\].evidence\[10\]: expected one of '-ipms', got 'x'")
    check({**good, "evidence": "-" + "m" * 134}, r"bad.jsonl:2: people\[0\].evidence\[0\]: '-' contradicts keypoints3d\[0\]")
    check({**good, "keypoints3d": [None] + rows[1:]}, r"bad.jsonl:2: people\[0\].evidence\[0\]: 'm' contradicts keypoints3d\[0\] = null")


def test_npz_has_evidence_per_track_and_marks_frames_without_it(tmp_path):
    a, b = fitted_person(1, seed=6), fitted_person(1, seed=7)
    b.keypoint_evidence = b.keypoint_evidence.copy()
    b.keypoint_evidence[BODY] = E.PREDICTED
    plain = old_person(1, seed=8)
    sink = NpzSink(tmp_path)
    for i, p in enumerate([a, b, plain]):
        sink.write(result(i, [p]), None)
    sink.close()
    t = np.load(tmp_path / "track_1.npz")
    ev = t["keypoint_evidence"]
    assert ev.shape == (3, N) and ev.dtype == np.uint8
    np.testing.assert_array_equal(ev[0], a.keypoint_evidence)
    np.testing.assert_array_equal(ev[1], b.keypoint_evidence)
    assert (ev[2] == NPZ_EVIDENCE_UNKNOWN).all()
    np.testing.assert_allclose(t["keypoints3d"][0], expected_keypoints(a), rtol=1e-6)


def test_mcap_recording_carries_evidence_to_the_client(tmp_path, capsys):
    from streamcap.cli import inspect_recording

    rig = ring_rig(2)
    assert list(rig.names) == CAMERAS
    info = convert.session_info_to_proto("ev", 0, rig)
    path = tmp_path / "ev.mcap"
    people = [[fitted_person(1, seed=10), old_person(2, seed=11)],
              [fitted_person(1, seed=12, status=FitStatus.INCONSISTENT), old_person(2, seed=13)]]
    # a one-joint template (a real one needs streamcap.body, i.e. torch; the client only needs it valid)
    skeleton = pb.SkeletonDefinition(model_name="m", joint_names=["pelvis"], parents=[-1], rest_offsets=[0, 0, 0.9],
                                     keypoint_names=[str(i) for i in range(N)])
    fan = Fanout([McapSink(path, info, skeleton)], "ev", list(rig.names))
    for i, ps in enumerate(people):
        fan.write(result(i, ps))
    fan.close()

    with open_recording(path) as stream:
        bodies = list(stream)
    assert [(b.frame_index, b.track_id) for b in bodies] == [(0, 1), (0, 2), (1, 1), (1, 2)]
    for b in bodies:
        p = people[b.frame_index][b.track_id - 1]
        if p.keypoint_evidence is None:
            assert b.keypoint_evidence is None
        else:
            np.testing.assert_array_equal(b.keypoint_evidence, p.keypoint_evidence)
            np.testing.assert_allclose(b.keypoints3d, np.nan_to_num(expected_keypoints(p), nan=0.0), rtol=1e-6, atol=1e-7)
    assert [b.status for b in bodies] == ["fitted", "triangulated", "inconsistent", "triangulated"]
    with open_recording(path) as stream:
        arrays = list(stream.frame_arrays())
    assert all(a["keypoint_evidence"] is None for a in arrays)  # track 2 has none: not stackable

    assert client_main([str(path), "--no-keypoints"]) == 0
    skeleton_line, *lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert skeleton_line == {"skeleton": {"model_name": "m", "joints": 1, "keypoints": N}}
    assert lines[0] == {"frame": 0, "track": 1, "timestamp_ns": 0, "status": "fitted",
                        "evidence": E.to_letters(people[0][0].keypoint_evidence)}
    assert "evidence" not in lines[1] and lines[2]["status"] == "inconsistent"

    assert inspect_recording(path)["body_frames_by_status"] == {"fitted": 1, "triangulated": 2, "inconsistent": 1}


def test_frame_arrays_stack_evidence_when_every_person_has_it(tmp_path):
    rig = ring_rig(2)
    path = tmp_path / "all.mcap"
    fan = Fanout([McapSink(path, convert.session_info_to_proto("all", 0, rig), pb.SkeletonDefinition())], "all", list(rig.names))
    ps = [fitted_person(1, seed=20), fitted_person(3, seed=21)]
    fan.write(result(0, ps))
    fan.close()
    with open_recording(path) as stream:
        (a,) = list(stream.frame_arrays())
    assert a["keypoint_evidence"].shape == (2, N)
    np.testing.assert_array_equal(a["keypoint_evidence"], np.stack([p.keypoint_evidence for p in ps]))


def test_pass_through_carries_the_trackers_evidence():
    ev = np.full(N, E.MISSING, np.uint8)
    ev[:25] = E.MEASURED
    ev[3] = E.PREDICTED
    kp = np.zeros((N, 4))
    tracked = [SimpleNamespace(track_id=1, keypoints3d=kp, detections={"a": 0}, keypoint_evidence=ev),
               SimpleNamespace(track_id=2, keypoints3d=kp, detections={})]  # a tracker that does not say
    out = TriangulatedPassThrough().fit(tracked, MultiViewFrame(index=0, timestamp_ns=0, views={}))
    np.testing.assert_array_equal(out[0].keypoint_evidence, ev)
    assert out[1].keypoint_evidence is None


def test_bad_evidence_is_refused_naming_the_field():
    kw = {"track_id": 1, "frame_index": 0, "timestamp_ns": 0}
    with pytest.raises(ValueError, match=r"BodyFrame.keypoint_evidence: expected 135 evidence codes \(one per keypoint\), got 25"):
        convert.body_frame_to_proto(keypoint_evidence=np.zeros(25, np.uint8), **kw)
    codes = np.zeros(N, np.uint8)
    codes[17] = 7
    with pytest.raises(ValueError, match=r"BodyFrame.keypoint_evidence\[17\]: expected an evidence code 0..4"):
        convert.body_frame_to_proto(keypoint_evidence=codes, **kw)
    with pytest.raises(ValueError, match="expected integer evidence codes"):
        convert.body_frame_to_proto(keypoint_evidence=np.zeros(N), **kw)
    msg = pb.BodyFrame(track_id=4, frame_index=8, keypoint_evidence=bytes(130))
    with pytest.raises(ValueError, match=r"rec.mcap: BodyFrame track 4 frame 8: keypoint_evidence: expected 135 evidence codes"):
        BodySample.from_message(msg, "rec.mcap")
    with pytest.raises(ValueError, match=r"frame 2 person 6: keypoint_evidence: expected 135"):
        write_keypoints_jsonl("/dev/null", [KeypointsFrame(2, 0, {6: np.zeros((N, 4))}, {6: np.zeros(3, np.uint8)})])


def test_evidence_of_a_keypoint_without_position_is_missing_in_every_output():
    # a producer bug (MEASURED but NaN xyz) must not produce a row with NaN or a lying letter
    p = fitted_person(1, seed=30)
    p.keypoints3d[10, :3] = np.nan
    msg = wire(p)
    assert msg.keypoint_evidence[10] == E.MISSING
    person = json.loads(frame_to_json(0, 0, {1: p.keypoints3d}, {1: p.keypoint_evidence}))["people"][0]
    assert person["keypoints3d"][10] is None and person["evidence"][10] == "-"
