"""Recordings made by the engine: replay determinism, a non-Python reader, kills mid-recording."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import wait_until
from engine_scene import cached_recording
from streamcap.engine import PipelineConfig, from_dict
from streamcap.session import run_session
from streamcap.io.recording import TOPIC_BODY, TOPIC_INPUT_FRAMES, TOPIC_STATS, RecordingReader

REPO = Path(__file__).resolve().parents[1]
STREAMCAP = [sys.executable, "-m", "streamcap.cli"]
def session_config(**over) -> PipelineConfig:
    return from_dict(over, base=from_dict({"session": {"id": "rec"}, "fit": {"enabled": False}}))


@pytest.fixture(scope="module")
def recording() -> Path:
    return cached_recording(45)


def body_frames(path: Path) -> list[bytes]:
    """Body frames without their latency (wall-clock timings differ between runs by nature)."""
    out = []
    with RecordingReader(path) as r:
        for m in r.messages(TOPIC_BODY):
            m.message.ClearField("latency")
            out.append(m.message.SerializeToString())
    return out


def test_recording_holds_what_the_engine_processed(recording):
    with RecordingReader(recording) as r:
        s = r.summary()
        assert not s.truncated
        assert s.message_counts[TOPIC_INPUT_FRAMES] == 45
        bodies = [m.message for m in r.messages(TOPIC_BODY)]
        stats = [m.message for m in r.messages(TOPIC_STATS)]
    assert {b.track_id for b in bodies} == {0, 1}
    assert len(bodies) >= 2 * 40  # both people confirmed after a few frames
    assert stats[-1].frames_processed == 45 and stats[-1].frames_in == 45
    assert {l.stage for l in bodies[-1].latency} >= {"sync", "track", "fit", "queue", "total"}


def test_replay_twice_gives_identical_body_frames(recording, tmp_path):
    outs = []
    for k in range(2):
        out = tmp_path / f"replay{k}.mcap"
        run_session(session_config(session={"id": "replay"}, source={"kind": "mcap", "path": str(recording)},
                                   sinks={"mcap": {"path": str(out)}}), handle_signals=False)
        outs.append(body_frames(out))
    assert len(outs[0]) >= 70 and outs[0] == outs[1]


def test_typescript_mcap_reader_reads_the_recording(recording, node_modules):
    modules = node_modules
    res = subprocess.run(["node", str(REPO / "tests" / "js" / "read_mcap.js"), str(recording)], capture_output=True, text=True,
                         timeout=60, env={**os.environ, "NODE_PATH": str(modules)})
    assert res.returncode == 0, res.stderr
    seen = json.loads(res.stdout)
    with RecordingReader(recording) as r:
        s = r.summary()
        first = next(r.messages(TOPIC_BODY)).message
    assert {t: v["schema"] for t, v in seen["topics"].items()} == s.topics
    assert all(v["encoding"] == "protobuf" for v in seen["topics"].values())
    assert seen["compression"] == ["zstd"]
    assert seen["counts"] == s.message_counts
    assert seen["firstBody"] == {"trackId": first.track_id, "frameIndex": first.frame_index, "keypoints3d": 135 * 4,
                                 "status": first.quality.status}


def _start_slow_replay(recording: Path, out: Path) -> subprocess.Popen:
    # paced at 0.15 x recorded speed (10 s) so the kill lands mid-recording even on a busy machine
    return subprocess.Popen([*STREAMCAP, "replay", str(recording), "--speed", "0.15", "--no-fit", "--quiet", "--mcap", str(out)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_frames(out: Path, proc: subprocess.Popen, min_bytes: int = 20_000, timeout_s: float = 120) -> None:
    def grown() -> bool:
        if out.exists() and out.stat().st_size > min_bytes:
            return True
        assert proc.poll() is None, proc.communicate()
        return False

    wait_until(grown, f"{out} to grow past {min_bytes} bytes", timeout_s, poll_s=0.05)


def test_sigterm_and_sigkill_mid_recording(recording, tmp_path):
    """SIGTERM: the engine finishes cleanly and the file is complete. SIGKILL: the file has no
    footer, yet every complete chunk reads back (both processes run side by side)."""
    term_out, kill_out = tmp_path / "term.mcap", tmp_path / "kill.mcap"
    term, kill = _start_slow_replay(recording, term_out), _start_slow_replay(recording, kill_out)
    try:
        _wait_for_frames(term_out, term)
        _wait_for_frames(kill_out, kill)
        term.send_signal(signal.SIGTERM)
        kill.kill()
        stdout, stderr = term.communicate(timeout=30)
        kill.communicate(timeout=30)
    finally:
        for p in (term, kill):
            if p.poll() is None:
                p.kill()
    assert term.returncode == 143, stderr  # interrupted is never success (SIGINT: 130)
    assert "stopped by signal" in stdout
    with RecordingReader(term_out) as r:
        s = r.summary()
        stats = [m.message for m in r.messages(TOPIC_STATS)]
    assert not s.truncated  # footer and summary written
    n = s.message_counts[TOPIC_INPUT_FRAMES]
    assert 0 < n < 45 and stats[-1].frames_processed == n

    with RecordingReader(kill_out) as r:
        s = r.summary()
        frames = [m.message.frame_index for m in r.messages(TOPIC_INPUT_FRAMES)]
    assert s.truncated
    assert len(frames) > 0 and frames == list(range(frames[0], frames[0] + len(frames)))
