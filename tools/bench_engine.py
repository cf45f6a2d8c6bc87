"""Engine benchmark: frames/s, latency and memory for the demo scene (2 people x 8 views).

    .venv/bin/python tools/bench_engine.py [--frames 300] [--live-frames 300] [--memory-frames 10000]
                                           [--soak-restarts 4] [--fit both|off|on] [--outputs-frames 150] [--only-outputs]
                                           [--json out/bench_engine.json]
    .venv/bin/python tools/bench_engine.py --multihost [--live-frames 300] [--fit off] [--cpu-load N] [--json out/bench_multihost.json]

1. throughput: the replay policy, as fast as possible, MCAP + Zenoh sinks, with and without fitting;
2. latency: a live session over Zenoh on loopback — one publisher per camera at --fps, the
   engine's synchroniser, the live policy — measured from the last camera message of a frame to its
   published body frames (p50 / p99), with the frames the live policy dropped;
3. memory: resident set size while --memory-frames frames go through the engine (no fit, MCAP +
   Zenoh sinks): it must stay flat (bounded queues, history and metric windows);
4. live outputs' overhead: the same fitted replay with and without live Foxglove (a WebSocket
   client on loopback subscribed to every topic and reading) and VMC (a UDP receiver on loopback),
   alternated in this process (--outputs-frames each, 0: skip): the publish stage's p50 and mean
   difference (the budget: 1 ms per frame), the outputs' own write time per frame, frames/s.
5. input caps: one tracker step on a frame with N detections per view (copies of the scene's
   detections shifted by up to 100 px), N = 2, 32 and 64 (engine.max_people_per_view; 8 x 32 =
   engine.max_detections_per_frame): what a frame at the caps costs;
6. soak with restarts: a live engine (no fit) while a camera node (`streamcap cameras`, its own
   process) publishes the take and exits, --soak-restarts times: the engine's RSS after each
   restart must stay flat (it grew ~20 MB per restart while Zenoh shared memory was on).
--multihost instead: 8 camera nodes -> engine -> 3 clients, each its own process, through one
`streamcap router` with TLS on every link: frames/s delivered per client, camera -> client latency
p50/p99 (also after the first second, when the fitter's births are over), payload bytes per frame
per link, CPU per process (router, engine, the clients, the camera nodes), the engine's stage
times, the ticks it did not process (where drops fall) and, per tick of the first two seconds, its
stage times, its people's statuses and fit iterations from its recording (see multihost_run), and
the ticks after the first second where a person was refitted from its skeleton, and the ten slowest
ticks with the engine's stage times for them. --cpu-load N runs N
busy processes beside it for the whole run: a machine whose other work takes N cores' worth.

The scene is rendered once and played forward and backward (continuous motion) for longer runs.
"with fitting" uses `streamcap.engine.stages.create_fitter` (the engine's EngineFitter) when it exists; otherwise that row says the
fit stage passed triangulated keypoints through. Prints a table and writes JSON.
"""

from __future__ import annotations

import os

# As the CLI does: one BLAS thread (idle OpenBLAS workers spin and take a core from the fitter).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import asyncio
import json
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from streamcap.engine.config import FitConfig
from streamcap.engine.pipeline import Pipeline
from streamcap.session import skeleton_template
from streamcap.engine.stages import create_fitter, create_tracker
from streamcap.io.convert import body_frame_arrays, session_info_to_proto
from streamcap.io.sinks import Fanout, McapSink, ZenohSink
from streamcap.io.sources import FrameSource
from streamcap.console import run_tool


def ping_pong(frames, n: int, fps: float):
    """n frames: the take forward, backward, forward, ... renumbered with fresh timestamps."""
    order = list(range(len(frames))) + list(range(len(frames) - 2, 0, -1))
    for i in range(n):
        f = frames[order[i % len(order)]]
        yield replace(f, index=i, timestamp_ns=int(round(i * 1e9 / fps)))


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def offline_run(capture, n: int, fit: bool, fps: float, every: int = 0) -> dict:
    """Replay policy over n frames with MCAP + Zenoh sinks; RSS sampled every `every` frames."""
    import zenoh

    from streamcap.io.zenoh_transport import zenoh_config

    fitter, note = create_fitter(FitConfig(enabled=fit), rig=capture.rig)
    skeleton, _ = skeleton_template("default")
    info = session_info_to_proto("bench", 0, capture.rig, source="bench")
    samples = []

    def on_frame(result, metrics):
        if every and metrics.frames_out % every == 0:
            samples.append((metrics.frames_out, round(rss_mb(), 1)))

    with tempfile.TemporaryDirectory() as d, zenoh.open(zenoh_config()) as session:
        sinks = [McapSink(Path(d) / "bench.mcap", info, skeleton), ZenohSink(session, "bench", info, skeleton)]
        source = FrameSource(capture.rig, ping_pong(capture.frames, n, fps), "bench", total=n)
        pipeline = Pipeline(source, create_tracker(capture.rig), fitter, [Fanout(sinks, "bench", capture.rig.names)],
                            policy="replay", on_frame=on_frame)
        t0 = time.perf_counter()
        m = asyncio.run(pipeline.run())
        elapsed = time.perf_counter() - t0
    s = m.summary()
    return {"fit": note, "frames": m.frames_out, "fps": round(m.frames_out / elapsed, 1),
            "stage_ms_p50": {k: round(v, 2) for k, v in s["stage_ms_p50"].items()}, "rss_mb": samples}


