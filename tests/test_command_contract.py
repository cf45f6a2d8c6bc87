"""What every command promises a user (README, "How commands end"): one-line failures, exit codes
on signals, a closed stdout, a live client that waits for its engine and tells an end from a crash,
replay that says what it replayed. Real processes, Zenoh on loopback and MCAP files."""

from __future__ import annotations

import asyncio
import io
import json
import os
import re
import signal
import subprocess
import sys
import threading
import tomllib
from pathlib import Path

import numpy as np
import pytest
import zenoh

from conftest import free_port, ring_rig, wait_until
from engine_scene import cached_recording, write_openpose_dataset
from streamcap.cli import build_parser, command_name, config_for_run, inspect_recording, main
from streamcap.client import StreamError, ZenohBodyStream, open_recording, open_stream, subscribe
from streamcap.io.convert import body_frame_to_proto, session_info_to_proto, skeleton_to_proto
from streamcap.io.recording import TOPIC_INPUT_FRAMES, RecordingReader
from streamcap.io.schema import pb
from streamcap.io.sources import studio_source
from streamcap.io.zenoh_transport import BodyStreamPublisher, zenoh_config

REPO = Path(__file__).resolve().parents[1]
STREAMCAP = [sys.executable, "-m", "streamcap.cli"]
CLIENT = [sys.executable, "-m", "streamcap.client"]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}  # tools/ scripts import this checkout's streamcap


def start(*cmd: str, **kw) -> subprocess.Popen:
    kw.setdefault("stdout", subprocess.PIPE)
    kw.setdefault("stderr", subprocess.PIPE)
    return subprocess.Popen(cmd, cwd=REPO, env=ENV, text=True, **kw)


def stderr_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


def frame_lines(text: str) -> list[dict]:
    return [x for x in map(json.loads, text.splitlines()) if "frame" in x]


# ---------------------------------------------------------------------------------------------
# Failures: one line, non-zero; a closed stdout: quiet


def test_client_and_tool_failures_are_one_line_and_nonzero():
    missing = "/nonexistent.mcap"
    cases = {
        "expected zenoh://<session>@<endpoint>": CLIENT + ["zenoh://bad-uri"],
        "recording not found: /nonexistent.mcap": CLIENT + [missing],
        "no engine answered for session 'nosuch'": CLIENT + [f"zenoh://nosuch@tcp/127.0.0.1:{free_port()}", "--wait", "1"],
        "zenoh endpoint 'localhost'": CLIENT + ["zenoh://x@localhost"],
        "tools/retarget_bvh.py: error: recording not found": [sys.executable, "tools/retarget_bvh.py", missing],
    }
    procs = {reason: start(*cmd) for reason, cmd in cases.items()}  # side by side: each pays its imports
    for reason, p in procs.items():
        out, err = p.communicate(timeout=120)
        assert p.returncode == 1, (reason, err)
        assert out == "" and len(stderr_lines(err)) == 1 and reason in err, (reason, err)
    with pytest.raises(StreamError, match="expected zenoh://"):
        open_stream("zenoh://session-without-endpoint")


def test_a_closed_stdout_ends_commands_quietly():
    """The reader has gone before the command writes (what `| head` leaves): exit 141, nothing on stderr."""
    procs = []
    for cmd in (CLIENT + ["recordings/demo.mcap"], STREAMCAP + ["inspect", "--json", "recordings/demo.mcap"],
                STREAMCAP + ["inspect", "recordings/demo.mcap"]):
        r, w = os.pipe()
        os.close(r)
        procs.append(start(*cmd, stdout=w))
        os.close(w)
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 141 and err == "", (p.args, p.returncode, err)


# ---------------------------------------------------------------------------------------------
# The live client: waits for the engine, gets the whole take, tells an end from a crash


