"""Zenoh across hosts, on loopback in one process: nothing listens unless told, explicit endpoints
that fail are one-line errors, and TLS (server certificate, mutual TLS), user/password
authentication and access control each keep out the peer they should, while an allowed peer on
the same router receives (so that "got nothing" cannot pass by a broken path)."""

from __future__ import annotations

import json
import logging
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from conftest import free_port
from streamcap.cli import build_parser, demo_config
from streamcap.io.certs import make_test_certificates
from streamcap.io.zenoh_transport import (
    ZenohConfigError, ZenohStartError, listen_endpoints, open_session, wait_until, zenoh_config,
)

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    d = tmp_path_factory.mktemp("certs")
    make_test_certificates(d, hosts=["localhost", "127.0.0.1"], clients=["viewer", "cam_a"], days=2)
    return d


def write_config(path: Path, config: dict) -> Path:
    path.write_text(json.dumps(config, indent=2))  # JSON is JSON5
    return path


def tls_listen(certs: Path, mtls: bool = False) -> dict:
    tls = {"listen_certificate": str(certs / "server.pem"), "listen_private_key": str(certs / "server-key.pem")}
    if mtls:
        tls.update(root_ca_certificate=str(certs / "ca.pem"), enable_mtls=True)
    return {"transport": {"link": {"tls": tls}}}


def tls_connect(certs: Path, cert: str | None = None) -> dict:
    tls = {"root_ca_certificate": str(certs / "ca.pem")}
    if cert:
        tls.update(connect_certificate=str(certs / f"{cert}.pem"), connect_private_key=str(certs / f"{cert}-key.pem"),
                   enable_mtls=True)
    return {"transport": {"link": {"tls": tls}}}


def usrpwd(user: str, password: str) -> dict:
    return {"transport": {"auth": {"usrpwd": {"user": user, "password": password}}}}


def deliveries(publisher: zenoh.Session, key: str, receivers: dict[str, tuple[zenoh.Session, str]],
               min_s: float = 1.5, timeout_s: float = 30.0) -> dict[str, int]:
    """Publish on `key` until the first receiver has 20 samples and `min_s` passed; samples each
    receiver's subscription (name -> (session, key expression)) got."""
    got = {name: [] for name in receivers}
    subs = [s.declare_subscriber(k, lambda sample, n=name: got[n].append(sample)) for name, (s, k) in receivers.items()]
    first = next(iter(receivers))
    pub = publisher.declare_publisher(key)
    start = time.monotonic()
    while time.monotonic() - start < timeout_s and (len(got[first]) < 20 or time.monotonic() - start < min_s):
        pub.put(b"payload")
        time.sleep(0.01)
    pub.undeclare()
    for s in subs:
        s.undeclare()
    return {n: len(v) for n, v in got.items()}


def test_nothing_listens_or_scouts_unless_told_and_the_config_file_keeps_its_settings(tmp_path, certs):
    cfg = zenoh_config()
    assert listen_endpoints(cfg) == []
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    # a file that says nothing about listening does not bring back zenoh's "tcp/[::]:0"
    f = write_config(tmp_path / "z.json5", tls_connect(certs))
    cfg = zenoh_config(config_file=f)
    assert listen_endpoints(cfg) == []
    assert json.loads(cfg.get_json("transport/link/tls/root_ca_certificate")) == str(certs / "ca.pem")
    # what the file asks for is kept; flags replace the file's endpoints
    f = write_config(tmp_path / "y.json5", {"mode": "client", "scouting": {"multicast": {"enabled": True}},
                                             "listen": {"endpoints": ["tcp/127.0.0.1:9"]}})
    cfg = zenoh_config(config_file=f)
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is True
    assert listen_endpoints(cfg) == ["tcp/127.0.0.1:9"]
    assert listen_endpoints(zenoh_config(listen=["tcp/127.0.0.1:10"], config_file=f)) == ["tcp/127.0.0.1:10"]


def test_listening_beyond_loopback_without_tls_or_authentication_warns(tmp_path, certs, caplog):
    with caplog.at_level(logging.WARNING, logger="streamcap.io.zenoh_transport"):
        zenoh_config(listen=["tcp/127.0.0.1:7447", "tcp/[::1]:7447"])
        assert not caplog.records
        zenoh_config(listen=["tcp/0.0.0.0:7447"])
        assert len(caplog.records) == 1 and "tcp/0.0.0.0:7447" in caplog.text and "neither TLS nor authentication" in caplog.text
        caplog.clear()
        zenoh_config(listen=["tls/0.0.0.0:7447"], config_file=write_config(tmp_path / "t.json5", tls_listen(certs)))
        dictionary = tmp_path / "users.txt"
        dictionary.write_text("viewer:secret\n")
        zenoh_config(listen=["tcp/0.0.0.0:7447"], config_file=write_config(
            tmp_path / "a.json5", {"transport": {"auth": {"usrpwd": {"dictionary_file": str(dictionary)}}}}))
        assert not caplog.records


