"""Two real processes on loopback: the engine publishing, clients subscribing (and restarting)."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from conftest import free_port
from engine_scene import cached_recording
from streamcap.client import open_recording, subscribe
from streamcap.io.zenoh_transport import wait_until

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def recording() -> Path:
    return cached_recording(45)


def client(uri: str, out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "streamcap.client", uri, "--idle-timeout", "5", "--wait", "60", *extra],
                            cwd=REPO, stdout=open(out, "w"), stderr=subprocess.PIPE, text=True)


def lines(path: Path) -> list[dict]:
    out = []
    for text in path.read_text().splitlines():
        try:
            out.append(json.loads(text))
        except json.JSONDecodeError:  # the killed client's last line may be cut off
            pass
    return out


def wait_for_lines(path: Path, n: int, proc: subprocess.Popen, timeout_s: float = 120) -> None:
    def written() -> bool:
        if sum(1 for x in lines(path) if "frame" in x) >= n:
            return True
        assert proc.poll() is None, proc.communicate()
        return False

    assert wait_until(written, timeout_s, 0.05), f"client wrote fewer than {n} body frames"


def test_engine_and_restarting_client_on_loopback(recording, tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    logged = tmp_path / "engine.mcap"
    # stepped: the engine publishes one frame per line on its stdin, so the test (not the machine's
    # load) decides what is published before, between and after the two clients
    engine = subprocess.Popen([sys.executable, "-m", "streamcap.cli", "replay", str(recording), "--step", "--no-fit",
                               "--quiet", "--session", "live", "--zenoh-listen", endpoint, "--mcap", str(logged)],
                              cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def publish(frames: int) -> None:
        engine.stdin.write("\n" * frames)
        engine.stdin.flush()

    uri = f"zenoh://live@{endpoint}"
    published: list[int] = []  # frame indices an in-process observer received, all along
    try:
        first_out, second_out = tmp_path / "c1.jsonl", tmp_path / "c2.jsonl"
        first = client(uri, first_out, "--since", "0")
        with subscribe("live", connect=[endpoint], since=0, idle_timeout_s=None, wait_s=120) as observer:
            threading.Thread(target=lambda: published.extend(b.frame_index for b in observer), daemon=True).start()
            publish(20)
            wait_for_lines(first_out, 12, first)
            first.kill()  # a crash, not a clean exit
            first.communicate()
            got_first = [x for x in lines(first_out) if "frame" in x]
            resume = got_first[-1]["frame"]  # resume at the last frame seen (it may be incomplete)
            publish(15)  # frames published while no client is connected
            assert wait_until(lambda: published and published[-1] >= 30, 120), published[-3:]
            second = client(uri, second_out, "--since", str(resume))
            wait_for_lines(second_out, 1, second)  # connected: it has the history from `resume`
            publish(10)  # the rest of the 45 frames
            engine.stdin.close()  # end of input: the stepped replay ends after them
            _, err = second.communicate(timeout=120)
            assert second.returncode == 0, err
            assert engine.wait(timeout=120) == 0, engine.stderr.read()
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