def live_run(capture, n: int, fit: bool, fps: float) -> dict:
    """Cameras publishing on Zenoh loopback at fps; latency last camera message -> published."""
    import zenoh

    from streamcap.io.zenoh_transport import CameraPublisher, ZenohCameraSource, camera_message, zenoh_config

    fitter, note = create_fitter(FitConfig(enabled=fit), rig=capture.rig)
    skeleton, _ = skeleton_template("default")
    info = session_info_to_proto("benchlive", 0, capture.rig, source="bench")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    latencies = []

    def on_frame(result, metrics):
        latencies.append(result.timing.end_to_end_ms)

    def cameras(frames):
        with zenoh.open(zenoh_config(connect=[endpoint])) as s:
            pub = CameraPublisher(s, "benchlive", capture.rig.names)
            pub.wait_for_subscriber(30)
            t0 = time.time_ns()
            for i, f in enumerate(frames):
                ts = t0 + int(i * 1e9 / fps)
                for cam, dets in f.views.items():
                    pub.publish(cam, camera_message(cam, i, ts, dets))
                time.sleep(max(0.0, (t0 + (i + 1) * 1e9 / fps - time.time_ns()) / 1e9))
            pub.close()

    frames = list(ping_pong(capture.frames, n, fps))
    with zenoh.open(zenoh_config(listen=[endpoint])) as session:
        source = ZenohCameraSource(capture.rig, session, "benchlive", fps=fps, idle_timeout_s=1.0)
        sinks = [ZenohSink(session, "benchlive", info, skeleton, congestion="drop")]
        pipeline = Pipeline(source, create_tracker(capture.rig), fitter,
                            [Fanout(sinks, "benchlive", capture.rig.names, source.synchronizer.stats.snapshot)],
                            policy="live", queue_size=2, on_frame=on_frame)
        cam_thread = threading.Thread(target=cameras, args=(frames,))
        cam_thread.start()
        m = asyncio.run(pipeline.run())
        cam_thread.join()
    lat = np.asarray(latencies[10:] or latencies)  # the first frames include warm-up (imports, allocation)
    return {"fit": note, "fps_in": fps, "frames_in": n, "frames_out": m.frames_out,
            "dropped": dict(m.dropped) | {f"sync_{k}": v for k, v in source.synchronizer.stats.snapshot().items()},
            "latency_ms_p50": round(float(np.percentile(lat, 50)), 2), "latency_ms_p99": round(float(np.percentile(lat, 99)), 2)}


class TimedSink:
    """Wraps an EncodedSink and adds up the CPU time its writes take on the publish thread (thread
    time: the waits for the GIL that the fitter's thread holds are not the sink's cost)."""

    def __init__(self, sink) -> None:
        self.sink, self.write_s, self.frames = sink, 0.0, 0

    @property
    def dropped(self):
        return getattr(self.sink, "dropped", {})

    def write(self, result, encoded) -> None:
        t0 = time.thread_time()
        self.sink.write(result, encoded)
        self.write_s += time.thread_time() - t0
        self.frames += 1

    def write_stats(self, stats) -> None:
        self.sink.write_stats(stats)

    def close(self) -> None:
        self.sink.close()


def _foxglove_reader(port: int, subscribed: threading.Event, stop: threading.Event, counts: dict) -> None:
    """A Foxglove WebSocket client subscribed to every advertised topic, reading all it gets."""
    import websockets

    async def run():
        async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
            channels = []
            while len(channels) < 4:
                msg = json.loads(await ws.recv())
                if msg["op"] == "advertise":
                    channels += msg["channels"]
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": c["id"], "channelId": c["id"]} for c in channels]}))
            subscribed.set()
            while not stop.is_set():
                try:
                    data = await asyncio.wait_for(ws.recv(), 0.2)
                except (asyncio.TimeoutError, websockets.ConnectionClosed):
                    continue
                counts["messages"] = counts.get("messages", 0) + 1
                counts["bytes"] = counts.get("bytes", 0) + len(data)

    asyncio.run(run())


def udp_port_pair() -> list[socket.socket]:
    """Two UDP sockets bound to consecutive loopback ports (VMC: person k goes to PORT + k)."""
    for _ in range(50):
        a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        a.bind(("127.0.0.1", 0))
        b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            b.bind(("127.0.0.1", a.getsockname()[1] + 1))
            return [a, b]
        except OSError:
            a.close()
            b.close()
    raise RuntimeError("no two consecutive free UDP ports")


