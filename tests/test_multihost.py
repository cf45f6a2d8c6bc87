"""streamcap as real hosts: network namespaces joined by veth pairs, every node a separate process
in its own namespace, talking Zenoh over TLS (mutual) with user/password authentication, and an
access-controlled edge router for the client's segment (topology (c) of README "Deploying across
machines"):

    segment A (10.201.1-4.0/24)                         segment B (10.201.6.0/24)
    cam_a (8 cameras' first half) --\\
    cam_b (second half) -------------+-- router r1 ---- router r2 (ACL) ---- client, intruders
    engine --------------------------/   (10.201.5.0/24 between the routers)

Checked: the client receives every body frame the engine recorded, in order and equal; a client
without a certificate, with a wrong password or outside the ACL gets nothing while the session
goes on; a camera host's link down for 2 s is survived and counted; a camera node and the client
killed and restarted rejoin; router r1 restarting does not end the engine and the session
resumes. The faults come one after the other, each once the previous one's recovery is seen (a
monitor on the engine's host sees the cameras' messages reach router r1; the client sees body
frames), and the take ends when the scenario is through, so a slow machine stretches the take
instead of failing it. Root only (it makes namespaces); everything it made is removed, also on
failure. Each node's output is in its log file under the test's tmp_path: the engine's has its
status line, its summary with the drop counts, and every thread's stack if it hangs when stopped
(MULTIHOST_RUST_LOG=zenoh=info for Zenoh's own log). About 45-100 s on a loaded 2-core machine.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from conftest import wait_until
from streamcap.io import recording as R
from streamcap.io.certs import make_test_certificates
from streamcap.io.schema import pb

REPO = Path(__file__).resolve().parents[1]
TAKE = REPO / "recordings" / "demo.mcap"
SESSION = "mh"
FPS = 30.0
PORT = 7447
MAX_TAKE_S = 150.0  # the camera nodes' --frames: a ceiling; the test ends the take once every fault is through
LEAD_S = 5.0  # tick 0 this long after the engine subscribes (a node that is not up by then joins at the current tick)
LINK_DOWN_S = 2.0  # the camera host's outage
STEADY_S = 1.0  # camera time with every view between one fault's recovery and the next fault

# host -> (subnet index, router it hangs from); router r2 hangs from r1 on subnet 5
HOSTS = {"cam_a": (1, "r1"), "cam_b": (2, "r1"), "engine": (3, "r1"), "r2": (5, "r1"), "client": (6, "r2")}


def addr(subnet: int, host: int) -> str:
    return f"10.201.{subnet}.{host}"


R1 = f"tls/{addr(1, 1)}:{PORT}"  # cameras and engine reach r1 on their own link's address
R1_FOR = {name: f"tls/{addr(subnet, 1)}:{PORT}" for name, (subnet, up) in HOSTS.items() if up == "r1"}
R2 = f"tls/{addr(6, 1)}:{PORT}"

PROBE_SCRIPT = r'''
import sys
from streamcap.io.zenoh_transport import open_session, wait_until, zenoh_config
endpoint, config, key = sys.argv[1:4]
with open_session(zenoh_config(connect=[endpoint], mode="client", config_file=config)) as z:
    pub = z.declare_publisher(key)
    print("engine subscribed" if wait_until(lambda: pub.matching_status.matching, 180.0) else "no engine", flush=True)
'''

MONITOR_SCRIPT = r'''
import sys, threading, time
from streamcap.io.schema import pb
from streamcap.io.zenoh_transport import open_session, zenoh_config
endpoint, config, session = sys.argv[1:4]
last = {}  # camera -> capture time of its last line: one line per camera every 0.25 s of capture time
lock = threading.Lock()
def on_input(sample):
    camera = str(sample.key_expr).rsplit("/", 1)[-1]
    ts = pb.MultiViewFrame.FromString(sample.payload.to_bytes()).timestamp_ns
    with lock:
        if ts - last.get(camera, 0) >= 250_000_000:
            last[camera] = ts
            print(f"input {camera} {ts}", flush=True)
with open_session(zenoh_config(connect=[endpoint], mode="client", config_file=config)) as z:
    sub = z.declare_subscriber(f"streamcap/{session}/input/*", on_input)
    print("monitoring", flush=True)
    threading.Event().wait()
'''

CLIENT_SCRIPT = r'''
import sys, signal, threading
from streamcap.io.schema import pb
from streamcap.io.zenoh_transport import open_session, zenoh_config
endpoint, config, session, out, query = sys.argv[1:6]
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *a: stop.set())
try:
    z = open_session(zenoh_config(connect=[endpoint], mode="client", config_file=config))
except Exception as e:
    print(f"refused: {e}", flush=True)
    sys.exit(3)
with z, open(out, "w") as f:
    lock = threading.Lock()
    def on_body(sample):
        m = pb.BodyFrame.FromString(sample.payload.to_bytes())
        with lock:
            f.write(f"{m.frame_index} {m.track_id} {m.timestamp_ns} {sample.payload.to_bytes().hex()}\n")
            f.flush()
    sub = z.declare_subscriber(f"streamcap/{session}/body/*", on_body)
    print("connected", flush=True)
    while not stop.wait(0.2):
        if query == "query":
            replies = [r for r in z.get("streamcap/**", timeout=1.0) if r.ok is not None]
            with lock:
                f.write(f"query {len(replies)}\n")
                f.flush()
    sub.undeclare()
'''


def sh(*cmd: str) -> None:
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {res.stderr.strip()}")


class Net:
    """Namespaces + veth pairs; `close` removes every namespace it made (their links go with them)."""

    def __init__(self) -> None:
        self.tag = uuid.uuid4().hex[:6]
        self.made: list[str] = []

    def ns(self, name: str) -> str:
        return f"sc{self.tag}-{name}"

    def build(self) -> None:
        for name in ("r1", *HOSTS):
            sh("ip", "netns", "add", self.ns(name))
            self.made.append(self.ns(name))
            sh("ip", "-n", self.ns(name), "link", "set", "lo", "up")
        for name, (subnet, up) in HOSTS.items():
            down, upns = self.ns(name), self.ns(up)
            host_if = "uplink" if name == "r2" else "eth0"
            sh("ip", "-n", upns, "link", "add", f"d{subnet}", "type", "veth", "peer", "name", host_if, "netns", down)
            sh("ip", "-n", upns, "addr", "add", f"{addr(subnet, 1)}/24", "dev", f"d{subnet}")
            sh("ip", "-n", down, "addr", "add", f"{addr(subnet, 2)}/24", "dev", host_if)
            sh("ip", "-n", upns, "link", "set", f"d{subnet}", "up")
            sh("ip", "-n", down, "link", "set", host_if, "up")

    def close(self) -> None:
        for ns in reversed(self.made):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)
        self.made.clear()


class Node:
    """One process in a namespace; its output (stdout and stderr) goes to its log file, where
    `wait_line` looks (a pipe nobody reads could fill and stall the process)."""

    def __init__(self, net: Net, host: str, args: list[str], cwd: Path, log: Path) -> None:
        env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1", PYTHONFAULTHANDLER="1", OMP_NUM_THREADS="1",
                   OPENBLAS_NUM_THREADS="1",
                   RUST_LOG=os.environ.get("MULTIHOST_RUST_LOG", "zenoh=warn"))
        self.log = log
        with open(log, "w") as f:
            self.proc = subprocess.Popen(["ip", "netns", "exec", net.ns(host), sys.executable, *args], cwd=cwd, env=env,
                                         stdout=f, stderr=subprocess.STDOUT, text=True)

    def wait_line(self, text: str, timeout_s: float = 120.0) -> str:
        deadline = time.monotonic() + timeout_s
        while True:
            lines = [line for line in self.log.read_text().splitlines() if text in line]
            if lines:
                return lines[0]
            if self.proc.poll() is not None or time.monotonic() > deadline:
                lines = [line for line in self.log.read_text().splitlines() if text in line]
                if lines:
                    return lines[0]
                raise AssertionError(f"no {text!r} from {self.proc.args[4:]} (exit {self.proc.returncode}); "
                                     f"output: {self.log.read_text()[-2000:]}")
            time.sleep(0.1)

    def stop(self, sig=signal.SIGTERM, timeout_s: float = 60.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:  # hung: SIGABRT makes faulthandler log every thread's stack
                self.proc.send_signal(signal.SIGABRT)
                try:
                    self.proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait()
        return self.proc.returncode


def tls(certs: Path, name: str, listen: bool = False) -> dict:
    t = {"root_ca_certificate": str(certs / "ca.pem"), "enable_mtls": True,
         "connect_certificate": str(certs / f"{name}.pem"), "connect_private_key": str(certs / f"{name}-key.pem")}
    if listen:
        t.update(listen_certificate=str(certs / "server.pem"), listen_private_key=str(certs / "server-key.pem"))
    return t


def write_configs(d: Path, certs: Path) -> dict[str, Path]:
    users = {"engine": "engine-pw", "cam_a": "cam-a-pw", "cam_b": "cam-b-pw", "r2": "r2-pw", "viewer": "viewer-pw",
             "outsider": "outsider-pw"}
    (d / "r1-users.txt").write_text("".join(f"{u}:{users[u]}\n" for u in ("engine", "cam_a", "cam_b", "r2")))
    (d / "r2-users.txt").write_text("".join(f"{u}:{users[u]}\n" for u in ("viewer", "outsider")))
    everything = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
                  "declare_liveliness_subscriber", "liveliness_query"]
    configs = {
        "r1": {"listen": {"endpoints": [f"tls/0.0.0.0:{PORT}"]}, "transport": {
            "link": {"tls": tls(certs, "r2", listen=True)}, "auth": {"usrpwd": {"dictionary_file": str(d / "r1-users.txt")}}}},
        # the edge router: authenticated to r1 as user r2; enforces the ACL for its segment
        "r2": {"listen": {"endpoints": [f"tls/{addr(6, 1)}:{PORT}"]}, "connect": {"endpoints": [f"tls/{addr(5, 1)}:{PORT}"]},
               "transport": {"link": {"tls": tls(certs, "r2", listen=True)},
                             "auth": {"usrpwd": {"user": "r2", "password": users["r2"], "dictionary_file": str(d / "r2-users.txt")}}},
               "access_control": {
                   "enabled": True, "default_permission": "deny",
                   "rules": [{"id": "uplink", "messages": everything, "flows": ["ingress", "egress"], "permission": "allow",
                              "key_exprs": ["streamcap/**"]},
                             {"id": "bodies", "messages": ["declare_subscriber", "put"], "flows": ["ingress", "egress"],
                              "permission": "allow", "key_exprs": [f"streamcap/{SESSION}/body/**"]}],
                   "subjects": [{"id": "uplink", "interfaces": ["uplink"]}, {"id": "viewer", "usernames": ["viewer"]}],
                   "policies": [{"rules": ["uplink"], "subjects": ["uplink"]}, {"rules": ["bodies"], "subjects": ["viewer"]}]}},
    }
    for name in ("engine", "cam_a", "cam_b"):
        configs[name] = {"transport": {"link": {"tls": tls(certs, name)}, "auth": {"usrpwd": {"user": name, "password": users[name]}}}}
    configs["viewer"] = {"transport": {"link": {"tls": tls(certs, "viewer")}, "auth": {"usrpwd": {"user": "viewer", "password": users["viewer"]}}}}
    configs["outsider"] = {"transport": {"link": {"tls": tls(certs, "outsider")}, "auth": {"usrpwd": {"user": "outsider", "password": users["outsider"]}}}}
    configs["wrong-password"] = {"transport": {"link": {"tls": tls(certs, "viewer")}, "auth": {"usrpwd": {"user": "viewer", "password": "guess"}}}}
    configs["no-cert"] = {"transport": {"link": {"tls": {"root_ca_certificate": str(certs / "ca.pem")}},
                                        "auth": {"usrpwd": {"user": "viewer", "password": users["viewer"]}}}}
    paths = {}
    for name, c in configs.items():
        paths[name] = d / f"{name}.json5"
        paths[name].write_text(json.dumps(c, indent=2))
    return paths


def received(path: Path) -> tuple[list[tuple[int, int, int, bytes]], list[int]]:
    """(frame_index, track_id, timestamp_ns, payload) per body sample, and the query reply counts."""
    bodies, queries = [], []
    for line in path.read_text().splitlines() if path.exists() else []:
        parts = line.split()
        if parts[0] == "query":
            queries.append(int(parts[1]))
        elif len(parts) == 4:
            bodies.append((int(parts[0]), int(parts[1]), int(parts[2]), bytes.fromhex(parts[3])))
    return bodies, queries


def inputs_seen(log: Path) -> dict[str, int]:
    """camera -> the latest capture time (ns) the monitor saw of it."""
    seen: dict[str, int] = {}
    for line in log.read_text().splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] == "input":
            seen[parts[1]] = max(seen.get(parts[1], 0), int(parts[2]))
    return seen


def at(t: float) -> None:
    """Until wall-clock time t (the length of a fault)."""
    time.sleep(max(0.0, t - time.time()))


@pytest.fixture
def net():
    if os.geteuid() != 0:
        pytest.skip("needs root: it creates network namespaces and veth pairs")
    if shutil.which("ip") is None:
        pytest.skip("needs the ip command (iproute2)")
    probe = subprocess.run(["ip", "netns", "add", f"scprobe{os.getpid()}"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"network namespaces unavailable: {probe.stderr.strip()}")
    subprocess.run(["ip", "netns", "del", f"scprobe{os.getpid()}"], capture_output=True)
    if not TAKE.exists():
        pytest.skip(f"{TAKE} is missing")
    n = Net()
    try:
        n.build()
        yield n
    finally:
        n.close()


def test_hosts_in_namespaces_through_routers_with_faults(net, tmp_path):
    certs = tmp_path / "certs"
    make_test_certificates(certs, hosts=[addr(s, 1) for s in (1, 2, 3, 5, 6)],
                           clients=["engine", "cam_a", "cam_b", "r2", "viewer", "outsider"], days=2)
    cfg = write_configs(tmp_path, certs)
    with R.RecordingReader(TAKE) as take:
        cams = [c.name for c in take.session_info().rig.cameras]
    half = {"cam_a": cams[: len(cams) // 2], "cam_b": cams[len(cams) // 2:]}
    mcap = tmp_path / "engine.mcap"
    nodes: list[Node] = []

    def start(host: str, args: list[str], log: str) -> Node:
        node = Node(net, host, args, tmp_path, tmp_path / f"{log}.log")
        nodes.append(node)
        return node

    def router(n: int) -> Node:
        return start("r1", ["-m", "streamcap.cli", "router", "--config", str(cfg["r1"])], f"r1-{n}")

    def camera(name: str, start_at: float, n: int) -> Node:
        return start(name, ["-m", "streamcap.cli", "cameras", str(TAKE), "--session", SESSION, "--cameras", ",".join(half[name]),
                            "--fps", str(FPS), "--frames", str(int(MAX_TAKE_S * FPS)), "--start-at", str(start_at), "--wait", "120",
                            "--zenoh-connect", R1_FOR[name], "--zenoh-mode", "client", "--zenoh-config", str(cfg[name])],
                     f"{name}-{n}")

    def client(config: str, out: str, query: bool = False) -> Node:
        return start("client", ["-c", CLIENT_SCRIPT, R2, str(cfg[config]), SESSION, str(tmp_path / out),
                                "query" if query else "-"], out)

    try:
        r1 = router(1)
        r1.wait_line("listening on")
        r2 = start("r2", ["-m", "streamcap.cli", "router", "--config", str(cfg["r2"])], "r2")
        r2.wait_line("listening on")
        engine = start("engine", ["-m", "streamcap.cli", "run", "--source", "zenoh", "--calibration", str(TAKE),
                                  "--session", SESSION, "--no-fit", "--mcap", str(mcap),
                                  "--zenoh-connect", R1_FOR["engine"], "--zenoh-mode", "client", "--zenoh-config", str(cfg["engine"]),
                                  "--set", "sinks.zenoh.congestion=\"block\"", "--set", "source.idle_timeout_s=0"], "engine")
        viewer = client("viewer", "viewer-1")
        outsider = client("outsider", "outsider", query=True)
        refused = [client("no-cert", "no-cert"), client("wrong-password", "wrong-password")]
        viewer.wait_line("connected")
        outsider.wait_line("connected")
        for node in refused:
            assert node.proc.wait(timeout=120) == 3 and "Unable to connect" in node.wait_line("refused")
        # tick 0 comes once the engine subscribes (a probe on cam_a's host sees it) and the camera
        # nodes had time to start; a node that is not up by then joins at the current tick
        probe = start("cam_a", ["-c", PROBE_SCRIPT, R1_FOR["cam_a"], str(cfg["cam_a"]), f"streamcap/{SESSION}/input/{cams[0]}"],
                      "probe")
        probe.wait_line("engine subscribed", timeout_s=180)
        # the monitor, on the engine's host, sees what reaches r1 from the cameras: each fault's
        # recovery is waited for there, and on the client, before the next fault
        monitor = start("engine", ["-c", MONITOR_SCRIPT, R1_FOR["engine"], str(cfg["engine"]), SESSION], "monitor")
        monitor.wait_line("monitoring")

        def views_back(cameras: list[str], after_s: float, what: str) -> None:
            wait_until(lambda: all(inputs_seen(monitor.log).get(c, 0) > after_s * 1e9 for c in cameras),
                       f"{what}: messages of {cameras} captured after {after_s - t0:.1f} s", timeout_s=120, poll_s=0.1)

        def bodies_after(path: Path, after_s: float, what: str) -> None:
            wait_until(lambda: any(ts > after_s * 1e9 for _, _, ts, _ in received(path)[0]), what, timeout_s=120, poll_s=0.1)

        t0 = time.time() + LEAD_S  # tick 0 of the rig
        cam_a, cam_b = camera("cam_a", t0, 1), camera("cam_b", t0, 1)
        views_back(cams, t0 + STEADY_S, "the camera nodes' start")
        # a few seconds of every view at the client before the first fault
        wait_until(lambda: len(received(tmp_path / "viewer-1")[0]) >= 2 * 2 * 30, "3 s of body frames at the client", timeout_s=120,
                   poll_s=0.1)

        # fault 1: cam_a's host link down for 2 s
        sh("ip", "-n", net.ns("cam_a"), "link", "set", "eth0", "down")
        link_down = time.time()
        at(link_down + LINK_DOWN_S)
        sh("ip", "-n", net.ns("cam_a"), "link", "set", "eth0", "up")
        link_up = time.time()
        views_back(half["cam_a"], link_up + STEADY_S, "cam_a's link back")
        # fault 2: the cam_b node killed and restarted (it joins at the rig's current tick)
        camera_killed = time.time()
        assert cam_b.stop(signal.SIGKILL) == -signal.SIGKILL
        cam_b_back = camera("cam_b", t0, 2)
        assert "publishing ticks 0.." not in cam_b_back.wait_line("publishing ticks")
        cam_b_restarted = time.time()
        views_back(half["cam_b"], cam_b_restarted + STEADY_S, "the restarted camera node")
        # fault 3: the client killed and restarted
        assert viewer.stop(signal.SIGKILL) == -signal.SIGKILL
        viewer_back = client("viewer", "viewer-2")
        viewer_back.wait_line("connected")
        bodies_after(tmp_path / "viewer-2", time.time(), "the restarted client's body frames")
        # fault 4: router r1 restarted
        assert r1.stop(signal.SIGTERM) == 143
        router_down = time.time()
        r1_back = router(2)
        r1_back.wait_line("listening on")
        router_back = time.time()
        views_back(cams, router_back + STEADY_S, "every camera through the restarted router")
        bodies_after(tmp_path / "viewer-2", router_back + STEADY_S, "body frames through the restarted router")
        assert engine.proc.poll() is None, "the engine ended when the router restarted"
        # the take ends: the camera nodes stop; once the last frames reached the client, the engine
        # is interrupted and closes its recording
        assert cam_a.stop(signal.SIGTERM) == 143 and cam_b_back.stop(signal.SIGTERM) == 143
        last_input_s = min(inputs_seen(monitor.log)[c] for c in cams) / 1e9
        bodies_after(tmp_path / "viewer-2", last_input_s - 1.0, "the take's last body frames at the client")
        assert engine.proc.poll() is None, "the engine ended by itself"
        assert engine.stop(signal.SIGINT, timeout_s=60) in (0, 130), (tmp_path / "engine.log").read_text()[-6000:]
        viewer_back.stop()
        outsider.stop()
    finally:
        for node in nodes:  # the engine interrupted, so its log ends with its summary and drop counts
            node.stop(signal.SIGINT if node.log.name == "engine.log" else signal.SIGKILL, timeout_s=30)

    with R.RecordingReader(mcap) as reader:
        recorded = [(m.message.frame_index, m.message.track_id, m.message.timestamp_ns, m.message)
                    for m in reader.messages(R.TOPIC_BODY)]
        inputs = [(m.message.timestamp_ns, {v.camera for v in m.message.views if v.detections}) for m in reader.messages(R.TOPIC_INPUT_FRAMES)]
        stats = [m.message for m in reader.messages(R.TOPIC_STATS)][-1]

    # every body frame the engine recorded before the first fault reached the client, in order and equal
    before_fault = [r for r in recorded if r[2] < link_down * 1e9]
    got = [(f, t, ts, pb.BodyFrame.FromString(p)) for f, t, ts, p in received(tmp_path / "viewer-1")[0] if ts < link_down * 1e9]
    assert len(before_fault) >= 2 * 30, f"only {len(before_fault)} body frames before the first fault"
    assert [(f, t) for f, t, _, _ in got] == [(f, t) for f, t, _, _ in before_fault]
    assert all(a[3] == b[3] for a, b in zip(got, before_fault))
    # intruders got nothing while the session went on
    bodies, queries = received(tmp_path / "outsider")
    assert bodies == [] and queries and set(queries) == {0}
    # a camera host's 2 s outage: the other node's views go on, the gap is counted, then all views are back
    during = [views for ts, views in inputs if link_down * 1e9 + 0.5e9 < ts < link_up * 1e9 - 0.2e9]
    assert during and all(not views & set(half["cam_a"]) for views in during)
    assert any(views >= set(cams) for ts, views in inputs if link_up * 1e9 < ts < camera_killed * 1e9)
    gap = {r.reason: r.count for r in (*stats.dropped_by_reason, *stats.rejected_by_reason)}
    assert sum(n for reason, n in gap.items() if any(c in reason for c in half["cam_a"]) or "missing" in reason) > 0, gap
    # the restarted camera node and the restarted router: all eight views again afterwards
    assert any(views >= set(half["cam_b"]) for ts, views in inputs if ts > cam_b_restarted * 1e9)
    assert any(views >= set(cams) for ts, views in inputs if ts > router_back * 1e9)