def test_live_clients_wait_for_the_engine_and_tell_an_end_from_a_kill(tmp_path):
    """Two engines on loopback, each with clients started before it. The first replays a
    recording under its recorded session id: its client gets every body frame the engine wrote,
    in order, and exits 0 at the session's end (its idle timeout is far away), and so does the BVH
    tool, whose status line ends on its final count. The second engine is killed mid-take: its
    client exits 1 saying the engine went away."""
    rec = cached_recording(45)
    with RecordingReader(rec) as r:
        recorded_id = r.session_info().session_id
    ep_end, ep_kill = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    client_args = ["--no-keypoints", "--wait", "120", "--idle-timeout", "600"]
    ends_err, killed_out, logged = tmp_path / "ends.err", tmp_path / "killed.jsonl", tmp_path / "engine.mcap"
    procs = []
    try:
        with open(ends_err, "w") as err_file:
            ends = start(*CLIENT, f"zenoh://{recorded_id}@{ep_end}", *client_args, "--debug", stderr=err_file)
        bvh = start(sys.executable, "tools/retarget_bvh.py", f"zenoh://{recorded_id}@{ep_end}", "--out", str(tmp_path / "bvh"),
                    "--wait", "120", "--idle-timeout", "600")
        with open(killed_out, "w") as out_file:
            killed_client = start(*CLIENT, f"zenoh://doomed@{ep_kill}", *client_args, stdout=out_file)
        procs += [ends, bvh, killed_client]
        wait_until(lambda: "no engine answers for session" in ends_err.read_text(), "the first client to ask for its session", 120, 0.05)
        engine = start(*STREAMCAP, "replay", str(rec), "--speed", "1", "--no-fit", "--quiet", "--zenoh-listen", ep_end,
                       "--mcap", str(logged))
        doomed = start(*STREAMCAP, "replay", str(rec), "--speed", "0.1", "--no-fit", "--quiet", "--session", "doomed",
                       "--zenoh-listen", ep_kill)
        procs += [engine, doomed]
        wait_until(lambda: len(frame_lines(killed_out.read_text().rsplit("\n", 1)[0])) >= 6,
                   "the doomed engine's first frames at its client", 180, 0.05)
        doomed.kill()
        _, killed_err = killed_client.communicate(timeout=120)
        out, _ = ends.communicate(timeout=180)
        bvh_out, bvh_err = bvh.communicate(timeout=120)
        e_out, e_err = engine.communicate(timeout=60)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    assert engine.returncode == 0, e_err
    assert f"session {recorded_id}:" in e_out  # replay kept the recorded session id
    assert ends.returncode == 0, ends_err.read_text()
    got = [(x["frame"], x["track"]) for x in frame_lines(out)]
    written = [(b.frame_index, b.track_id) for b in open_recording(logged)]
    assert got == written and got[0][0] == 0 and len(got) >= 80  # the whole take, from before the engine was up
    assert bvh.returncode == 0, bvh_err
    tracks = sorted({t for _, t in written})
    per_track = {int(t): int(n) for t, n in re.findall(r"track (\d+): (\d+) frames ->", bvh_out)}
    assert sorted(per_track) == tracks and sorted(p.name for p in (tmp_path / "bvh").iterdir()) == [f"track_{t}.bvh" for t in tracks]
    # (text mode reads the status line's \r as a line end) the last status is the final count, then a new line
    assert bvh_err.endswith(f"\nreceived {sum(per_track.values())} body frames from {len(tracks)} people\n"), bvh_err
    assert killed_client.returncode == 1, killed_err
    last = stderr_lines(killed_err)
    assert len(last) == 1 and "went away" in last[0] and "doomed" in last[0], killed_err


def _body(frame_index: int) -> bytes:
    kp = np.zeros((135, 4), np.float32)
    kp[:, 3] = 1
    return body_frame_to_proto(track_id=0, frame_index=frame_index, timestamp_ns=frame_index, session_id="s",
                               keypoints3d=kp, quality={"status": "triangulated"}).SerializeToString()


