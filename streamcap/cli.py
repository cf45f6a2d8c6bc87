"""The `streamcap` command line.

    streamcap run --source openpose:<DIR> --calibration <FILE|DIR> [--cameras A,B,C] [options]
    streamcap run --source 4da:<DIR> [--cameras A,B,C] [--independent-frames] [options]
    streamcap run <pipelines/NAME.toml> [--set key=value ...] [options]
    streamcap demo [options]
    streamcap replay <REC.mcap> [--speed X | --step] [--from T] [--zenoh] [--zenoh-listen EP]
    streamcap inspect <REC.mcap>
    streamcap cameras <REC.mcap> --session S [--zenoh-connect EP]   (replay inputs as live cameras)
    streamcap calibrate board|refine|floor|sync ...                  (make a calibration; see --help)

Failures exit non-zero with a one-line reason on stderr (`--debug` shows the traceback).
"""

from __future__ import annotations

import os

# Before numpy loads: OpenBLAS worker threads spin between the engine's small matrix products and
# take a core from the fitter (measured: 2 people x 8 views fit 35 -> 80 ms/frame on 2 cores).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import asyncio
import json
import logging
import sys
import threading
import time
from collections import Counter
from pathlib import Path

from streamcap import __version__
from streamcap.calibrate.arguments import add_arguments as add_calibrate_arguments

DEMO_MCAP = "out/demo.mcap"
DEMO_ENDPOINT = "tcp/127.0.0.1:7447"


def _add_engine_options(p: argparse.ArgumentParser, zenoh_flag: bool = True) -> None:
    p.add_argument("--body-model", help="default | <SMPLX_*.npz/.pkl path>")
    p.add_argument("--no-fit", action="store_true", help="publish triangulated keypoints, no body-model fit")
    p.add_argument("--solver", choices=("streaming", "paper"), help="fitting solver (default streaming)")
    p.add_argument("--mcap", metavar="OUT", help="write the MCAP recording here")
    p.add_argument("--jsonl", metavar="OUT", help="write 3D keypoints as JSON Lines here")
    p.add_argument("--npz", metavar="DIR", help="write one .npz of model parameters per track into DIR")
    if zenoh_flag:
        p.add_argument("--zenoh", action="store_true", help="publish body streams on Zenoh")
    p.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT",
                   help="listen there (peer mode, no multicast), e.g. tcp/127.0.0.1:7447; implies --zenoh")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="connect to a Zenoh peer/router there; implies --zenoh")
    p.add_argument("--session", metavar="ID", help="session id (Zenoh keys streamcap/<ID>/...)")
    p.add_argument("--max-frames", type=int, metavar="N", help="stop after N frames")
    p.add_argument("--independent-frames", action="store_true",
                   help="snapshot data (frames unrelated in time): the tracker and the fitter keep no state across frames")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a pipeline option")
    p.add_argument("--quiet", action="store_true", help="no progress bar or status line")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="streamcap",
        description="Streaming multi-person full-body (SMPL-X) markerless motion capture.",
    )
    parser.add_argument("--version", action="version", version=f"streamcap {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logs")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    run = sub.add_parser("run", help="run a capture session from a source or a pipeline TOML")
    run.add_argument("pipeline", nargs="?", help="pipelines/NAME.toml")
    run.add_argument("--source", help="openpose:<DIR> | 4da:<DIR> | mcap:<REC> | studio[:<SCENE>] | zenoh")
    run.add_argument("--calibration", metavar="FILE|DIR")
    run.add_argument("--layout", choices=("body25", "body25b"), help="OpenPose keypoint layout")
    run.add_argument("--cameras", metavar="A,B,C",
                     help="use only these calibration cameras (comma-separated names; the rig keeps calibration order)")
    _add_engine_options(run)

    demo = sub.add_parser("demo", help="run the built-in synthetic scene end to end (no files needed)")
    demo.add_argument("--scene", default="hug")
    demo.add_argument("--frames", type=int, default=90)
    demo.add_argument("--views", type=int, default=8)
    demo.add_argument("--people", type=int, default=2)
    demo.add_argument("--no-zenoh", action="store_true", help="do not publish on Zenoh")
    _add_engine_options(demo, zenoh_flag=False)

    replay = sub.add_parser("replay", help="replay a recording's inputs through the engine")
    replay.add_argument("recording")
    pace = replay.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, help="x recorded pace (default: as fast as possible)")
    pace.add_argument("--step", action="store_true", help="one frame per Enter (q + Enter quits)")
    replay.add_argument("--from", dest="start_s", type=float, default=0.0, metavar="T", help="start T seconds in")
    replay.add_argument("--cameras", metavar="A,B,C", help="replay only these cameras of the recorded rig")
    _add_engine_options(replay)

    inspect = sub.add_parser("inspect", help="summarise a recording: sessions, people, frames, drops, latency")
    inspect.add_argument("recording")
    inspect.add_argument("--json", action="store_true", help="print the summary as JSON")

    cams = sub.add_parser("cameras", help="publish a recording's inputs as live per-camera Zenoh messages")
    cams.add_argument("recording")
    cams.add_argument("--session", required=True, metavar="ID")
    cams.add_argument("--fps", type=float, default=30.0)
    cams.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT")
    cams.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT")
    cams.add_argument("--wait", type=float, default=5.0, help="seconds to wait for the engine to subscribe")

    calibrate = sub.add_parser("calibrate", help="make a calibration: board, refine from people, floor, time offsets")
    add_calibrate_arguments(calibrate)
    return parser


