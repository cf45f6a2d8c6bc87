"""Engine benchmark: frames/s, latency and memory for the demo scene (2 people x 8 views).

    .venv/bin/python tools/bench_engine.py [--frames 300] [--live-frames 300] [--memory-frames 10000]
                                           [--fit both|off|on] [--json out/bench_engine.json]

1. throughput: the replay policy, as fast as possible, MCAP + Zenoh sinks, with and without fitting;
2. latency: a live session over Zenoh on loopback — one publisher per camera at --fps, the
   engine's synchroniser, the live policy — measured from the last camera message of a frame to its
   published body frames (p50 / p99), with the frames the live policy dropped;
3. memory: resident set size while --memory-frames frames go through the engine (no fit, MCAP +
   Zenoh sinks): it must stay flat (bounded queues, history and metric windows).

The scene is rendered once and played forward and backward (continuous motion) for longer runs.
"with fitting" uses `streamcap.fitting.create_fitter` when it exists; otherwise that row says the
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
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from streamcap.engine.config import FitConfig
from streamcap.engine.pipeline import Pipeline
from streamcap.engine.session import skeleton_template
from streamcap.engine.stages import create_fitter, create_tracker
from streamcap.io.convert import session_info_to_proto
from streamcap.io.sinks import Fanout, McapSink, ZenohSink
from streamcap.io.sources import FrameSource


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
                            [Fanout(sinks, "benchlive", capture.rig.names, lambda: dict(source.synchronizer.stats.dropped))],
                            policy="live", queue_size=2, on_frame=on_frame)
        cam_thread = threading.Thread(target=cameras, args=(frames,))
        cam_thread.start()
        m = asyncio.run(pipeline.run())
        cam_thread.join()
    lat = np.asarray(latencies[10:] or latencies)  # the first frames include warm-up (imports, allocation)
    return {"fit": note, "fps_in": fps, "frames_in": n, "frames_out": m.frames_out,
            "dropped": dict(m.dropped) | {f"sync_{k}": v for k, v in source.synchronizer.stats.dropped.items()},
            "latency_ms_p50": round(float(np.percentile(lat, 50)), 2), "latency_ms_p99": round(float(np.percentile(lat, 99)), 2)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=300, help="frames per throughput run")
    p.add_argument("--live-frames", type=int, default=300, help="frames per live latency run")
    p.add_argument("--memory-frames", type=int, default=10_000, help="frames of the memory run (0: skip)")
    p.add_argument("--fps", type=float, default=30.0, help="camera rate of the live run")
    p.add_argument("--fit", choices=("both", "off", "on"), default="both", help="which fit settings to run")
    p.add_argument("--json", default="out/bench_engine.json")
    args = p.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from streamcap.studio import render_scene

    capture = render_scene("hug", num_people=2, num_views=8, num_frames=150, seed=0)
    results = {"scene": "studio hug, 2 people x 8 views", "throughput": [], "live": []}
    for fit in {"both": (False, True), "off": (False,), "on": (True,)}[args.fit]:
        results["throughput"].append(offline_run(capture, args.frames, fit, args.fps))
        results["live"].append(live_run(capture, args.live_frames, fit, args.fps))
    if args.memory_frames:
        results["memory"] = offline_run(capture, args.memory_frames, False, args.fps, every=max(1, args.memory_frames // 10))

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
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