def test_a_clean_end_ends_iteration_even_without_an_idle_timeout():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    info = session_info_to_proto("s", 0, ring_rig(2), source="test")
    skeleton = skeleton_to_proto("test-model", np.zeros((55, 3)))
    with zenoh.open(zenoh_config(listen=[endpoint])) as session:
        pub = BodyStreamPublisher(session, "s", info, skeleton)
        for f in range(5):
            pub.publish_frame(f, [(0, _body(f))])
        got: list[int] = []
        with subscribe("s", connect=[endpoint], since=0, idle_timeout_s=None) as stream:
            reader = threading.Thread(target=lambda: got.extend(b.frame_index for b in stream), daemon=True)
            reader.start()
            wait_until(lambda: len(got) == 5, "the history", 30, 0.05)
            pub.publish_frame(5, [(0, _body(5))])
            wait_until(lambda: len(got) == 6, "a live frame", 30, 0.05)
            pub.close()
            reader.join(timeout=30)
            assert not reader.is_alive(), "iteration did not end at the session's end"
    assert got == list(range(6))


def _end_with_the_last_frame_held_back(monkeypatch, last_frame_arrives: bool) -> list[int]:
    """A session of 20 frames whose clean end reaches the client while the body subscriber's thread
    still holds the last frame: each Zenoh subscriber calls back on a thread of its own, and on a
    busy machine the end marker's thread can run first. The hold makes that order certain.
    last_frame_arrives: False drops the held frame (as live congestion can) instead of passing it on."""
    last = 19
    ended = threading.Event()
    on_body, on_session = ZenohBodyStream._on_sample, ZenohBodyStream._on_session_sample

    def held_body(self, sample):
        if pb.BodyFrame.FromString(sample.payload.to_bytes()).frame_index == last:
            assert ended.wait(30), "the end marker did not come"
            if not last_frame_arrives:
                return
        on_body(self, sample)

    def marked_end(self, sample):
        on_session(self, sample)
        ended.set()

    monkeypatch.setattr(ZenohBodyStream, "_on_sample", held_body)
    monkeypatch.setattr(ZenohBodyStream, "_on_session_sample", marked_end)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    info = session_info_to_proto("s", 0, ring_rig(2), source="test")
    with zenoh.open(zenoh_config(listen=[endpoint])) as session:
        pub = BodyStreamPublisher(session, "s", info, skeleton_to_proto("test-model", np.zeros((55, 3))))
        got: list[int] = []
        with subscribe("s", connect=[endpoint], since=0, idle_timeout_s=None) as stream:
            reader = threading.Thread(target=lambda: got.extend(b.frame_index for b in stream), daemon=True)
            reader.start()
            for f in range(last + 1):
                pub.publish_frame(f, [(0, _body(f))])
            pub.close()
            reader.join(timeout=60)
            assert not reader.is_alive(), "iteration did not end at the session's end"
    return got


def test_a_clean_end_that_overtakes_the_last_frame_still_delivers_it(monkeypatch):
    """The end marker names the last body frame, and the client waits for it before ending."""
    assert _end_with_the_last_frame_held_back(monkeypatch, last_frame_arrives=True) == list(range(20))


def test_a_clean_end_whose_last_frame_never_comes_ends_after_a_grace(monkeypatch):
    monkeypatch.setattr("streamcap.client.LAST_FRAME_GRACE_S", 0.5)
    assert _end_with_the_last_frame_held_back(monkeypatch, last_frame_arrives=False) == list(range(19))


# ---------------------------------------------------------------------------------------------
# Signals: interrupted is non-zero, recordings closed


def test_sigint_mid_run_exits_130_with_the_recording_closed(tmp_path):
    out = tmp_path / "int.mcap"
    p = start(*STREAMCAP, "replay", str(cached_recording(45)), "--speed", "0.25", "--no-fit", "--quiet", "--mcap", str(out))
    try:
        wait_until(lambda: out.exists() and out.stat().st_size > 20_000 or p.poll() is not None, "the recording to grow", 120, 0.05)
        p.send_signal(signal.SIGINT)
        stdout, stderr = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, stderr
    assert "stopped by signal" in stdout
    with RecordingReader(out) as r:
        assert not r.truncated and 0 < r.summary().message_counts[TOPIC_INPUT_FRAMES] < 45