def _config_from_args(args: argparse.Namespace, base: dict) -> dict:
    """Command-line flags on top of a configuration (flags win over the TOML)."""
    from streamcap.engine.config import apply_set, merge

    over: dict = {"sinks": {}, "fit": {}, "engine": {}, "session": {}, "source": {}}
    if getattr(args, "body_model", None):
        over["fit"]["body_model"] = args.body_model
    if getattr(args, "no_fit", False):
        over["fit"]["enabled"] = False
    if getattr(args, "solver", None):
        over["fit"]["solver"] = args.solver
    for name in ("mcap", "jsonl", "npz"):
        if getattr(args, name, None):
            over["sinks"][name] = {"path": getattr(args, name)}
    listen, connect = getattr(args, "zenoh_listen", []), getattr(args, "zenoh_connect", [])
    if getattr(args, "zenoh", False) or listen or connect:
        z = over["sinks"]["zenoh"] = {"enabled": True}
        if listen:
            z["listen"] = listen
        if connect:
            z["connect"] = connect
    if getattr(args, "session", None):
        over["session"]["id"] = args.session
    if getattr(args, "max_frames", None) is not None:
        over["engine"]["max_frames"] = args.max_frames
    if getattr(args, "independent_frames", False):
        over["engine"]["independent_frames"] = True
    if getattr(args, "cameras", None) is not None:
        over["source"]["cameras"] = _camera_names(args.cameras)
    config = merge(base, over)
    for a in getattr(args, "set", []):
        config = apply_set(config, a)
    return config


def _camera_names(text: str) -> list[str]:
    """--cameras A,B,C -> ["A", "B", "C"] (ConfigError on an empty name)."""
    from streamcap.engine.config import ConfigError

    names = [n.strip() for n in text.split(",")]
    if not names or not all(names):
        raise ConfigError(f"--cameras {text!r}: expected comma-separated camera names, e.g. --cameras cam_01,cam_03")
    return names


def _source_config(spec: str, args: argparse.Namespace) -> dict:
    from streamcap.engine.config import ConfigError

    kind, _, rest = spec.partition(":")
    src: dict = {"kind": kind}
    if kind in ("openpose", "4da", "mcap"):
        if not rest:
            raise ConfigError(f"--source {spec}: expected {kind}:<PATH>")
        src["path"] = rest
    elif kind == "studio":
        if rest:
            src["scene"] = rest
    elif kind != "zenoh":
        raise ConfigError(f"--source {spec}: expected openpose:<DIR>, 4da:<DIR>, mcap:<REC>, studio[:<SCENE>] or zenoh")
    if args.calibration:
        src["calibration"] = args.calibration
    if args.layout:
        src["layout"] = args.layout
    return src


