"""The MCAP recording format: round trip, seeking, self-describing schemas, crash recovery."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader, breakup_chunk

from streamcap.cameras import Camera, Rig
from streamcap.frames import Detection2D, MultiViewFrame
from streamcap.io import convert
from streamcap.io import recording as rec
from streamcap.io.schema import pb


def _rig(n=2) -> Rig:
    return Rig(tuple(Camera(f"cam_{i}", np.diag([900.0, 900.0, 1.0]) + np.array([[0, 0, 640], [0, 0, 360], [0, 0, 0]]),
                            np.zeros(5), np.eye(3), [i * 0.5, 0, 4.0], (1280, 720)) for i in range(n)))


def _info(rig: Rig) -> pb.SessionInfo:
    return convert.session_info_to_proto("sess-test", 1_000, rig, config={"fit": {"iterations": 3}}, source="test")


def _frame(rng, index: int, rig: Rig, people: int = 2) -> pb.MultiViewFrame:
    views = {c.name: [Detection2D(np.column_stack([rng.uniform(0, 1280, 135), rng.uniform(0, 720, 135), rng.uniform(0, 1, 135)]))
                      for _ in range(people)] for c in rig}
    return convert.frame_to_proto(MultiViewFrame(index=index, timestamp_ns=10_000 + index * 33_333_333, views=views))


def _body(rng, track: int, index: int, ts: int) -> pb.BodyFrame:
    return convert.body_frame_to_proto(track_id=track, frame_index=index, timestamp_ns=ts, session_id="sess-test",
                                       body_pose=rng.normal(size=63), betas=rng.normal(size=10),
                                       keypoints3d=rng.normal(size=(135, 4)), local_rotations=np.tile([0, 0, 0, 1.0], (55, 1)),
                                       quality={"status": "fitted", "views_used": 2}, latency_ns={"fit": 5_000_000})


def _scene(ts: int) -> SceneUpdate:
    scene = SceneUpdate()
    entity = scene.entities.add(id="track-1", frame_id="world")
    entity.timestamp.FromNanoseconds(ts)
    sphere = entity.spheres.add()
    sphere.pose.position.x, sphere.size.x = 1.5, 0.05
    return scene


def _write_session(path, rng, frames=12, chunk_size=16 * 1024):
    """A session on every topic; returns {topic: [(log_time, message), ...]} as written."""
    rig = _rig()
    info = _info(rig)
    written = {rec.TOPIC_SESSION: [(info.start_time_ns, info)], rec.TOPIC_RIG: [(info.start_time_ns, info.rig)]}

    def put(w, topic, msg, t):
        w.write(topic, msg, t)
        written.setdefault(topic, []).append((t, msg))

    with rec.RecordingWriter(path, info, chunk_size=chunk_size) as w:
        put(w, rec.TOPIC_SKELETON, convert.skeleton_to_proto("default", rng.normal(size=(55, 3))), info.start_time_ns)
        for i in range(frames):
            frame = _frame(rng, i, rig)
            t = frame.timestamp_ns
            put(w, rec.TOPIC_INPUT_FRAMES, frame, t)
            put(w, rec.TOPIC_ASSOCIATIONS, convert.associations_to_proto(i, t, rig.names, {1: {"cam_0": 0, "cam_1": 1}, 2: {"cam_0": 1}}, {"cam_1": [0]}), t)
            for track in (1, 2):
                put(w, rec.TOPIC_BODY, _body(rng, track, i, t), t)
            put(w, rec.TOPIC_SCENE, _scene(t), t)
            if i % 5 == 4:
                put(w, rec.TOPIC_STATS, convert.pipeline_stats_to_proto(timestamp_ns=t, frames_in=i + 1, frames_processed=i + 1), t)
        chunks = w.chunks_flushed
    return written, chunks


def test_round_trip_every_topic_in_log_time_order(tmp_path, rng):
    path = tmp_path / "session.mcap"
    written, chunks = _write_session(path, rng)
    with rec.RecordingReader(path) as r:
        assert not r.truncated
        got = list(r.messages())
        summary = r.summary()
        assert r.session_info() == written[rec.TOPIC_SESSION][0][1]
    times = [m.log_time_ns for m in got]
    assert times == sorted(times)
    for topic, items in written.items():
        mine = [m for m in got if m.topic == topic]
        assert [(m.log_time_ns, m.message) for m in mine] == items, topic
    assert isinstance(next(m for m in got if m.topic == rec.TOPIC_BODY).message, pb.BodyFrame)
    assert isinstance(next(m for m in got if m.topic == rec.TOPIC_SCENE).message, SceneUpdate)
    assert summary.message_counts == {t: len(v) for t, v in written.items()}
    assert summary.topics == {t: rec.TOPIC_TYPES[t] for t in written}
    assert summary.start_ns == 1_000 and summary.end_ns == max(t for v in written.values() for t, _ in v)
    assert summary.chunk_count > 3 and not summary.truncated


def test_chunks_are_zstd(tmp_path, rng):
    path = tmp_path / "z.mcap"
    _write_session(path, rng, frames=4)
    with open(path, "rb") as f:
        chunk_indexes = make_reader(f).get_summary().chunk_indexes
    assert chunk_indexes and {c.compression for c in chunk_indexes} == {"zstd"}
    assert sum(c.compressed_size for c in chunk_indexes) < sum(c.uncompressed_size for c in chunk_indexes)


def test_topic_filter_and_seek(tmp_path, rng):
    path = tmp_path / "seek.mcap"
    written, _ = _write_session(path, rng)
    bodies = written[rec.TOPIC_BODY]
    start = bodies[8][0]  # frame 4's timestamp (two tracks per frame)
    end = bodies[14][0]
    with rec.RecordingReader(path) as r:
        got = list(r.messages(rec.TOPIC_BODY, starting_at=start, ending_before=end))
        frames = [m.message.frame_index for m in r.messages([rec.TOPIC_INPUT_FRAMES], starting_at=start)]
    assert [(m.log_time_ns, m.message) for m in got] == [b for b in bodies if start <= b[0] < end]
    assert {m.topic for m in got} == {rec.TOPIC_BODY}
    assert frames == list(range(4, 12))


def test_schemas_decode_with_a_generic_decoder_without_streamcap(tmp_path, rng):
    # A separate interpreter that never imports streamcap: the file alone must describe itself.
    path = tmp_path / "generic.mcap"
    written, _ = _write_session(path, rng, frames=3)
    script = textwrap.dedent(f"""
        import json, sys
        from mcap.reader import make_reader
        from mcap_protobuf.decoder import DecoderFactory
        counts, fields = {{}}, {{}}
        with open({str(path)!r}, "rb") as f:
            for schema, channel, message, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                fields.setdefault(channel.topic, [schema.name, type(decoded).DESCRIPTOR.full_name])
                if channel.topic == "/streamcap/body":
                    fields["body"] = [decoded.track_id, decoded.frame_index, len(decoded.keypoints3d), decoded.quality.status]
        assert not any(m.startswith("streamcap") for m in sys.modules), "streamcap was imported"
        print(json.dumps({{"counts": counts, "fields": fields}}))
    """)
    out = json.loads(subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout)
    assert out["counts"] == {t: len(v) for t, v in written.items()}
    for topic in written:
        assert out["fields"][topic] == [rec.TOPIC_TYPES[topic]] * 2
    last = written[rec.TOPIC_BODY][-1][1]
    assert out["fields"]["body"] == [last.track_id, last.frame_index, 135 * 4, pb.FIT_STATUS_FITTED]


def _complete_chunks(path):
    """[(end offset, messages)] of each chunk of a complete file, read with mcap's own reader."""
    out = []
    with open(path, "rb") as f:
        for ci in make_reader(f).get_summary().chunk_indexes:
            f.seek(ci.chunk_start_offset)
            chunk = next(StreamReader(f, skip_magic=True, emit_chunks=True).records)
            out.append((ci.chunk_start_offset + ci.chunk_length, sum(isinstance(r, Message) for r in breakup_chunk(chunk))))
    return out