def test_failing_endpoints_are_one_line_errors(tmp_path):
    with pytest.raises(ZenohConfigError, match="expected <protocol>/<address>:<port>"):
        zenoh_config(listen=["bogus-endpoint"])
    with pytest.raises(ZenohConfigError, match="999.1.1.1.*does not resolve"):
        zenoh_config(connect=["tcp/999.1.1.1:7447"])
    with pytest.raises(ZenohConfigError, match="nope.json5: file not found"):
        zenoh_config(config_file=tmp_path / "nope.json5")
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ZenohConfigError, match="bad.json5"):
        zenoh_config(config_file=bad)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(zenoh_config(listen=[endpoint])):
        with pytest.raises(ZenohStartError, match="Address already in use") as e:
            open_session(zenoh_config(listen=[endpoint]))
    assert ".rs" not in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ZenohStartError, match="Missing TLS private key") as e:
        open_session(zenoh_config(listen=[f"tls/127.0.0.1:{free_port()}"]))
    assert ".rs" not in str(e.value)


@pytest.mark.parametrize("args", [["--zenoh-listen", "bogus-endpoint"], ["--zenoh-listen", "tcp/999.1.1.1:7447"],
                                  ["--zenoh-listen", "PORT_IN_USE"]])
def test_demo_with_a_failing_endpoint_exits_nonzero_with_one_line(args):
    with open_session(zenoh_config(listen=[busy := f"tcp/127.0.0.1:{free_port()}"])):
        args = [busy if a == "PORT_IN_USE" else a for a in args]
        res = subprocess.run([sys.executable, "-m", "streamcap.cli", "demo", "--frames", "3", "--no-fit", "--quiet",
                              "--mcap", "", *args], cwd=REPO, capture_output=True, text=True, timeout=120)
    err = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.returncode == 1 and len(err) == 1 and err[0].startswith("streamcap demo: error: zenoh"), res.stderr
    assert ".rs" not in err[0] and "without Zenoh" not in res.stderr + res.stdout


def test_demo_connecting_elsewhere_does_not_also_listen():
    parse = build_parser().parse_args
    assert demo_config(parse(["demo"])).sinks.zenoh.listen == ["tcp/127.0.0.1:7447"]
    z = demo_config(parse(["demo", "--zenoh-connect", "tcp/127.0.0.1:7500", "--zenoh-mode", "client"])).sinks.zenoh
    assert z.listen == [] and z.connect == ["tcp/127.0.0.1:7500"] and z.mode == "client"


def test_tls_server_certificate_and_mutual_tls(tmp_path, certs):
    port = free_port()
    server = write_config(tmp_path / "server.json5", tls_listen(certs))
    with open_session(zenoh_config(listen=[f"tls/127.0.0.1:{port}"], mode="router", config_file=server)) as router:
        trusted = write_config(tmp_path / "trusted.json5", tls_connect(certs))
        with open_session(zenoh_config(connect=[f"tls/localhost:{port}"], mode="client", config_file=trusted)) as ok:
            # a client that does not trust the test CA cannot connect at all
            with pytest.raises(ZenohStartError, match="Unable to connect"):
                open_session(zenoh_config(connect=[f"tls/localhost:{port}"], mode="client"))
            assert deliveries(router, "streamcap/s/body/1", {"ok": (ok, "streamcap/s/body/*")})["ok"] >= 20
    port = free_port()
    server = write_config(tmp_path / "mtls.json5", tls_listen(certs, mtls=True))
    with open_session(zenoh_config(listen=[f"tls/127.0.0.1:{port}"], mode="router", config_file=server)) as router:
        with_cert = write_config(tmp_path / "viewer.json5", tls_connect(certs, cert="viewer"))
        with open_session(zenoh_config(connect=[f"tls/localhost:{port}"], mode="client", config_file=with_cert)) as ok:
            no_cert = write_config(tmp_path / "nocert.json5", tls_connect(certs))
            with pytest.raises(ZenohStartError, match="Unable to connect"):
                open_session(zenoh_config(connect=[f"tls/localhost:{port}"], mode="client", config_file=no_cert))
            assert deliveries(router, "streamcap/s/body/1", {"ok": (ok, "streamcap/s/body/*")})["ok"] >= 20