def live_outputs(capture, stop: threading.Event, counts: dict):
    """[FoxgloveLiveSink, VmcSink] with their receivers on loopback (a subscribed WebSocket client,
    a UDP socket) running in threads until `stop`; returns (sinks, threads)."""
    from streamcap.io.foxglove_live import FoxgloveLiveSink
    from streamcap.io.vmc import VmcSink

    fox = FoxgloveLiveSink("127.0.0.1", 0, "bench", capture.rig)
    receivers = udp_port_pair()
    vmc = VmcSink("127.0.0.1", receivers[0].getsockname()[1], max_people=2)  # person k -> PORT + k

    counts_lock = threading.Lock()

    def read_vmc(receiver):
        receiver.settimeout(0.2)
        while not stop.is_set():
            try:
                receiver.recv(65536)
            except (TimeoutError, socket.timeout):
                continue
            with counts_lock:  # two receivers count into one number
                counts["vmc_bundles"] = counts.get("vmc_bundles", 0) + 1
        receiver.close()

    subscribed = threading.Event()
    threads = [threading.Thread(target=_foxglove_reader, args=(fox.port, subscribed, stop, counts))]
    threads += [threading.Thread(target=read_vmc, args=(r,)) for r in receivers]
    for t in threads:
        t.start()
    subscribed.wait(30)
    return [fox, vmc], threads


def publish_overhead(capture, n: int, fps: float, repeats: int = 5) -> dict:
    """The publish stage alone over n recorded fitted frames: Fanout.write with no sink vs with the
    live outputs (receivers subscribed), alternated `repeats` times in this process; CPU ms per frame."""
    results = []
    fitter, _ = create_fitter(FitConfig(), rig=capture.rig)
    source = FrameSource(capture.rig, ping_pong(capture.frames, n, fps), "bench", total=n)
    pipeline = Pipeline(source, create_tracker(capture.rig), fitter, [Fanout([], "bench", capture.rig.names)], policy="replay",
                        on_frame=lambda r, m: results.append(r))
    asyncio.run(pipeline.run())
    stop, counts = threading.Event(), {}
    sinks, threads = live_outputs(capture, stop, counts)
    per_frame = {"without": [], "with": []}
    for _ in range(repeats):
        for label, fan in (("without", Fanout([], "bench", capture.rig.names)), ("with", Fanout(sinks, "bench", capture.rig.names))):
            t0 = time.thread_time()
            for r in results:
                fan.write(r)
            per_frame[label].append(1e3 * (time.thread_time() - t0) / len(results))
    dropped = {k: v for s in sinks for k, v in s.dropped.items()}
    stop.set()
    for s in sinks:
        s.close()
    for t in threads:
        t.join()
    best = {k: min(v) for k, v in per_frame.items()}  # the least disturbed pass of each
    return {"frames": len(results), "people_per_frame": round(np.mean([len(r.people) for r in results]), 2),
            "publish_cpu_ms_per_frame": {k: [round(x, 3) for x in v] for k, v in per_frame.items()},
            "added_cpu_ms_per_frame": round(best["with"] - best["without"], 3), "received": counts, "dropped": dropped}


def outputs_run(capture, n: int, fps: float, outputs: bool) -> dict:
    """Fitted replay over n frames with no other sink; outputs: live Foxglove + VMC, each with a
    receiver on loopback."""
    fitter, note = create_fitter(FitConfig(), rig=capture.rig)
    sinks, threads = [], []
    stop, counts = threading.Event(), {}
    if outputs:
        outs, threads = live_outputs(capture, stop, counts)
        sinks = [TimedSink(s) for s in outs]
    source = FrameSource(capture.rig, ping_pong(capture.frames, n, fps), "bench", total=n)
    pipeline = Pipeline(source, create_tracker(capture.rig), fitter, [Fanout(sinks, "bench", capture.rig.names)], policy="replay")
    t0 = time.perf_counter()
    m = asyncio.run(pipeline.run())
    elapsed = time.perf_counter() - t0
    stop.set()
    for t in threads:
        t.join()
    publish = np.asarray(m.stage["publish"].samples())
    out = {"outputs": outputs, "frames": m.frames_out, "fps": round(m.frames_out / elapsed, 2), "fit": note,
           "publish_ms_p50": round(float(np.percentile(publish, 50)), 3), "publish_ms_mean": round(float(publish.mean()), 3)}
    if outputs:
        out["write_cpu_ms_per_frame"] = {type(s.sink).__name__: round(1e3 * s.write_s / max(1, s.frames), 3) for s in sinks}
        out["received"] = dict(counts)
        out["dropped"] = {k: v for s in sinks for k, v in s.dropped.items()}
        for s in sinks:
            s.close()
    return out