def _run_with_progress(config: dict, quiet: bool, step=None):
    from streamcap.engine.session import print_status, run_session_async

    live = config["source"]["kind"] == "zenoh"
    bar = None
    callbacks = {}
    # the only slow part of start-up is a first run's kernel compilation: say so if the wait is long
    slow_start = threading.Timer(2.0, lambda: sys.stderr.write(
        "streamcap: preparing: a first run on this machine compiles the tracker's and fitter's kernels "
        "(under a minute, cached for later runs)\n"))
    if not quiet:
        slow_start.start()
        if live:
            callbacks["on_frame"] = print_status()
            callbacks["on_start"] = lambda outcome, pipeline: slow_start.cancel()
        else:
            from tqdm import tqdm

            state = {}

            def on_start(outcome, pipeline):
                slow_start.cancel()
                total = getattr(pipeline.source, "total", None)
                if pipeline.max_frames:
                    total = min(total or pipeline.max_frames, pipeline.max_frames)
                state["bar"] = tqdm(total=total, unit="frame", desc=outcome.session_id, file=sys.stderr, leave=False)

            def on_frame(result, metrics):
                state["bar"].update(1)
                if metrics.frames_out % 10 == 0:
                    state["bar"].set_postfix_str(f"people {len(result.people)} p50 {metrics.end_to_end.percentile(50):.1f} ms")

            callbacks.update(on_start=on_start, on_frame=on_frame)
            bar = state
    try:
        outcome = asyncio.run(run_session_async(config, step=step, **callbacks))
    finally:
        slow_start.cancel()
        if bar and "bar" in bar:
            bar["bar"].close()
        if live and not quiet:
            sys.stderr.write("\n")
    return outcome


def _report(outcome) -> None:
    m = outcome.metrics.summary()
    lat = m["latency_ms"]
    print(f"session {outcome.session_id}: {m['frames_out']} frames, {m['bodies_out']} body frames, "
          f"{m['fps']:.1f} frames/s, latency p50 {lat['p50']:.1f} ms p99 {lat['p99']:.1f} ms")
    print(f"  source: {outcome.source}")
    print(f"  fit: {outcome.fitter}")
    dropped = {**m["dropped"], **({r.reason: r.count for r in outcome.stats.dropped_by_reason} if outcome.stats else {})}
    if dropped or m["rejected"]:
        print(f"  dropped: {dropped or 'none'}  rejected: {m['rejected'] or 'none'}")
    if outcome.mcap_path:
        print(f"  MCAP recording: {outcome.mcap_path}  (streamcap inspect {outcome.mcap_path}; opens in Foxglove)")
    if outcome.jsonl_path:
        print(f"  JSON Lines: {outcome.jsonl_path}")
    if outcome.npz_path:
        print(f"  per-track npz: {outcome.npz_path}/")
    if outcome.zenoh_keys is not None:
        k = outcome.zenoh_keys
        where = ", ".join(outcome.zenoh_endpoints) or "in-process only"
        print(f"  Zenoh ({where}): body {k.body()}  stats {k.stats}  skeleton {k.skeleton}  session {k.session}  "
              f"history {k.history}  liveliness {k.alive()}")
    if outcome.stopped_by_signal:
        print("  stopped by signal; recordings closed")


def run_config(args: argparse.Namespace) -> dict:
    """The validated configuration `streamcap run` builds from its parsed arguments (what
    tools/bench_realdata.py runs too, so that a benchmark and the command line cannot differ)."""
    from streamcap.engine.config import DEFAULTS, ConfigError, load_pipeline, merge, validate

    if args.pipeline and args.source:
        raise ConfigError("give either a pipeline TOML or --source, not both")
    if args.pipeline:
        base = load_pipeline(args.pipeline)
    elif args.source:
        base = merge(DEFAULTS, {"source": _source_config(args.source, args)})
    else:
        raise ConfigError("run: expected a pipeline TOML or --source openpose:<DIR> | 4da:<DIR> | mcap:<REC> | studio | zenoh")
    return validate(_config_from_args(args, base), args.pipeline or "command line")