def acl_router_config(tmp_path: Path) -> Path:
    """usrpwd users engine / viewer / cam_a; the viewer may only receive body frames and
    liveliness, cam_a may only publish its own input key (and learn that the engine subscribes to input/*,
    or its publisher sends nothing); the engine may do everything."""
    dictionary = tmp_path / "users.txt"
    dictionary.write_text("engine:engine-secret\nviewer:viewer-secret\ncam_a:cam-secret\n")
    everything = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
                  "declare_liveliness_subscriber", "liveliness_query"]
    return write_config(tmp_path / "router.json5", {
        "transport": {"auth": {"usrpwd": {"dictionary_file": str(dictionary)}}},
        "access_control": {
            "enabled": True, "default_permission": "deny",
            "rules": [
                {"id": "engine", "messages": everything, "flows": ["ingress", "egress"], "permission": "allow",
                 "key_exprs": ["streamcap/**"]},
                {"id": "bodies", "messages": ["declare_subscriber", "put"], "flows": ["ingress", "egress"],
                 "permission": "allow", "key_exprs": ["streamcap/s/body/**"]},
                {"id": "own-camera", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
                 "key_exprs": ["streamcap/s/input/cam_a"]},
                {"id": "engine-subscribes", "messages": ["declare_subscriber"], "flows": ["egress"], "permission": "allow",
                 "key_exprs": ["streamcap/s/input/*"]},
            ],
            "subjects": [{"id": "engine", "usernames": ["engine"]}, {"id": "viewer", "usernames": ["viewer"]},
                         {"id": "cam_a", "usernames": ["cam_a"]}],
            "policies": [{"rules": ["engine"], "subjects": ["engine"]}, {"rules": ["bodies"], "subjects": ["viewer"]},
                         {"rules": ["own-camera", "engine-subscribes"], "subjects": ["cam_a"]}],
        },
    })


def test_password_and_access_control_through_a_router(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"

    def client(user, password):
        f = write_config(tmp_path / f"{user}-{password}.json5", usrpwd(user, password))
        return open_session(zenoh_config(connect=[endpoint], mode="client", config_file=f))

    with open_session(zenoh_config(listen=[endpoint], mode="router", config_file=acl_router_config(tmp_path))):
        with pytest.raises(ZenohStartError, match="Unable to connect"):
            client("viewer", "wrong-password")
        with pytest.raises(ZenohStartError, match="Unable to connect"):
            open_session(zenoh_config(connect=[endpoint], mode="client"))  # no credentials
        with client("engine", "engine-secret") as engine, client("viewer", "viewer-secret") as viewer, \
                client("engine", "engine-secret") as other_engine, client("cam_a", "cam-secret") as cam:
            queryable = engine.declare_queryable("streamcap/s/session", lambda q: q.reply("streamcap/s/session", b"config"))
            # the viewer receives body frames, not the session's other keys, and its `**` query gets nothing
            got = deliveries(engine, "streamcap/s/body/1", {"other engine": (other_engine, "streamcap/s/body/*"),
                                                             "viewer": (viewer, "streamcap/s/body/*")})
            assert got["other engine"] >= 20 and got["viewer"] >= 10, got
            got = deliveries(engine, "streamcap/s/stats", {"other engine": (other_engine, "streamcap/s/stats"),
                                                            "viewer": (viewer, "streamcap/s/**")})
            assert got["other engine"] >= 20 and got["viewer"] == 0, got
            assert wait_until(lambda: list(other_engine.get("streamcap/s/session", timeout=2)), 20)
            assert list(viewer.get("streamcap/**", timeout=2)) == []
            # a camera node publishes its own key only
            got = deliveries(cam, "streamcap/s/input/cam_a", {"engine": (engine, "streamcap/s/input/*")}, timeout_s=10.0)
            assert got["engine"] >= 20, got
            got = deliveries(cam, "streamcap/s/input/cam_b", {"engine": (engine, "streamcap/s/input/*")}, timeout_s=2.0)
            assert got["engine"] == 0, got
            queryable.undeclare()


def test_router_command_routes_between_clients_and_stops_on_sigterm(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "streamcap.cli", "router", "--listen", endpoint], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert "listening on " + endpoint in line, line + proc.stderr.read()
        with open_session(zenoh_config(connect=[endpoint], mode="client")) as a, \
                open_session(zenoh_config(connect=[endpoint], mode="client")) as b:
            assert deliveries(a, "streamcap/s/body/1", {"b": (b, "streamcap/s/body/*")})["b"] >= 20
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 143
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