def test_truncated_file_recovers_exactly_the_complete_chunks(tmp_path, rng):
    full = tmp_path / "full.mcap"
    _write_session(full, rng, frames=10, chunk_size=8 * 1024)
    data = full.read_bytes()
    chunks = _complete_chunks(full)
    assert len(chunks) > 5
    cuts = sorted({*np.linspace(200, len(data) - 1, 40).astype(int), *(e for e, _ in chunks[:3]), *(e - 1 for e, _ in chunks[:3])})
    for cut in cuts:
        cut_path = tmp_path / "cut.mcap"
        cut_path.write_bytes(data[:cut])
        expected = sum(n for end, n in chunks if end <= cut)
        with rec.RecordingReader(cut_path) as r:
            assert r.truncated, cut
            got = list(r.messages())
            summary = r.summary()
        assert len(got) == expected == summary.message_count, cut
        assert [m.log_time_ns for m in got] == sorted(m.log_time_ns for m in got)
        assert summary.recovery_note


def test_flush_interval_zero_puts_every_message_on_disk(tmp_path, rng):
    path = tmp_path / "live.mcap"
    rig = _rig()
    w = rec.RecordingWriter(path, _info(rig), flush_interval_s=0.0)
    try:
        for i in range(5):
            w.write(rec.TOPIC_INPUT_FRAMES, _frame(rng, i, rig, people=1), i)
        assert w.messages_flushed == w.messages_written == 7
        with rec.RecordingReader(path) as r:  # read while the writer is still open
            assert r.truncated and len(list(r.messages(rec.TOPIC_INPUT_FRAMES))) == 5
    finally:
        w.close()