def config_for_run(argv: list[str]) -> dict:
    """`streamcap run ARGV...` -> the configuration it runs (parses like the command line)."""
    return run_config(build_parser().parse_args(["run", *argv]))


def cmd_run(args) -> int:
    config = run_config(args)
    step = _stdin_step() if config["source"].get("step") else None
    _report(_run_with_progress(config, args.quiet, step))
    return 0


def cmd_demo(args) -> int:
    from streamcap.engine.config import DEFAULTS, merge

    base = merge(DEFAULTS, {
        "session": {"id": "demo"},
        "source": {"kind": "studio", "scene": args.scene, "frames": args.frames, "views": args.views, "people": args.people},
        "sinks": {"mcap": {"path": DEMO_MCAP}},
    })
    if not args.no_zenoh:
        base = merge(base, {"sinks": {"zenoh": {"enabled": True, "listen": args.zenoh_listen or [DEMO_ENDPOINT],
                                                "connect": args.zenoh_connect}}})
    args.zenoh_listen, args.zenoh_connect = [], []
    config = _config_from_args(args, base)
    try:
        outcome = _run_with_progress(config, args.quiet)
    except Exception as e:
        if args.no_zenoh or "zenoh" not in f"{type(e).__module__} {e}".lower():
            raise
        print(f"streamcap demo: Zenoh could not listen on {config['sinks']['zenoh']['listen']} ({e}); running without Zenoh",
              file=sys.stderr)
        config["sinks"]["zenoh"]["enabled"] = False
        outcome = _run_with_progress(config, args.quiet)
    _report(outcome)
    if outcome.zenoh_keys is not None:
        print(f"  (the session has ended; `streamcap replay {outcome.mcap_path} --speed 1 --zenoh-listen {DEMO_ENDPOINT}` "
              f"publishes it again for a client)")
    return 0


def _stdin_step():
    async def step() -> bool:
        sys.stderr.write("[Enter: next frame, q: quit] ")
        sys.stderr.flush()
        line = await asyncio.to_thread(sys.stdin.readline)
        return bool(line) and line.strip().lower() != "q"

    return step


def cmd_replay(args) -> int:
    from streamcap.engine.config import DEFAULTS, merge

    src = {"kind": "mcap", "path": args.recording, "speed": args.speed or 0.0, "step": bool(args.step), "start_s": args.start_s}
    config = _config_from_args(args, merge(DEFAULTS, {"source": src}))
    step = _stdin_step() if args.step else None
    _report(_run_with_progress(config, args.quiet or args.step, step))
    return 0


def inspect_recording(path: str | Path) -> dict:
    """What `streamcap inspect` prints, as a dict (sessions, topics, people, frames, drops, latency)."""
    from streamcap.io import recording as R

    with R.RecordingReader(path) as reader:
        summary = reader.summary()
        sessions = [m.message for m in reader.messages(R.TOPIC_SESSION)]
        per_track: Counter = Counter()
        statuses: Counter = Counter()
        for m in reader.messages(R.TOPIC_BODY):
            per_track[m.message.track_id] += 1
            statuses[R.pb.FitStatus.Name(m.message.quality.status).removeprefix("FIT_STATUS_").lower()] += 1
        last_stats = None
        for m in reader.messages(R.TOPIC_STATS):
            last_stats = m.message
    out = {
        "path": str(path),
        "truncated": summary.truncated,
        "recovery_note": summary.recovery_note,
        "sessions": [{"id": s.session_id, "source": s.source, "body_model": s.body_model,
                      "cameras": [c.name for c in s.rig.cameras], "streamcap_version": s.streamcap_version} for s in sessions],
        "topics": {t: {"type": summary.topics[t], "messages": summary.message_counts.get(t, 0)} for t in summary.topics},
        "frames": summary.message_counts.get(R.TOPIC_INPUT_FRAMES, 0),
        "duration_s": (summary.end_ns - summary.start_ns) / 1e9 if summary.end_ns else 0.0,
        "people": {int(t): n for t, n in sorted(per_track.items())},
        "body_frames_by_status": dict(statuses),
    }
    if last_stats is not None:
        out["frames_processed"] = last_stats.frames_processed
        out["dropped"] = {r.reason: r.count for r in last_stats.dropped_by_reason}
        out["rejected"] = {r.reason: r.count for r in last_stats.rejected_by_reason}
        out["latency_ms"] = {s.stage: {"p50": s.p50_ns / 1e6, "p99": s.p99_ns / 1e6, "max": s.max_ns / 1e6} for s in last_stats.latency}
        out["frames_per_second"] = round(last_stats.frames_per_second, 2)
    return out


