"""The Python client through a `streamcap router` on loopback, in Zenoh client mode with mutual TLS
and a password: `open_stream` with the URI's `?mode=client&config=FILE`, and
`python -m streamcap.client --zenoh-mode client --zenoh-config FILE`, each get every frame."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import free_port
from streamcap.client import StreamError, open_stream
from streamcap.io.certs import make_test_certificates
from streamcap.io.convert import body_frame_to_proto, session_info_to_proto, skeleton_to_proto
from streamcap.io.zenoh_transport import BodyStreamPublisher, open_session, wait_until, zenoh_config
from test_zenoh_transport import small_rig

REPO = Path(__file__).resolve().parents[1]
FRAMES = 40


def body(track_id: int, frame_index: int) -> bytes:
    kp = np.zeros((135, 4), np.float32)
    kp[:, 0], kp[:, 1], kp[:, 3] = frame_index, track_id, 1
    return body_frame_to_proto(track_id=track_id, frame_index=frame_index, timestamp_ns=frame_index * 10, session_id="s",
                               keypoints3d=kp, quality={"status": "triangulated"}).SerializeToString()


def node_config(certs: Path, name: str, password: str) -> dict:
    return {"transport": {"link": {"tls": {"root_ca_certificate": str(certs / "ca.pem"), "enable_mtls": True,
                                           "connect_certificate": str(certs / f"{name}.pem"),
                                           "connect_private_key": str(certs / f"{name}-key.pem")}},
                          "auth": {"usrpwd": {"user": name, "password": password}}}}


def test_client_mode_with_tls_and_password_through_the_router_command(tmp_path):
    certs = tmp_path / "certs"
    make_test_certificates(certs, hosts=["127.0.0.1"], clients=["engine", "viewer"], days=2)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    (tmp_path / "users.txt").write_text("engine:engine-pw\nviewer:viewer-pw\n")
    configs = {
        "router": {"transport": {"link": {"tls": {"listen_certificate": str(certs / "server.pem"),
                                                  "listen_private_key": str(certs / "server-key.pem"),
                                                  "root_ca_certificate": str(certs / "ca.pem"), "enable_mtls": True}},
                                 "auth": {"usrpwd": {"dictionary_file": str(tmp_path / "users.txt")}}}},
        "engine": node_config(certs, "engine", "engine-pw"),
        "viewer": node_config(certs, "viewer", "viewer-pw"),
    }
    paths = {}
    for name, c in configs.items():
        paths[name] = tmp_path / f"{name}.json5"
        paths[name].write_text(json.dumps(c))
    router = subprocess.Popen([sys.executable, "-m", "streamcap.cli", "router", "--listen", endpoint, "--config", str(paths["router"])],
                              cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    cli_out = tmp_path / "cli.jsonl"
    cli = None
    try:
        line = router.stdout.readline()
        assert "listening on " + endpoint in line, line + router.stderr.read()
        info = session_info_to_proto("s", 123, small_rig(), source="test")
        skeleton = skeleton_to_proto("test-model", np.arange(55 * 3, dtype=float).reshape(55, 3) / 100)
        with open_session(zenoh_config(connect=[endpoint], mode="client", config_file=paths["engine"])) as session:
            pub = BodyStreamPublisher(session, "s", info, skeleton, history_size=4 * FRAMES)
            for f in range(FRAMES):
                pub.publish_frame(f, [(0, body(0, f)), (1, body(1, f))])
            # the command-line client: the flags; --since 0 fetches the frames published before it came
            cli = subprocess.Popen([sys.executable, "-m", "streamcap.client", f"zenoh://s@{endpoint}", "--zenoh-mode", "client",
                                    "--zenoh-config", str(paths["viewer"]), "--since", "0", "--idle-timeout", "120",
                                    "--wait", "120", "--no-keypoints"],
                                   cwd=REPO, stdout=open(cli_out, "w"), stderr=subprocess.PIPE, text=True)
            # the library: the URI's query
            stream = open_stream(f"zenoh://s@{endpoint}?mode=client&config={paths['viewer']}", since=0, idle_timeout_s=120)
            with stream:
                assert stream.session_info.session_id == "s" and stream.skeleton()["model_name"] == "test-model"
                assert wait_until(lambda: sum('"frame"' in x for x in cli_out.read_text().splitlines()) == 2 * FRAMES
                                  or cli.poll() is not None, 120, 0.05), "the command-line client got fewer frames"
                pub.close()  # the end of the session: both clients stop after the last frame
                got = [(b.frame_index, b.track_id, float(b.keypoints3d[0, 0]), float(b.keypoints3d[0, 1])) for b in stream]
            assert got == [(f, t, f, t) for f in range(FRAMES) for t in (0, 1)]
            assert cli.wait(timeout=60) == 0, cli.stderr.read()
        lines = [json.loads(x) for x in cli_out.read_text().splitlines() if '"frame"' in x]
        assert [(x["frame"], x["track"]) for x in lines] == [(f, t) for f in range(FRAMES) for t in (0, 1)]
        # without the config file there is no CA to trust the router by: a one-line StreamError
        with pytest.raises(StreamError, match="Unable to connect"):
            open_stream(f"zenoh://s@{endpoint}?mode=client", wait_s=5)
    finally:
        for proc in (cli, router):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()


def test_zenoh_uri_query_is_parsed_and_checked(tmp_path):
    from streamcap.client import parse_zenoh_uri

    assert parse_zenoh_uri("zenoh://s@tls/127.0.0.1:7447?mode=client&config=v.json5") == (
        "s", ["tls/127.0.0.1:7447"], {"mode": "client", "zenoh_config": "v.json5"})
    assert parse_zenoh_uri("zenoh://s?config=v.json5") == ("s", [], {"zenoh_config": "v.json5"})
    for bad, reason in (("zenoh://s@tcp/127.0.0.1:7447?colour=red", "query parameter 'colour=red'"),
                        ("zenoh://s?mode=client", "expected zenoh://"),
                        ("zenoh://s@?config=v.json5", "expected zenoh://")):
        with pytest.raises(StreamError, match=reason):
            parse_zenoh_uri(bad)
    with pytest.raises(StreamError, match="zenoh mode 'server'"):
        open_stream("zenoh://s@tcp/127.0.0.1:7447?mode=server")
    with pytest.raises(StreamError, match="file not found"):
        open_stream(f"zenoh://s@tcp/127.0.0.1:7447?config={tmp_path / 'missing.json5'}")