# ---------------------------------------------------------------------------------------------
# Replay says what it replayed


def test_replay_past_the_end_or_without_a_step_fails_with_a_reason(capsys, monkeypatch):
    rec = str(cached_recording(45))
    assert main(["replay", rec, "--from", "99", "--no-fit", "--quiet"]) == 1
    err = stderr_lines(capsys.readouterr().err)
    assert len(err) == 1 and "--from 99 s is past the end" in err[0] and "1.47 s" in err[0]
    monkeypatch.setattr(sys, "stdin", io.StringIO(""))
    assert main(["replay", rec, "--step", "--no-fit"]) == 1
    captured = capsys.readouterr()
    assert "nothing processed from replay:" in captured.err and "before the first frame" in captured.err
    assert "nan" not in captured.out


def test_step_shows_each_frame(tmp_path, capsys, monkeypatch):
    out = tmp_path / "step.mcap"
    monkeypatch.setattr(sys, "stdin", io.StringIO("\n\n\nq\n"))
    assert main(["replay", str(cached_recording(45)), "--step", "--no-fit", "--mcap", str(out)]) == 0
    shown = re.findall(r"frame (\d+)  t ([\d.]+) s  people (\d+)  fit: (.*)", capsys.readouterr().err)
    people = {}
    for body in open_recording(out):
        people[body.frame_index] = people.get(body.frame_index, 0) + 1
    assert [int(f) for f, *_ in shown] == [0, 1, 2]
    assert [float(t) for _, t, *_ in shown] == pytest.approx([0, 1 / 30, 2 / 30], abs=1e-3)
    assert [int(n) for _, _, n, _ in shown] == [people.get(f, 0) for f in range(3)]
    assert all(fit == f"{people[f]} triangulated" for f, (_, _, _, fit) in enumerate(shown))


def test_a_truncated_recording_is_said_by_replay_client_and_inspect(tmp_path, capsys, caplog):
    rec = cached_recording(45)
    cut = tmp_path / "cut.mcap"
    data = rec.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    with RecordingReader(cut) as r:
        complete = r.summary().message_counts[TOPIC_INPUT_FRAMES]
    assert 0 < complete < 45
    assert main(["replay", str(cut), "--no-fit", "--quiet"]) == 0
    assert f"{cut} is truncated" in caplog.text and f"replaying its {complete} complete input frames" in caplog.text
    caplog.clear()
    with open_recording(cut) as stream:
        assert stream.truncated and stream.recovery_note and len(list(stream)) > 0
    assert f"{cut} is truncated" in caplog.text
    capsys.readouterr()
    assert main(["inspect", str(cut)]) == 0
    text = capsys.readouterr().out
    assert "TRUNCATED" in text and f"frames recorded: {complete}" in text
    info = inspect_recording(cut)
    assert info["frames_processed"] < complete  # the last statistics message came before the cut
    assert f"statistics after {info['frames_processed']} frames" in text and "cut off" in text


# ---------------------------------------------------------------------------------------------
# Options and the demo


def test_the_readme_shared_options_are_shared_and_debug_goes_anywhere():
    readme = (REPO / "README.md").read_text()
    paragraph = readme.split("Options shared by `run`, `demo` and `replay`:")[1].split("\n\n")[0]
    options = sorted(set(re.findall(r"`(--[a-z][a-z-]*)", paragraph)))
    assert {"--zenoh", "--no-zenoh", "--debug", "--mcap", "--cameras"} <= set(options)
    commands = build_parser()._subparsers._group_actions[0].choices
    for name in ("run", "demo", "replay"):
        known = {s for a in commands[name]._actions for s in a.option_strings}
        assert set(options) <= known, (name, set(options) - known)
    assert build_parser().parse_args(["inspect", "x.mcap", "--debug"]).debug
    assert build_parser().parse_args(["--debug", "inspect", "x.mcap"]).debug
    assert build_parser().parse_args(["demo", "--zenoh"]).zenoh
    assert config_for_run(["pipelines/demo.toml", "--no-zenoh"]).sinks.zenoh.enabled is False


