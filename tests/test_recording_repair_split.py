"""A killed recording repaired into a file the plain `mcap` reader opens with its defaults;
recording rotation by size and by capture time (real MCAP files, the real engine)."""

from __future__ import annotations

import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from engine_scene import cached_recording, write_openpose_dataset
from streamcap.cli import main
from streamcap.session import run_session
from streamcap.io.recording import (
    TOPIC_INPUT_FRAMES, TOPIC_SESSION, TOPIC_SKELETON, RecordingReader, RecordingWriter, parse_split, repair_recording,
)


def killed_copy(tmp_path):
    """What a recording looks like on disk after kill -9: the complete chunks so far, no summary,
    and a record torn by the kill."""
    with RecordingReader(cached_recording()) as r:
        info = r.session_info()
        frames = [m for m in r.messages(TOPIC_INPUT_FRAMES)]
    live = tmp_path / "live.mcap"
    writer = RecordingWriter(live, info, chunk_size=4096)
    for m in frames:
        writer.write(TOPIC_INPUT_FRAMES, m.message, m.log_time_ns)
    writer.flush()
    killed = tmp_path / "killed.mcap"
    killed.write_bytes(live.read_bytes() + b"\x06" + (10**6).to_bytes(8, "little") + b"\x00" * 300)
    writer.close()
    return killed, len(frames)


def plain_read(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        return reader.get_summary(), [(c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages()]


def test_a_killed_recording_is_repaired_into_a_complete_indexed_file(tmp_path):
    killed, n = killed_copy(tmp_path)
    with pytest.raises(McapError):
        plain_read(killed)  # what the generic reader does with the killed file
    out = tmp_path / "fixed.mcap"
    summary = repair_recording(killed, out)
    assert not summary.truncated and summary.message_counts[TOPIC_INPUT_FRAMES] == n
    plain_summary, messages = plain_read(out)
    assert plain_summary is not None and plain_summary.chunk_indexes and plain_summary.statistics.message_count == n + 2
    with RecordingReader(killed) as r:
        recovered = [(m.topic, m.log_time_ns, m.message.SerializeToString()) for m in r.messages()]
    assert messages == recovered  # the same messages, bytes and times
    with RecordingReader(out) as r:
        assert r.session_info().session_id == "rec"
    assert main(["repair", str(killed), "--out", str(tmp_path / "cli.mcap")]) == 0
    assert main(["repair", str(tmp_path / "missing.mcap")]) == 1


def test_parse_split():
    assert parse_split("1GB") == (10**9, None) and parse_split("10min") == (None, 600 * 10**9)
    assert parse_split("") == (None, None)
    for bad in ("10 parsecs", "-1GB", "GB"):
        with pytest.raises(ValueError, match="expected a size"):
            parse_split(bad)


@pytest.mark.parametrize("split", ["0.5s", "40KB"])
def test_a_split_recording_holds_every_frame_in_complete_files(tmp_path, split):
    pose, calib = write_openpose_dataset(tmp_path / "data", num_frames=40)
    out = tmp_path / "rec" / "take.mcap"
    outcome = run_session(({
        "session": {"id": "split"}, "fit": {"enabled": False},
        "source": {"kind": "openpose", "path": str(pose), "calibration": str(calib), "fps": 30.0},
        "sinks": {"mcap": {"path": str(out), "split": split}}}), handle_signals=False)
    paths = outcome.mcap_paths
    assert len(paths) >= 3 and [p.name for p in paths] == [f"take-{i:03d}.mcap" for i in range(len(paths))]
    frames = []
    for p in paths:
        with RecordingReader(p) as r:
            s = r.summary()
            assert not s.truncated and s.message_counts[TOPIC_SESSION] == 1 and s.message_counts[TOPIC_SKELETON] >= 1
            part = [m.message.frame_index for m in r.messages(TOPIC_INPUT_FRAMES)]
            stamps = [m.log_time_ns for m in r.messages(TOPIC_INPUT_FRAMES)]
        if split.endswith("s"):
            assert stamps[-1] - stamps[0] < 0.5e9
        frames += part
    assert frames == list(range(40)) == list(range(outcome.metrics.frames_out))


def test_a_bad_split_is_a_one_line_cli_error(tmp_path, capsys):
    assert main(["demo", "--frames", "2", "--views", "2", "--no-zenoh", "--no-fit", "--quiet",
                 "--mcap", str(tmp_path / "d.mcap"), "--mcap-split", "lots"]) == 1
    err = capsys.readouterr().err
    assert "expected a size" in err and len(err.strip().splitlines()) == 1