MULTIHOST_CLIENT = r'''
import sys, signal, threading, time
from streamcap.io.schema import pb
from streamcap.io.zenoh_transport import open_session, zenoh_config
endpoint, config, session, out = sys.argv[1:5]
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *a: stop.set())
rows = []
with open_session(zenoh_config(connect=[endpoint], mode="client", config_file=config)) as z:
    def on_body(sample):
        payload = sample.payload.to_bytes()
        m = pb.BodyFrame.FromString(payload)
        rows.append(f"{time.time_ns()} {m.timestamp_ns} {m.frame_index} {m.track_id} {len(payload)}")
    sub = z.declare_subscriber(f"streamcap/{session}/body/*", on_body)
    print("connected", flush=True)
    stop.wait()
    sub.undeclare()
open(out, "w").write("\n".join(rows))
'''


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def multihost_run(n: int, fit: bool, fps: float, cameras: int = 8, clients: int = 3, cpu_load: int = 0) -> dict:
    """`cameras` camera nodes -> engine -> `clients` clients through one `streamcap router`
    process, every node a Zenoh client with its own TLS link (test CA from `streamcap certs`), on
    loopback. The router, the engine and each client are separate processes; the camera nodes are
    sessions of this process (eight more interpreters would spend the run starting up on a small
    machine). The take is recordings/demo.mcap (studio hug, 2 people x 8 views) played forward and
    backward to n ticks (`ping_pong`: continuous motion; a plain loop would teleport both people
    every 2 s and time the fitter's restarts instead of its streaming), published in step and
    stamped with each tick's time, so a client's latency is its arrival time minus the body frame's
    capture timestamp."""
    import subprocess

    from streamcap.io import recording as R
    from streamcap.io.certs import make_test_certificates
    from streamcap.io.convert import frame_from_proto
    from streamcap.io.zenoh_transport import CameraPublisher, camera_message, open_session, zenoh_config

    repo = Path(__file__).resolve().parents[1]
    take = repo / "recordings" / "demo.mcap"
    with R.RecordingReader(take) as reader:
        names = [c.name for c in reader.session_info().rig.cameras][:cameras]
        frames = list(ping_pong([frame_from_proto(m.message) for m in reader.messages(R.TOPIC_INPUT_FRAMES)], n, fps))
    camera_bytes = np.mean([len(camera_message(c, 0, 0, f.views.get(c, []))) for f in frames for c in names])
    # no thread settings of its own: the engine runs with what `streamcap run` sets (fit.threads, OpenBLAS)
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    env["PYTHONPATH"] = str(repo)
    py = sys.executable
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        make_test_certificates(d / "certs", hosts=["localhost", "127.0.0.1"], clients=[], days=1)
        tls = {"root_ca_certificate": str(d / "certs" / "ca.pem")}
        (d / "router.json5").write_text(json.dumps({"transport": {"link": {"tls": {
            "listen_certificate": str(d / "certs" / "server.pem"), "listen_private_key": str(d / "certs" / "server-key.pem")}}}}))
        (d / "node.json5").write_text(json.dumps({"transport": {"link": {"tls": tls}}}))
        endpoint = f"tls/127.0.0.1:{free_port()}"
        node = ["--zenoh-connect", endpoint, "--zenoh-mode", "client", "--zenoh-config", str(d / "node.json5")]
        procs = []

        def start(args, **kw):
            procs.append(subprocess.Popen([py, *args], cwd=repo, env=env, text=True, stderr=subprocess.DEVNULL, **kw))
            return procs[-1]

        try:
            # other work on the machine: busy processes at the same priority, for the whole run
            for _ in range(cpu_load):
                start(["-c", "while True: pass"], stdout=subprocess.DEVNULL)
            router = start(["-m", "streamcap.cli", "router", "--listen", endpoint, "--config", str(d / "router.json5")],
                           stdout=subprocess.PIPE)
            router.stdout.readline()
            engine = start(["-m", "streamcap.cli", "run", "--source", "zenoh", "--calibration", str(take), "--session", "bench",
                            "--quiet", "--mcap", str(d / "engine.mcap"), *([] if fit else ["--no-fit"]), *node,
                            "--set", "source.idle_timeout_s=2.0", "--set", f"source.fps={fps}"], stdout=subprocess.DEVNULL)
            outs = [d / f"client{i}.txt" for i in range(clients)]
            for out in outs:
                c = start(["-c", MULTIHOST_CLIENT, endpoint, str(d / "node.json5"), "bench", str(out)], stdout=subprocess.PIPE)
                c.stdout.readline()
            client_procs = procs[cpu_load + 2:]
            # camera nodes: one Zenoh client session (its own TLS link to the router) per camera,
            # publishing in step on the tick grid, stamped with each tick's time
            node_cfg = zenoh_config(connect=[endpoint], mode="client", config_file=d / "node.json5")
            sessions = [open_session(node_cfg) for _ in names]
            try:
                pubs = [CameraPublisher(sess, "bench", [c]) for sess, c in zip(sessions, names)]
                if not all(p_.wait_for_subscriber(180) for p_ in pubs):
                    raise RuntimeError("multihost: the engine did not subscribe within 180 s")
                t0 = time.time() + 0.5

                def camera_node(pub, cam):
                    for i in range(n):
                        at = t0 + i / fps
                        time.sleep(max(0.0, at - time.time()))
                        pub.publish(cam, camera_message(cam, i, int(at * 1e9), frames[i].views.get(cam, [])))

                threads = [threading.Thread(target=camera_node, args=(p_, c)) for p_, c in zip(pubs, names)]
                time.sleep(max(0.0, t0 - time.time()))
                watched = {"router": [router], "engine": [engine], "clients": client_procs}
                cpu0, wall0 = {k: [cpu_s(q.pid) for q in v] for k, v in watched.items()}, time.monotonic()
                nodes0 = time.process_time()
                for t in threads:
                    t.start()
                for t in threads:
                    t.join()
                for p_ in pubs:
                    p_.close()
            finally:
                for sess in sessions:
                    sess.close()
            wall = time.monotonic() - wall0
            cpu = {k: sum(cpu_s(q.pid) - c0 for q, c0 in zip(v, cpu0[k])) / wall for k, v in watched.items()}
            cpu["camera_nodes"] = (time.process_time() - nodes0) / wall
            engine.wait(timeout=120)
            for c in client_procs:
                c.terminate()
                c.wait(timeout=60)
        finally:
            for p_ in procs:
                if p_.poll() is None:
                    p_.kill()
                    p_.wait()
        with R.RecordingReader(d / "engine.mcap") as reader:
            stats = [m.message for m in reader.messages(R.TOPIC_STATS)][-1]
            processed = {m.message.frame_index for m in reader.messages(R.TOPIC_INPUT_FRAMES)}
            bodies = [{**body_frame_arrays(m.message), "iterations": m.message.quality.iterations}
                      for m in reader.messages(R.TOPIC_BODY)]
        rows = [np.loadtxt(out, dtype=np.int64, ndmin=2) if out.stat().st_size else np.zeros((0, 5), np.int64) for out in outs]
    lat = np.concatenate([(r[:, 0] - r[:, 1]) / 1e6 for r in rows])
    lat_steady = np.concatenate([(r[r[:, 2] >= 10, 0] - r[r[:, 2] >= 10, 1]) / 1e6 for r in rows])  # after warm-up
    # after the first second: the fitter's births (and the restarts the frames they made the live
    # policy drop bring about) are over; reported beside the whole run, not instead of it
    settled = int(fps)
    lat_settled = np.concatenate([(r[r[:, 2] >= settled, 0] - r[r[:, 2] >= settled, 1]) / 1e6 for r in rows])
    missing_settled = [len(set(range(settled, n)) - set(r[:, 2].tolist())) for r in rows]
    per_client_frames = [len(set(r[:, 2].tolist())) for r in rows]
    body_bytes = [r[:, 4].sum() / max(1, len(set(r[:, 2].tolist()))) for r in rows]
    dropped = {d_.reason: d_.count for d_ in stats.dropped_by_reason}
    # where the frames the engine did not process fall, and what its first frames cost: per tick of
    # the first `detail` ticks, the engine's stage times (ms, from its recording) and its people's statuses
    detail = min(n, 2 * int(fps))
    first = {}
    for b in bodies:
        if b["frame_index"] < detail:
            row = first.setdefault(b["frame_index"], {k: round(v / 1e6, 1) for k, v in b["latency_ns"].items()})
            row.setdefault("statuses", []).append(b["status"])
            row.setdefault("iterations", []).append(int(b["iterations"]))  # a birth or a restart: 15-17, a warm fit: 2
    stages = {s_.stage: [round(s_.p50_ns / 1e6, 2), round(s_.p99_ns / 1e6, 2)] for s_ in stats.latency}
    # the latest ticks (camera -> slowest client) with the engine's stage times for them: whether a
    # tail is the engine's (one stage) or the machine's (every stage, or none: the transport)
    worst: dict[int, float] = {}
    for r in rows:
        for arrived, captured, index in r[:, :3]:
            worst[int(index)] = max(worst.get(int(index), 0.0), (arrived - captured) / 1e6)
    engine_ms = {}
    for b in bodies:
        engine_ms.setdefault(b["frame_index"], {k: round(v / 1e6, 1) for k, v in b["latency_ns"].items()})
    slowest = sorted(worst, key=worst.get, reverse=True)[:10]
    return {"fit": "fitted" if fit else "no fit", "camera_nodes": len(names), "clients": clients, "fps_in": fps, "cpu_load": cpu_load,
            "ticks": n, "frames_processed": stats.frames_processed, "frames_delivered_per_client": per_client_frames,
            "delivered_fps_per_client": [round(f / (n / fps), 1) for f in per_client_frames], "dropped": dropped,
            "latency_ms_p50": round(float(np.percentile(lat_steady if len(lat_steady) else lat, 50)), 2),
            "latency_ms_p99": round(float(np.percentile(lat_steady if len(lat_steady) else lat, 99)), 2),
            "latency_ms_p99_every_tick": round(float(np.percentile(lat, 99)), 2),
            "after_first_second": {"latency_ms_p50": round(float(np.percentile(lat_settled, 50)), 2) if len(lat_settled) else None,
                                   "latency_ms_p99": round(float(np.percentile(lat_settled, 99)), 2) if len(lat_settled) else None,
                                   "ticks_not_delivered_per_client": missing_settled},
            "bytes_per_frame": {"camera_to_router_per_camera": int(camera_bytes),
                                "router_to_client": int(np.mean(body_bytes)) if body_bytes else 0},
            "router_cpu_percent_of_a_core": round(100 * cpu["router"], 1),
            # what each process (the 3 clients together) spent while the cameras published, and the
            # engine's own stage times over its last window (p50, p99 ms): where a frame's budget goes
            "cpu_percent_of_a_core": {k: round(100 * v, 1) for k, v in cpu.items()},
            "cpu_ms_per_tick": {k: round(1e3 * v / fps, 2) for k, v in cpu.items()},
            "engine_stage_ms_p50_p99": stages,
            "ticks_not_processed": sorted(set(range(n)) - processed),
            "ticks_not_delivered": sorted(set().union(*(set(range(n)) - set(r[:, 2].tolist()) for r in rows))),
            # fits from the skeleton after the first second (a warm fit: 2 iterations, a refit: 15-17):
            # a frame the engine could not keep up with makes the next prediction far off
            "refits_after_first_second": sorted({b["frame_index"] for b in bodies if b["frame_index"] >= settled and b["iterations"] > 5}),
            "slowest_ticks": [{"tick": i, "latency_ms": round(worst[i], 1), "engine_ms": engine_ms.get(i)} for i in slowest],
            "first_ticks": {i: first.get(i) for i in range(detail)}}