def cmd_inspect(args) -> int:
    info = inspect_recording(args.recording)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"{info['path']}{'  (TRUNCATED: ' + info['recovery_note'] + ')' if info['truncated'] else ''}")
    for s in info["sessions"]:
        print(f"session {s['id']}: source {s['source']}, body model {s['body_model']}, cameras {', '.join(s['cameras'])}")
    print(f"frames: {info['frames']} over {info['duration_s']:.2f} s")
    print("people: " + (", ".join(f"track {t}: {n} frames" for t, n in info["people"].items()) or "none"))
    if info["body_frames_by_status"]:
        print(f"body frames by status: {info['body_frames_by_status']}")
    if "dropped" in info:
        print(f"processed {info['frames_processed']} frames at {info['frames_per_second']} frames/s; "
              f"dropped: {info['dropped'] or 'none'}; rejected: {info['rejected'] or 'none'}")
        print("latency ms (p50 / p99 / max): " + ", ".join(
            f"{k} {v['p50']:.2f}/{v['p99']:.2f}/{v['max']:.2f}" for k, v in info["latency_ms"].items()))
    print("topics:")
    for t, d in info["topics"].items():
        print(f"  {t:28s} {d['type']:34s} {d['messages']}")
    return 0


def cmd_cameras(args) -> int:
    """Publish a recording's input frames per camera on streamcap/<session>/input/<camera>, paced at
    --fps, stamped with the wall clock: a live camera rig for `run pipelines/live_zenoh.toml`."""
    import zenoh

    from streamcap.io import recording as R
    from streamcap.io.convert import frame_from_proto
    from streamcap.io.zenoh_transport import CameraPublisher, zenoh_config

    with R.RecordingReader(args.recording) as reader, \
            zenoh.open(zenoh_config(listen=args.zenoh_listen, connect=args.zenoh_connect)) as session:
        cameras = [c.name for c in reader.session_info().rig.cameras]
        pub = CameraPublisher(session, args.session, cameras)
        if not pub.wait_for_subscriber(args.wait):
            raise RuntimeError(f"no subscriber on streamcap/{args.session}/input/* after {args.wait} s: is the engine running?")
        period = 1.0 / args.fps
        start = time.monotonic()
        n = 0
        for n, m in enumerate(reader.messages(R.TOPIC_INPUT_FRAMES), 1):
            frame = frame_from_proto(m.message)
            delay = start + (n - 1) * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            pub.publish_frame(frame, timestamp_ns=time.time_ns())
        pub.close()
    print(f"published {n} frames × {len(cameras)} cameras on streamcap/{args.session}/input/*")
    return 0


def cmd_calibrate(args) -> int:
    from streamcap.calibrate.command import run

    return run(args)


COMMANDS = {"run": cmd_run, "demo": cmd_demo, "replay": cmd_replay, "inspect": cmd_inspect, "cameras": cmd_cameras,
            "calibrate": cmd_calibrate}


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.debug else logging.WARNING, format="streamcap: %(levelname)s: %(message)s")
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return COMMANDS[args.command](args)
    except KeyboardInterrupt:
        print("streamcap: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        if args.debug:
            raise
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        print(f"streamcap {args.command}: error: {reason}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