_CHILD = textwrap.dedent("""
    import signal, sys
    import numpy as np
    from streamcap.cameras import Camera, Rig
    from streamcap.frames import Detection2D, MultiViewFrame
    from streamcap.io import convert
    from streamcap.io import recording as rec

    path, mode = sys.argv[1], sys.argv[2]
    rng = np.random.default_rng(7)
    rig = Rig(tuple(Camera(f"c{i}", np.eye(3), np.zeros(5), np.eye(3), [0, 0, 1], (640, 480)) for i in range(2)))
    w = rec.RecordingWriter(path, convert.session_info_to_proto("kill", 0, rig), chunk_size=32 * 1024, flush_interval_s=3600)
    reported, i = w.messages_flushed, 0

    def write_one():
        global i, reported
        views = {c.name: [Detection2D(rng.uniform(0, 1, (135, 3)))] for c in rig}
        w.write(rec.TOPIC_INPUT_FRAMES, convert.frame_to_proto(MultiViewFrame(i, i * 1000, views)), i * 1000)
        i += 1
        if w.messages_flushed != reported:
            reported = w.messages_flushed
            print("FLUSHED", reported, flush=True)

    if mode == "hold":  # stop with data pending in an unfinished chunk, then wait to be killed
        while w.chunks_flushed < 4:
            write_one()
        for _ in range(3):
            write_one()
        print("PENDING", w.messages_written, w.messages_flushed, flush=True)
        signal.pause()  # until the test's SIGKILL
    else:  # keep writing until killed
        while True:
            write_one()
""")


def _run_child(tmp_path, mode):
    path = tmp_path / f"killed-{mode}.mcap"
    return path, subprocess.Popen([sys.executable, "-c", _CHILD, str(path), mode], stdout=subprocess.PIPE, text=True)


def _recovered_frame_indices(path):
    with rec.RecordingReader(path) as r:
        assert r.truncated
        assert r.session_info().session_id == "kill"
        return [m.message.frame_index for m in r.messages(rec.TOPIC_INPUT_FRAMES)], r.summary().message_count


def test_sigkill_with_a_pending_chunk_recovers_every_flushed_message(tmp_path):
    path, child = _run_child(tmp_path, "hold")
    try:
        for line in child.stdout:
            if line.startswith("PENDING"):
                written, flushed = map(int, line.split()[1:])
                break
        else:
            pytest.fail(f"writer process exited early with code {child.wait()}")
        child.send_signal(signal.SIGKILL)
        assert child.wait(timeout=10) == -signal.SIGKILL
    finally:
        child.kill()
        child.stdout.close()
    frames, total = _recovered_frame_indices(path)
    assert written > flushed  # the pending chunk really was lost ...
    assert total == flushed  # ... and everything flushed was recovered
    assert frames == list(range(flushed - 2))  # session + rig come first; frames are a gap-free prefix


def test_sigkill_while_writing_recovers_at_least_what_was_reported(tmp_path):
    path, child = _run_child(tmp_path, "run")
    reported = []
    try:
        for line in child.stdout:
            reported.append(int(line.split()[1]))
            if len(reported) == 4:
                break
        child.send_signal(signal.SIGKILL)
        assert child.wait(timeout=10) == -signal.SIGKILL
        reported += [int(line.split()[1]) for line in child.stdout]  # lines printed before it died
    finally:
        child.kill()
        child.stdout.close()
    frames, total = _recovered_frame_indices(path)
    assert len(reported) >= 4
    assert total >= reported[-1]  # a chunk flushed just before the kill may not have been reported
    assert frames == list(range(len(frames)))


def test_writer_refuses_the_wrong_type_on_a_streamcap_topic(tmp_path):
    with rec.RecordingWriter(tmp_path / "t.mcap", _info(_rig())) as w:
        with pytest.raises(TypeError, match="/streamcap/body carries streamcap.v1.BodyFrame, got streamcap.v1.CameraRig"):
            w.write(rec.TOPIC_BODY, pb.CameraRig(), 0)
        w.write("/custom/topic", pb.CameraRig(), 0)  # other topics take any protobuf message
        with pytest.raises(TypeError, match="already carries"):
            w.write("/custom/topic", pb.BodyFrame(), 1)
    with pytest.raises(ValueError, match="write after close"):
        w.write(rec.TOPIC_STATS, pb.PipelineStats(), 2)


def test_reader_names_the_file_it_cannot_read(tmp_path):
    bad = tmp_path / "notes.mcap"
    bad.write_text("hello, not an mcap file")
    with pytest.raises(rec.RecordingError, match="notes.mcap"):
        rec.RecordingReader(bad)
    with pytest.raises(FileNotFoundError, match="missing.mcap"):
        rec.RecordingReader(tmp_path / "missing.mcap")


@pytest.mark.parametrize("content", [b"", b"\x89MC"])
def test_reader_on_an_empty_or_cut_magic_file_names_it(tmp_path, content):
    path = tmp_path / "stub.mcap"
    path.write_bytes(content)
    with pytest.raises(rec.RecordingError, match="stub.mcap"):
        rec.RecordingReader(path)


def test_reader_on_a_file_cut_after_the_magic_is_empty_and_truncated(tmp_path):
    path = tmp_path / "magic.mcap"
    path.write_bytes(b"\x89MCAP0\r\n")
    with rec.RecordingReader(path) as r:
        assert r.truncated and r.summary().message_count == 0 and list(r.messages()) == []
    with rec.RecordingReader(path) as r, pytest.raises(rec.RecordingError, match="magic.mcap: no /streamcap/session"):
        r.session_info()