def cap_cost(capture, per_view: int, steps: int = 3) -> dict:
    """ms and peak RSS of a tracker step with `per_view` detections in every view."""
    from streamcap.frames import Detection2D

    rng = np.random.default_rng(0)
    tracker = create_tracker(capture.rig)
    tracker.step(capture.frames[0])  # warm-up (compiled kernels)
    times = []
    for i in range(1, steps + 1):
        frame = capture.frames[i]
        views = {}
        for cam, dets in frame.views.items():
            copies = [dets[k % len(dets)] for k in range(per_view)] if dets else []
            views[cam] = [Detection2D(np.column_stack([d.keypoints[:, :2] + rng.uniform(-100, 100, 2), d.keypoints[:, 2]]))
                          for d in copies]
        t0 = time.perf_counter()
        tracker.step(replace(frame, views=views))
        times.append((time.perf_counter() - t0) * 1000)
    return {"detections_per_view": per_view, "views": len(capture.rig), "ms_per_step": round(float(np.median(times)), 1),
            "rss_mb": round(rss_mb(), 1)}


def soak_restarts(capture, restarts: int, fps: float) -> dict:
    """Live engine (no fit, Zenoh + MCAP sinks); a `streamcap cameras` process publishes the take
    `restarts` times, one process after the other; engine RSS sampled after each."""
    import zenoh

    from streamcap.io.convert import frame_to_proto
    from streamcap.io.recording import TOPIC_INPUT_FRAMES, RecordingWriter
    from streamcap.io.zenoh_transport import ZenohCameraSource, zenoh_config

    fitter, note = create_fitter(FitConfig(enabled=False), rig=capture.rig)
    skeleton, _ = skeleton_template("default")
    info = session_info_to_proto("soak", 0, capture.rig, source="bench")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    samples = []
    with tempfile.TemporaryDirectory() as d:
        take = Path(d) / "take.mcap"
        with RecordingWriter(take, info) as w:
            for f in capture.frames:
                w.write(TOPIC_INPUT_FRAMES, frame_to_proto(f), f.timestamp_ns)
        with zenoh.open(zenoh_config(listen=[endpoint])) as session:
            source = ZenohCameraSource(capture.rig, session, "soak", fps=fps)
            sinks = [McapSink(Path(d) / "soak.mcap", info, skeleton), ZenohSink(session, "soak", info, skeleton, congestion="drop")]
            pipeline = Pipeline(source, create_tracker(capture.rig), fitter, [Fanout(sinks, "soak", capture.rig.names)],
                                policy="live", queue_size=2)

            def cameras():
                try:
                    for _ in range(restarts):
                        subprocess.run([sys.executable, "-m", "streamcap.cli", "cameras", str(take), "--session", "soak",
                                        "--fps", str(fps), "--zenoh-connect", endpoint, "--wait", "60"],
                                       check=True, stdout=subprocess.DEVNULL)
                        samples.append(round(rss_mb(), 1))
                finally:
                    pipeline.request_stop()

            cam_thread = threading.Thread(target=cameras)
            cam_thread.start()
            m = asyncio.run(pipeline.run())
            cam_thread.join()
    growth = round((samples[-1] - samples[0]) / max(1, len(samples) - 1), 2) if samples else float("nan")
    return {"restarts": restarts, "frames_out": m.frames_out, "rss_mb_after_each_restart": samples,
            "rss_growth_mb_per_restart": growth}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=300, help="frames per throughput run")
    p.add_argument("--live-frames", type=int, default=300, help="frames per live latency run")
    p.add_argument("--memory-frames", type=int, default=10_000, help="frames of the memory run (0: skip)")
    p.add_argument("--no-caps", action="store_true", help="skip the input-cap cost run")
    p.add_argument("--soak-restarts", type=int, default=4, help="camera node restarts of the soak (0: skip)")
    p.add_argument("--fps", type=float, default=30.0, help="camera rate of the live run")
    p.add_argument("--fit", choices=("both", "off", "on"), default="both", help="which fit settings to run")
    p.add_argument("--outputs-frames", type=int, default=150, help="frames per live-outputs overhead run (0: skip)")
    p.add_argument("--only-outputs", action="store_true", help="run only the live-outputs overhead comparison")
    p.add_argument("--json", default="out/bench_engine.json")
    p.add_argument("--multihost", action="store_true",
                   help="only the multi-host run: 8 camera nodes -> engine -> 3 clients through a TLS router (--live-frames ticks)")
    p.add_argument("--cpu-load", type=int, default=0, metavar="N", help="--multihost: N busy processes beside the run (a loaded machine)")
    args = p.parse_args(argv)
    if args.multihost:
        return multihost_main(args)

    import torch

    torch.set_num_threads(1)
    from streamcap.studio import render_scene

    capture = render_scene("hug", num_people=2, num_views=8, num_frames=150, seed=0)
    results = {"scene": "studio hug, 2 people x 8 views", "throughput": [], "live": []}
    for fit in () if args.only_outputs else {"both": (False, True), "off": (False,), "on": (True,)}[args.fit]:
        results["throughput"].append(offline_run(capture, args.frames, fit, args.fps))
        results["live"].append(live_run(capture, args.live_frames, fit, args.fps))
    if args.outputs_frames:
        results["publish_overhead"] = publish_overhead(capture, args.outputs_frames, args.fps)
        # alternated, twice each, so that load drifting on a shared machine hits both alike
        runs = [outputs_run(capture, args.outputs_frames, args.fps, outputs) for outputs in (False, True, False, True)]
        base = [r for r in runs if not r["outputs"]]
        withs = [r for r in runs if r["outputs"]]
        results["outputs"] = {
            "runs": runs,
            "publish_ms_p50_added": round(np.mean([r["publish_ms_p50"] for r in withs]) - np.mean([r["publish_ms_p50"] for r in base]), 3),
            "publish_ms_mean_added": round(np.mean([r["publish_ms_mean"] for r in withs]) - np.mean([r["publish_ms_mean"] for r in base]), 3),
            "fps_ratio": round(np.mean([r["fps"] for r in withs]) / np.mean([r["fps"] for r in base]), 3),
        }
    if args.memory_frames and not args.only_outputs:
        results["memory"] = offline_run(capture, args.memory_frames, False, args.fps, every=max(1, args.memory_frames // 10))
    if not args.no_caps and not args.only_outputs:
        results["caps"] = [cap_cost(capture, n) for n in (2, 32, 64)]
    if args.soak_restarts and not args.only_outputs:
        results["soak"] = soak_restarts(capture, args.soak_restarts, args.fps)

    print(f"\nstreamcap engine benchmark — {results['scene']}")
    print(f"{'run':38s} {'frames/s':>9s} {'p50 ms':>8s} {'p99 ms':>8s}  notes")
    for r in results["throughput"]:
        print(f"{'replay, as fast as possible':38s} {r['fps']:9.1f} {'':>8s} {'':>8s}  {r['fit']}; stage p50 ms {r['stage_ms_p50']}")
    for r in results["live"]:
        label = "live over Zenoh at %.0f fps" % r["fps_in"]
        print(f"{label:38s} {r['frames_out'] / (r['frames_in'] / r['fps_in']):9.1f} "
              f"{r['latency_ms_p50']:8.2f} {r['latency_ms_p99']:8.2f}  {r['fit']}; dropped {r['dropped'] or 'none'}")
    if "memory" in results:
        mem = results["memory"]["rss_mb"]
        print(f"memory over {args.memory_frames} frames (RSS MB at frame): {mem}")
        if len(mem) >= 3:
            later = [v for _, v in mem[len(mem) // 3:]]
            results["memory_growth_mb_after_first_third"] = round(max(later) - min(later), 1)
            print(f"RSS growth after the first third: {results['memory_growth_mb_after_first_third']} MB")
    if "outputs" in results:
        o = results["outputs"]
        print(f"\nlive outputs (Foxglove with a subscribed client + VMC), fitted replay, {args.outputs_frames} frames per run:")
        po = results["publish_overhead"]
        print(f"publish stage alone, {po['frames']} recorded fitted frames ({po['people_per_frame']} people/frame), CPU ms/frame "
              f"per pass: without {po['publish_cpu_ms_per_frame']['without']}, with {po['publish_cpu_ms_per_frame']['with']}")
        print(f"  -> the outputs add {po['added_cpu_ms_per_frame']:.3f} ms CPU per frame (best passes; budget 1 ms); "
              f"received {po['received']}, dropped {po['dropped'] or 'none'}")
        print(f"{'full pipeline run':22s} {'frames/s':>9s} {'publish p50 ms':>15s} {'publish mean ms':>16s}  outputs' write CPU ms/frame")
        for r in o["runs"]:
            print(f"{'with outputs' if r['outputs'] else 'without':22s} {r['fps']:9.2f} {r['publish_ms_p50']:15.3f} "
                  f"{r['publish_ms_mean']:16.3f}  {r.get('write_cpu_ms_per_frame', '')} {r.get('received', '')}")
        print(f"added per frame: publish p50 {o['publish_ms_p50_added']:+.3f} ms, mean {o['publish_ms_mean_added']:+.3f} ms "
              f"(budget 1 ms); frames/s ratio {o['fps_ratio']}")
    for r in results.get("caps", []):
        print(f"tracker step, {r['detections_per_view']} detections/view x {r['views']} views: {r['ms_per_step']} ms "
              f"(RSS {r['rss_mb']} MB)")
    if "soak" in results:
        soak = results["soak"]
        print(f"soak, camera node restarted {soak['restarts']} times ({soak['frames_out']} frames): RSS MB after each "
              f"{soak['rss_mb_after_each_restart']}, growth {soak['rss_growth_mb_per_restart']} MB per restart")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(f"wrote {out}")
    return 0


def multihost_main(args) -> int:
    runs = [multihost_run(args.live_frames, fit, args.fps, cpu_load=args.cpu_load) for fit in {"both": (False, True), "off": (False,), "on": (True,)}[args.fit]]
    print("\nstreamcap multi-host benchmark — 8 camera nodes -> engine -> 3 clients, one TLS router, loopback, 2 people"
          + (f", {args.cpu_load} busy processes beside it" if args.cpu_load else ""))
    print(f"{'run':10s} {'ticks':>6s} {'processed':>9s} {'fps/client':>18s} {'p50 ms':>7s} {'p99 ms':>7s} "
          f"{'B/cam msg':>9s} {'B/frame out':>11s} {'router CPU':>10s}  dropped")
    for r in runs:
        print(f"{r['fit']:10s} {r['ticks']:6d} {r['frames_processed']:9d} {str(r['delivered_fps_per_client']):>18s} "
              f"{r['latency_ms_p50']:7.1f} {r['latency_ms_p99']:7.1f} {r['bytes_per_frame']['camera_to_router_per_camera']:9d} "
              f"{r['bytes_per_frame']['router_to_client']:11d} {r['router_cpu_percent_of_a_core']:9.1f}%  {r['dropped'] or 'none'}")
    print("\nafter the first second; CPU per tick (ms; the budget is 2 cores x 1000/fps), engine stages p50/p99 ms")
    for r in runs:
        a = r["after_first_second"]
        print(f"{r['fit']:10s} p50 {a['latency_ms_p50']} p99 {a['latency_ms_p99']} not delivered {a['ticks_not_delivered_per_client']}  "
              f"CPU {r['cpu_ms_per_tick']} (sum {sum(r['cpu_ms_per_tick'].values()):.1f})  stages {r['engine_stage_ms_p50_p99']}")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    for r in runs:
        print(f"{r['fit']:10s} ticks not processed {r['ticks_not_processed']}, not delivered to some client {r['ticks_not_delivered']}, "
              f"refitted after the first second {r['refits_after_first_second']}")
        print(f"{r['fit']:10s} slowest ticks (camera -> client ms): " + ", ".join(f"{t['tick']}: {t['latency_ms']}" for t in r["slowest_ticks"][:5]))
    out.write_text(json.dumps({"multihost": runs}, indent=2))
    print(f"wrote {out} (target: no drops at 30 fps, p99 <= 50 ms)")
    return 0


if __name__ == "__main__":
    sys.exit(run_tool("tools/bench_engine.py", main))
