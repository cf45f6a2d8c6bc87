"""The command line: the demo end to end, pipelines, replay, inspect, and failures with one-line reasons."""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import free_port
from engine_scene import cached_recording
from streamcap.cli import inspect_recording, main
from streamcap.engine.config import ConfigError, apply_set, from_dict, load_pipeline

REPO = Path(__file__).resolve().parents[1]


def cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "streamcap.cli", *args], cwd=REPO, capture_output=True, text=True, timeout=timeout)


def test_demo_runs_end_to_end_and_says_where_to_look(tmp_path, capsys):
    out = tmp_path / "demo.mcap"
    port = free_port()
    assert main(["demo", "--frames", "12", "--views", "4", "--quiet", "--zenoh-listen", f"tcp/127.0.0.1:{port}",
                 "--mcap", str(out), "--npz", str(tmp_path / "npz")]) == 0
    text = capsys.readouterr().out
    assert f"MCAP recording: {out}" in text
    assert f"Zenoh (tcp/127.0.0.1:{port}): body streamcap/demo/body/*" in text
    info = inspect_recording(out)
    assert sorted(p.name for p in (tmp_path / "npz").iterdir()) == [f"track_{t}.npz" for t in info["people"]]
    assert len(info["people"]) == 2
    assert info["frames"] == 12 and info["sessions"][0]["id"] == "demo"
    assert set(info["body_frames_by_status"]) <= {"fitted", "predicted", "rolled_back", "inconsistent"}  # the fit stage ran
    assert len(info["sessions"][0]["cameras"]) == 4
    assert info["topics"]["/streamcap/scene"]["messages"] == 12


@pytest.mark.parametrize("name", ["demo", "openpose", "shelf", "live_zenoh", "replay"])
def test_pipeline_files_load_and_validate(name):
    config = load_pipeline(REPO / "pipelines" / f"{name}.toml", ["engine.max_frames=5"])
    assert config.engine.max_frames == 5
    assert config.engine.policy == ("live" if name == "live_zenoh" else "replay")


def test_set_overrides_parse_toml_values_and_reject_nonsense(tmp_path):
    c = apply_set(from_dict({"source": {"frames": 1}}), "source.frames=60")
    assert c.source.frames == 60
    assert apply_set(c, "sinks.zenoh.listen=['tcp/127.0.0.1:1']").sinks.zenoh.listen == ["tcp/127.0.0.1:1"]
    assert apply_set(c, "fit.body_model=/a/b.npz").fit.body_model == "/a/b.npz"
    with pytest.raises(ConfigError, match="key=value"):
        apply_set(c, "source.frames")
    bad = tmp_path / "bad.toml"
    bad.write_text('[source]\nkind = "webcam"\n')
    with pytest.raises(ConfigError, match="source.kind"):
        load_pipeline(bad)


def test_replay_and_inspect_the_recording(tmp_path, capsys):
    rec = cached_recording(45)
    out = tmp_path / "again.mcap"
    assert main(["replay", str(rec), "--no-fit", "--quiet", "--from", "0.5", "--mcap", str(out), "--jsonl", str(tmp_path / "k.jsonl")]) == 0
    info = inspect_recording(out)
    assert info["frames"] == 45 - 15  # 0.5 s at 30 frames/s skipped
    assert set(info["people"]) == {0, 1}
    lines = (tmp_path / "k.jsonl").read_text().splitlines()
    assert len(lines) == 30 and json.loads(lines[-1])["frame"] == 44
    capsys.readouterr()
    assert main(["inspect", str(out)]) == 0
    text = capsys.readouterr().out
    assert "people: track 0:" in text and "latency ms" in text and "/streamcap/body" in text


@pytest.mark.parametrize("args, reason", [
    (["replay", "/nonexistent.mcap"], "recording not found"),
    (["run", "--source", "openpose:/x"], "calibration"),
    (["run", "--source", "webcam"], "--source webcam"),
    (["inspect", __file__], "not an MCAP file"),
    (["run", "pipelines/missing.toml"], "pipeline file not found"),
])
def test_failures_exit_nonzero_with_one_line_reason(args, reason):
    res = cli(*args)
    assert res.returncode != 0
    err = [l for l in res.stderr.splitlines() if l.strip()]
    assert len(err) == 1 and reason in err[0], res.stderr


def test_replay_step_processes_one_frame_per_enter(tmp_path, monkeypatch):
    out = tmp_path / "step.mcap"
    monkeypatch.setattr(sys, "stdin", io.StringIO("\n\n\n\nq\n"))
    assert main(["replay", str(cached_recording(45)), "--step", "--no-fit", "--mcap", str(out)]) == 0
    assert inspect_recording(out)["frames"] == 4