def test_demo_is_paced_like_a_live_take_and_its_frame_counts_agree():
    demo_toml = tomllib.loads((REPO / "pipelines" / "demo.toml").read_text())
    assert build_parser().parse_args(["demo"]).frames == demo_toml["source"]["frames"]
    assert demo_toml["source"]["speed"] == 1.0
    recorded = inspect_recording(REPO / "recordings" / "demo.mcap")["frames"]
    assert f"{recorded} frames at 30 frames/s" in (REPO / "recordings" / "README.md").read_text()  # and says why

    async def arrivals():
        source = studio_source(scene="walk", views=2, people=1, frames=10, speed=1.0)
        return [(item.received_ns, item.frame.timestamp_ns) async for item in source]

    got = asyncio.run(arrivals())
    wall = (got[-1][0] - got[0][0]) / 1e9
    take = (got[-1][1] - got[0][1]) / 1e9
    assert take == pytest.approx(9 / 30) and wall >= take - 0.005  # never faster than the scene's frame rate


def test_printed_hints_run_in_a_fresh_shell(monkeypatch):
    """The summary's `... inspect X` hint names the entry point as invoked (no activated venv needed)."""
    monkeypatch.chdir(REPO)
    monkeypatch.setattr(sys, "argv", [str(REPO / ".venv" / "bin" / "streamcap"), "demo"])
    assert command_name() == os.path.join(".venv", "bin", "streamcap")
    monkeypatch.setattr(sys, "argv", [str(REPO / "streamcap" / "cli.py"), "demo"])
    name = command_name()
    assert name.endswith(" -m streamcap.cli")
    res = subprocess.run([*name.split(" -m ")[0].split(), "-m", "streamcap.cli", "--version"], cwd=REPO, capture_output=True, text=True)
    assert res.returncode == 0 and res.stdout.startswith("streamcap ")


def test_a_waiting_client_interrupted_exits_130_or_143():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(listen=[endpoint])) as session:  # a peer, but no engine: the clients wait
        clients = {sig: start(*CLIENT, f"zenoh://nobody@{endpoint}", "--wait", "300") for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            wait_until(lambda: len(list(session.info.peers_zid())) == 2, "both clients to connect", 120, 0.05)
            for sig, p in clients.items():
                p.send_signal(sig)
            results = {sig: p.communicate(timeout=60) for sig, p in clients.items()}
        finally:
            for p in clients.values():
                if p.poll() is None:
                    p.kill()
    assert clients[signal.SIGINT].returncode == 130, results[signal.SIGINT]
    assert stderr_lines(results[signal.SIGINT][1]) == ["python -m streamcap.client: interrupted"]
    assert clients[signal.SIGTERM].returncode == 143, results[signal.SIGTERM]
    assert stderr_lines(results[signal.SIGTERM][1]) == ["python -m streamcap.client: terminated"]


def test_a_rejected_input_file_is_named_on_its_own_line_beside_the_progress_bar(tmp_path):
    pose, calib = write_openpose_dataset(tmp_path, num_frames=6, num_views=3)
    broken = sorted((pose / "cam1").glob("*.json"))[2]
    broken.write_text(broken.read_text()[:40])  # a truncated OpenPose JSON
    res = subprocess.run([*STREAMCAP, "run", "--source", f"openpose:{pose}", "--calibration", str(calib), "--no-fit"],
                         cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    segments = re.split(r"[\r\n]", res.stderr)  # the bar redraws with \r: a warning must start a segment of its own
    assert any(seg.startswith(f"streamcap: WARNING: rejected view: {broken}: malformed JSON") for seg in segments), res.stderr
    assert re.search(r"6/6 \[", res.stderr)  # the bar's last drawing shows every frame
    assert "rejected: {'cam1: invalid': 1}" in res.stdout
