"""Two real processes on loopback: the engine publishing, clients subscribing (and restarting)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import free_port
from engine_scene import cached_recording
from streamcap.client import open_recording

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def recording() -> Path:
    return cached_recording(45)


def client(uri: str, out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "streamcap.client", uri, "--idle-timeout", "2", "--wait", "30", *extra],
                            cwd=REPO, stdout=open(out, "w"), stderr=subprocess.PIPE, text=True)


def lines(path: Path) -> list[dict]:
    out = []
    for text in path.read_text().splitlines():
        try:
            out.append(json.loads(text))
        except json.JSONDecodeError:  # the killed client's last line may be cut off
            pass
    return out


def wait_for_lines(path: Path, n: int, proc: subprocess.Popen, timeout_s: float = 30) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if sum(1 for x in lines(path) if "frame" in x) >= n:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    pytest.fail(f"client wrote fewer than {n} body frames")


def test_engine_and_restarting_client_on_loopback(recording, tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    logged = tmp_path / "engine.mcap"
    engine = subprocess.Popen([sys.executable, "-m", "streamcap.cli", "replay", str(recording), "--speed", "0.3", "--no-fit",
                               "--quiet", "--session", "live", "--zenoh-listen", endpoint, "--mcap", str(logged)],
                              cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    uri = f"zenoh://live@{endpoint}"
    try:
        first_out, second_out = tmp_path / "c1.jsonl", tmp_path / "c2.jsonl"
        first = client(uri, first_out, "--since", "0")
        wait_for_lines(first_out, 12, first)
        first.kill()  # a crash, not a clean exit
        first.communicate()
        got_first = [x for x in lines(first_out) if "frame" in x]
        time.sleep(1.0)  # frames published while no client is connected
        resume = got_first[-1]["frame"]  # resume at the last frame seen (it may be incomplete)
        second = client(uri, second_out, "--since", str(resume))
        _, err = second.communicate(timeout=60)
        assert second.returncode == 0, err
        e_out, e_err = engine.communicate(timeout=60)
        assert engine.returncode == 0, e_err
    finally:
        for p in (engine,):
            if p.poll() is None:
                p.kill()
    second_lines = lines(second_out)
    skeleton = [x for x in second_lines if "skeleton" in x]
    got_second = [x for x in second_lines if "frame" in x]
    assert skeleton and skeleton[0]["skeleton"]["joints"] == 55 and skeleton[0]["skeleton"]["keypoints"] == 135  # late joiner

    def key(x):
        return (x["frame"], x["track"])

    for got in (got_first, got_second):
        assert [key(x) for x in got] == sorted({key(x) for x in got})  # in order, no duplicates
    with open_recording(logged) as rec:
        expected = {(b.frame_index, b.track_id): b.keypoints3d for b in rec}
    union = {key(x): x for x in got_first + got_second}
    assert set(union) == set(expected)  # nothing the engine logged was lost
    assert got_first[-1]["frame"] < max(f for f, _ in expected) - 5  # the restart really had something to recover
    for k, x in union.items():
        np.testing.assert_allclose(np.array(x["keypoints3d"]), expected[k], atol=1e-5)
