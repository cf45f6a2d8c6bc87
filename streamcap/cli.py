"""The `streamcap` command line.

    streamcap run --source openpose:<DIR> --calibration <FILE|DIR> [--cameras A,B,C] [options]
    streamcap run --source video:<DIR|GLOB> --calibration <FILE|DIR> [--body-only] [options]
    streamcap run --source 4da:<DIR> [--cameras A,B,C] [--independent-frames] [options]
    streamcap run <pipelines/NAME.toml> [--set key=value ...] [options]
    streamcap demo [options]
    streamcap replay <REC.mcap> [--speed X | --step] [--from T] [--zenoh] [--zenoh-listen EP]
    streamcap inspect <REC.mcap> [--json] [--plot OUT.png]
    streamcap repair <REC.mcap> [--out FIXED.mcap]   (a killed recording -> a complete MCAP file)
    streamcap render <REC.mcap> [--camera NAME[,NAME...] | --grid] --out OUT.png|OUT.mp4 [--frame N] [--zoom]
    streamcap cameras <REC.mcap> --session S [--zenoh-connect EP] [--cameras A,B]   (replay inputs as live cameras)
    streamcap router --listen EP [--connect EP] [--config FILE]   (a Zenoh router in-process)
    streamcap certs DIR [--host NAME|IP ...] [--client NAME ...]   (a test CA and TLS certificates)
    streamcap detect <VIDEOS...> --out <DIR> [--body-only]   (OpenPose JSON folders from videos)
    streamcap camera --input <INDEX|FILE|URL> --name CAM --session S --zenoh-connect EP [--send-images FPS]   (a live camera node)
    streamcap calibrate board|refine|floor|sync ...                  (make a calibration; see --help)

Exit status (streamcap.console): 0 done; 1 failed, with a one-line reason on stderr (`--debug`, before
or after the sub-command, shows the traceback); 130 / 143 interrupted by SIGINT / SIGTERM, recordings
closed; 141 when the reader closed stdout (`| head`).
"""

from __future__ import annotations

import os

# Before numpy loads: OpenBLAS worker threads spin between the engine's small matrix products and
# take a core from the fitter (measured: 2 people x 8 views fit 35 -> 80 ms/frame on 2 cores).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import asyncio
import atexit
import contextlib
import json
import logging
import math
import sys
import threading
import time
from collections import Counter
from pathlib import Path

from tqdm.contrib.logging import logging_redirect_tqdm

from streamcap import __version__
from streamcap.console import exit_code_for_signal, pause_gc, resume_gc, run_guarded
from streamcap.errors import ConfigError
from streamcap.calibrate.arguments import add_arguments as add_calibrate_arguments
from streamcap.results import FitStatus

DEMO_MCAP = "out/demo.mcap"
DEMO_ENDPOINT = "tcp/127.0.0.1:7447"
ZENOH_MODES = ("peer", "client")
HUMAN_SHIN_M = (0.2, 0.65)  # knee to ankle: a small child's to a very tall adult's


def _add_debug_option(p: argparse.ArgumentParser) -> None:
    # SUPPRESS: a sub-command's default must not undo `streamcap --debug <command>`
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks and debug logs")


def _add_engine_options(p: argparse.ArgumentParser, zenoh_help: str = "publish body streams on Zenoh") -> None:
    p.add_argument("--body-model", help="default | <SMPLX_*.npz/.pkl path>")
    p.add_argument("--no-fit", action="store_true", help="publish triangulated keypoints, no body-model fit")
    p.add_argument("--solver", choices=("streaming", "paper"), help="fitting solver (default streaming)")
    p.add_argument("--mcap", metavar="OUT", help="write the MCAP recording here")
    p.add_argument("--mcap-images", action="store_true",
                   help="the recording also keeps camera images (JPEG) with 2D detections and reprojected fit, when the source has video "
                        "or camera nodes send images (--send-images)")
    p.add_argument("--mcap-split", metavar="SIZE|DURATION",
                   help="rotate the recording into OUT-000.mcap, OUT-001.mcap, ... every SIZE (e.g. 1GB, 500MB) "
                        "or DURATION of capture time (e.g. 10min, 30s, 1h)")
    p.add_argument("--jsonl", metavar="OUT", help="write 3D keypoints as JSON Lines here")
    p.add_argument("--npz", metavar="DIR", help="write one .npz of model parameters per track into DIR")
    zenoh = p.add_mutually_exclusive_group()
    zenoh.add_argument("--zenoh", action="store_true", help=zenoh_help)
    zenoh.add_argument("--no-zenoh", action="store_true", help="do not publish on Zenoh (overrides a pipeline's sinks.zenoh)")
    p.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT",
                   help="listen there (peer mode, no multicast), e.g. tcp/127.0.0.1:7447; implies --zenoh")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="connect to a Zenoh peer/router there; implies --zenoh")
    p.add_argument("--foxglove", metavar="[HOST:]PORT",
                   help="serve the session live to Foxglove (ws://, loopback unless HOST is given; 0 = a free port)")
    p.add_argument("--foxglove-meshes", action="store_true", help="also send the fitted body meshes to Foxglove")
    p.add_argument("--vmc", metavar="HOST:PORT", help="send VMC (OSC/UDP) bundles there; person k goes to PORT + k")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="a Zenoh JSON5 config (TLS, authentication, access control...); implies --zenoh")
    p.add_argument("--zenoh-mode", choices=ZENOH_MODES,
                   help="peer (default) or client (what a node connected to a `streamcap router` must be)")
    p.add_argument("--session", metavar="ID", help="session id (Zenoh keys streamcap/<ID>/...)")
    p.add_argument("--max-frames", type=int, metavar="N", help="stop after N frames")
    p.add_argument("--independent-frames", action="store_true",
                   help="snapshot data (frames unrelated in time): the tracker and the fitter keep no state across frames")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a pipeline option")
    p.add_argument("--quiet", action="store_true", help="no progress bar or status line")
    _add_debug_option(p)


def _add_detector_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--body-only", action="store_true", help="built-in detector: body and feet only (no hands, no face)")
    p.add_argument("--redetect-every", type=int, metavar="N",
                   help="built-in detector: find people every N frames and follow them in between (default 1)")
    p.add_argument("--detect-tiles", type=int, metavar="PX",
                   help="built-in detector: also look for (small) people in PX-wide image tiles")
    p.add_argument("--hand-model", choices=("full", "lite"), help="built-in detector: MediaPipe hand model (default full)")
    p.add_argument("--detect-threads", type=int, metavar="N", help="built-in detector: interpreter threads per camera (default 1)")
    p.add_argument("--hands-face-every", type=int, metavar="N",
                   help="built-in detector: run the hand and face models every N frames, carrying their last result "
                        "forward in between (refreshed early when a part moves; default 1)")
    p.add_argument("--body-every", type=int, metavar="N",
                   help="built-in detector: run the body model on each person every N frames (staggered across people), "
                        "carrying their landmarks by optical flow in between (default 1)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="streamcap",
        description="Streaming multi-person full-body (SMPL-X) markerless motion capture.",
        epilog="Exit status: 0 done; 1 failed (one-line reason on stderr; --debug for the traceback); "
               "130 / 143 interrupted by Ctrl-C / SIGTERM (recordings closed); 141 stdout closed by its reader.",
    )
    parser.add_argument("--version", action="version", version=f"streamcap {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logs")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    run = sub.add_parser("run", help="run a capture session from a source or a pipeline TOML")
    run.add_argument("pipeline", nargs="?", help="pipelines/NAME.toml")
    run.add_argument("--source", help="openpose:<DIR> | video:<DIR|GLOB> | 4da:<DIR> | mcap:<REC> | studio[:<SCENE>] | zenoh")
    run.add_argument("--calibration", metavar="FILE|DIR")
    run.add_argument("--layout", choices=("auto", "body25", "body25b"),
                     help="OpenPose keypoint layout (default auto: the one the keypoints fit; a named layout they contradict is warned about)")
    run.add_argument("--cameras", metavar="A,B,C",
                     help="use only these calibration cameras (comma-separated names; the rig keeps calibration order)")
    _add_detector_options(run)
    run.add_argument("--fps", type=float, metavar="RATE",
                     help="the input's frame rate (source.fps; default: the videos' rate, else 30 for OpenPose, 25 for 4DA)")
    _add_engine_options(run)

    demo = sub.add_parser("demo", help="run the built-in synthetic scene end to end (no files needed)")
    demo.add_argument("--scene", default="hug")
    demo.add_argument("--frames", type=int, default=120, help="frames of the scene (default 120, as pipelines/demo.toml)")
    demo.add_argument("--views", type=int, default=8)
    demo.add_argument("--people", type=int, default=2)
    demo.add_argument("--cameras", metavar="A,B,C", help="use only these of the scene's cameras (cam00, cam01, ...)")
    demo.add_argument("--fast", action="store_true",
                      help="as fast as the engine goes (default when publishing on Zenoh: paced at the scene's 30 frames/s)")
    _add_engine_options(demo, zenoh_help="publish body streams on Zenoh (the default; tcp/127.0.0.1:7447)")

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
    _add_debug_option(inspect)
    inspect.add_argument("--plot", metavar="OUT.png", help="also plot people over time, per-stage latency and fit quality")

    render = sub.add_parser("render", help="draw a recording's 2D detections and reprojected fit per camera (PNG or MP4)")
    render.add_argument("recording")
    which = render.add_mutually_exclusive_group()
    which.add_argument("--camera", metavar="NAME[,NAME...]", help="only these cameras")
    which.add_argument("--grid", action="store_true", help="every camera of the rig, tiled (the default)")
    render.add_argument("--out", required=True, metavar="OUT.png|OUT.mp4", help=".png: one frame; .mp4: the whole recording")
    render.add_argument("--frame", type=int, metavar="N", help="PNG: the frame index to draw (default: the middle frame; the middle one with images when they are recorded)")
    render.add_argument("--width", type=int, default=480, metavar="PX", help="width of each camera's view (default 480)")
    render.add_argument("--zoom", action="store_true", help="each view shows only where the people are")
    render.add_argument("--max-frames", type=int, metavar="N", help="MP4: at most N frames")
    _add_debug_option(render)

    repair = sub.add_parser("repair", help="rewrite a killed recording (no summary) as a complete MCAP file")
    repair.add_argument("recording")
    repair.add_argument("--out", metavar="FIXED.mcap", help="default: <REC>.repaired.mcap beside it")

    cams = sub.add_parser("cameras", help="publish a recording's inputs as live per-camera Zenoh messages")
    cams.add_argument("recording")
    cams.add_argument("--session", required=True, metavar="ID")
    cams.add_argument("--fps", type=float, default=30.0)
    cams.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT")
    cams.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT")
    cams.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 config (TLS, authentication...)")
    cams.add_argument("--zenoh-mode", choices=ZENOH_MODES, help="peer (default) or client (connected to a router)")
    cams.add_argument("--cameras", metavar="A,B,C", help="publish only these cameras (one camera node each)")
    cams.add_argument("--wait", type=float, default=5.0, help="seconds to wait for the engine to subscribe")
    cams.add_argument("--frames", type=int, default=0, metavar="N", help="publish N frames, looping the take (default: the take once)")
    cams.add_argument("--start-at", type=float, metavar="UNIX_S",
                      help="the rig's first tick (Unix seconds): camera nodes given the same one publish in step")
    _add_debug_option(cams)

    router = sub.add_parser("router", help="run a Zenoh router in this process until interrupted")
    router.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help="listen there, e.g. tls/0.0.0.0:7447 (repeatable; or listen/endpoints in --config)")
    router.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="connect to another router there")
    _add_debug_option(router)
    router.add_argument("--config", metavar="FILE", help="a Zenoh JSON5 config (TLS, authentication, access control...)")

    certs = sub.add_parser("certs", help="make a test certificate authority and TLS certificates (openssl)")
    certs.add_argument("out", metavar="DIR", help="write ca.pem, server.pem, server-key.pem, <client>.pem... here")
    certs.add_argument("--host", action="append", default=[], metavar="NAME|IP",
                       help="a name or address the server certificate is valid for (repeatable; default localhost, 127.0.0.1)")
    certs.add_argument("--client", action="append", default=[], metavar="NAME",
                       help="a client certificate with this common name (repeatable; default: client)")
    certs.add_argument("--days", type=int, default=365)
    _add_debug_option(certs)

    detect = sub.add_parser("detect", help="detect 2D keypoints in videos with the built-in detector -> OpenPose JSON folders")
    detect.add_argument("videos", nargs="+", help="video files (or folders of videos)")
    detect.add_argument("--out", required=True, metavar="DIR", help="writes DIR/<video>_json/<video>_<frame>_keypoints.json")
    detect.add_argument("--layout", choices=("body25", "body25b"), default="body25", help="pose_keypoints_2d layout")
    detect.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_detector_options(detect)
    _add_debug_option(detect)

    camera = sub.add_parser("camera", help="a live camera node: capture, detect, publish on streamcap/<session>/input/<name>")
    camera.add_argument("--input", required=True, metavar="INDEX|FILE|URL", help="device index, video file or rtsp/http URL")
    camera.add_argument("--name", required=True, metavar="CAMERA", help="the calibration camera this is")
    camera.add_argument("--session", required=True, metavar="ID")
    camera.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT")
    camera.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT")
    camera.add_argument("--loop", action="store_true", help="a file input starts over at its end")
    camera.add_argument("--no-realtime", action="store_true", help="a file input as fast as it detects (default: at its frame rate)")
    camera.add_argument("--max-frames", type=int, default=0, metavar="N", help="stop after N frames")
    camera.add_argument("--wait", type=float, default=10.0, help="seconds to wait for the engine to subscribe")
    camera.add_argument("--send-images", type=float, default=0.0, metavar="FPS",
                        help="also send at most FPS JPEG images per second on streamcap/<session>/image/<name>, for an "
                             "engine recording with --mcap-images (default: none)")
    camera.add_argument("--image-width", type=int, default=640, metavar="PX",
                        help="width of the sent images (aspect kept; default 640, the recording's sinks.mcap.image_width)")
    _add_detector_options(camera)
    _add_debug_option(camera)

    calibrate = sub.add_parser("calibrate", help="make a calibration: board, refine from people, floor, time offsets")
    add_calibrate_arguments(calibrate)
    return parser


def _config_from_args(args: argparse.Namespace, base):
    """Command-line flags, then --set, on top of a PipelineConfig (flags win over the TOML)."""
    from streamcap.engine.config import apply_set, from_dict  # lazy: a sub-command loads only what it uses (start-up time)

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
    if getattr(args, "mcap_images", False):
        over["sinks"].setdefault("mcap", {})["images"] = True
    if getattr(args, "mcap_split", None):
        over["sinks"].setdefault("mcap", {})["split"] = args.mcap_split
    listen, connect = getattr(args, "zenoh_listen", []), getattr(args, "zenoh_connect", [])
    zenoh_file, zenoh_mode = getattr(args, "zenoh_config", None), getattr(args, "zenoh_mode", None)
    if getattr(args, "no_zenoh", False):
        if listen or connect:
            raise ConfigError("--no-zenoh contradicts --zenoh-listen/--zenoh-connect: give one or the other")
        over["sinks"]["zenoh"] = {"enabled": False}
    elif getattr(args, "zenoh", False) or listen or connect or zenoh_file or zenoh_mode:
        z = over["sinks"]["zenoh"] = {"enabled": True}
        if listen:
            z["listen"] = listen
        if connect:
            z["connect"] = connect
        if zenoh_file:
            z["config"] = zenoh_file
        if zenoh_mode:
            z["mode"] = zenoh_mode
    if getattr(args, "foxglove", None):
        over["sinks"]["foxglove"] = {"listen": args.foxglove}
    if getattr(args, "foxglove_meshes", False):
        over["sinks"].setdefault("foxglove", {})["meshes"] = True
    if getattr(args, "vmc", None):
        over["sinks"]["vmc"] = {"target": args.vmc}
    if getattr(args, "session", None):
        over["session"]["id"] = args.session
    if getattr(args, "max_frames", None) is not None:
        over["engine"]["max_frames"] = args.max_frames
    if getattr(args, "independent_frames", False):
        over["engine"]["independent_frames"] = True
    if getattr(args, "cameras", None) is not None:
        over["source"]["cameras"] = _camera_names(args.cameras)
    over["source"].update(_detector_options(args))
    if getattr(args, "fps", None) is not None:
        over["source"]["fps"] = args.fps
    config = from_dict(over, "command line", base=base)
    for a in getattr(args, "set", []):
        config = apply_set(config, a)
    return config


def _camera_names(text: str) -> list[str]:
    """--cameras A,B,C -> ["A", "B", "C"] (ConfigError on an empty name)."""
    names = [n.strip() for n in text.split(",")]
    if not names or not all(names):
        raise ConfigError(f"--cameras {text!r}: expected comma-separated camera names, e.g. --cameras cam_01,cam_03")
    return names


def _source_config(spec: str, args: argparse.Namespace) -> dict:
    kind, _, rest = spec.partition(":")
    src: dict = {"kind": kind}
    if kind in ("openpose", "video", "4da", "mcap"):
        if not rest:
            raise ConfigError(f"--source {spec}: expected {kind}:<PATH>")
        src["path"] = rest
    elif kind == "studio":
        if rest:
            src["scene"] = rest
    elif kind != "zenoh":
        raise ConfigError(f"--source {spec}: expected openpose:<DIR>, video:<DIR|GLOB>, 4da:<DIR>, mcap:<REC>, "
                          "studio[:<SCENE>] or zenoh")
    if args.calibration:
        src["calibration"] = args.calibration
    if args.layout:
        src["layout"] = args.layout
    return src


def _detector_options(args: argparse.Namespace) -> dict:
    """The built-in detector's source keys from --body-only / --redetect-every / --detect-tiles / --hand-model / --detect-threads / --hands-face-every / --body-every."""
    out: dict = {}
    if getattr(args, "body_only", False):
        out.update(hands=False, face=False)
    if getattr(args, "redetect_every", None) is not None:
        out["redetect_every"] = args.redetect_every
    if getattr(args, "detect_tiles", None) is not None:
        out["tile_size"] = args.detect_tiles
    if getattr(args, "hand_model", None):
        out["hand_model"] = args.hand_model
    if getattr(args, "detect_threads", None) is not None:
        out["threads"] = args.detect_threads
    if getattr(args, "hands_face_every", None) is not None:
        out["hands_face_every"] = args.hands_face_every
    if getattr(args, "body_every", None) is not None:
        out["body_every"] = args.body_every
    return out


def _detector_source(args: argparse.Namespace):
    """The [source] table carrying the detector flags (streamcap detect / camera)."""
    from streamcap.engine.config import from_dict  # lazy: a sub-command loads only what it uses (start-up time)

    return from_dict({"source": _detector_options(args)}, "command line").source


def _run_with_progress(config, quiet: bool, step=None, step_feedback=None):
    from streamcap.session import announce_compilation, print_status, run_session_async  # lazy: a sub-command loads only what it uses (start-up time)

    live = config.source.kind == "zenoh"
    bar = None
    callbacks = {}
    if not quiet:
        if live:
            callbacks["on_frame"] = print_status()
        else:
            from tqdm import tqdm

            state = {}

            def on_start(outcome, pipeline):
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

    def announce(outcome, pipeline):  # the live outputs' addresses, as soon as they listen
        resume_gc()  # the session is built: start-up is over
        if outcome.foxglove_url:
            sys.stderr.write(f"streamcap: Foxglove: open {outcome.foxglove_url} (3D panel, display frame \"world\")\n")
        if outcome.vmc_targets:
            sys.stderr.write(f"streamcap: VMC: sending to {outcome.vmc_targets}\n")
        if "on_start" in callbacks:
            callbacks["on_start"](outcome, pipeline)

    def compiling(note: str) -> None:  # numba compiles (a cold cache): it makes plenty of garbage
        resume_gc()
        if not quiet:
            sys.stderr.write(note)

    if step_feedback is not None:  # a stepped replay prints each frame's line instead of a progress bar
        callbacks["on_frame"] = step_feedback
    # warnings (e.g. a rejected input file, named) go above the progress bar, not into it
    with logging_redirect_tqdm() if bar is not None else contextlib.nullcontext():
        try:
            with announce_compilation(compiling):
                outcome = asyncio.run(run_session_async(config, step=step, **{**callbacks, "on_start": announce}))
        finally:
            if bar and "bar" in bar:
                bar["bar"].refresh()  # tqdm skips drawing updates that come fast: show the final count
                bar["bar"].close()
            if live and not quiet:
                sys.stderr.write("\n")
    return outcome


def _report(outcome) -> None:
    m = outcome.metrics.summary()
    print(f"session {outcome.session_id}: {m['frames_out']} frames, {m['bodies_out']} body frames, "
          f"{m['fps']:.1f} frames/s processed")
    print(f"  source: {outcome.source} at {outcome.fps:g} frames/s ({outcome.fps_origin})")
    print(f"  fit: {outcome.fitter}")
    for line in summary_lines(m, outcome.policy):
        print(f"  {line}")
    dropped = {**m["dropped"], **({r.reason: r.count for r in outcome.stats.dropped_by_reason} if outcome.stats else {})}
    if dropped or m["rejected"]:
        print(f"  dropped: {dropped or 'none'}  rejected: {m['rejected'] or 'none'}")
    if len(outcome.mcap_paths) > 1:
        print(f"  MCAP recording in {len(outcome.mcap_paths)} files: {outcome.mcap_paths[0]} ... {outcome.mcap_paths[-1]}")
    elif outcome.mcap_paths:
        print(f"  MCAP recording: {outcome.mcap_paths[0]}  ({command_name()} inspect {outcome.mcap_paths[0]}; opens in Foxglove)")
    if outcome.jsonl_path:
        print(f"  JSON Lines: {outcome.jsonl_path}")
    if outcome.npz_path:
        print(f"  per-track npz: {outcome.npz_path}/")
    if outcome.zenoh_keys is not None:
        k = outcome.zenoh_keys
        where = ", ".join(outcome.zenoh_endpoints) or "in-process only"
        print(f"  Zenoh ({where}): body {k.body()}  stats {k.stats}  skeleton {k.skeleton}  session {k.session}  "
              f"history {k.history}  liveliness {k.alive()}")
    if outcome.foxglove_url:
        print(f"  Foxglove (live, while the session ran): {outcome.foxglove_url}  (3D panel, display frame \"world\")")
    if outcome.vmc_targets:
        print(f"  VMC (OSC/UDP): {outcome.vmc_targets}")
    if outcome.stopped_by_signal:
        print("  stopped by signal; recordings closed")


def command_name() -> str:
    """How to run streamcap again from this shell: the entry point as invoked (e.g.
    .venv/bin/streamcap, which works without activating the venv) or `<python> -m streamcap.cli`."""
    argv0 = Path(sys.argv[0])
    if argv0.name == "streamcap":
        return os.path.relpath(argv0) if argv0.is_absolute() and argv0.is_relative_to(Path.cwd()) else str(argv0)
    python = Path(sys.executable)
    return f"{os.path.relpath(python) if python.is_relative_to(Path.cwd()) else python} -m streamcap.cli"


def _require_frames(outcome, why: str) -> None:
    """A session that processed nothing (and was not interrupted) failed: say why instead of a summary of nothing."""
    if outcome.metrics.frames_out == 0 and not outcome.stopped_by_signal:
        raise RuntimeError(f"nothing processed from {outcome.source} ({why})")


def exit_code(outcome) -> int:
    """0, or the shell's code for the signal that stopped the session (SIGINT 130, SIGTERM 143)."""
    return exit_code_for_signal(outcome.stop_signal) if outcome.stopped_by_signal else 0


def summary_lines(metrics: dict, policy: str) -> list[str]:
    """The summary's lines on bodies by fit status, latency and per-stage times (SessionMetrics.summary())."""

    by_status = metrics["bodies_by_status"]
    counts = ", ".join(f"{s.value.replace('_', ' ')} {by_status[s.value]}" for s in FitStatus if by_status.get(s.value))
    lines = [f"body frames by status: {counts or 'none'}  (what each means: docs/OUTPUTS.md)"]
    fitted = by_status.get(FitStatus.FITTED.value, 0) + by_status.get(FitStatus.INCONSISTENT.value, 0)
    to_fit = metrics["bodies_out"] - by_status.get(FitStatus.TRIANGULATED.value, 0) - by_status.get(FitStatus.SINGLE_VIEW.value, 0)
    if to_fit and fitted < to_fit / 2:
        lines.append(f"WARNING: only {fitted} of {to_fit} body frames were fitted: check the keypoint layout (--layout), "
                     "the calibration and the cameras")
    if metrics["shin_samples"] >= 10 and not HUMAN_SHIN_M[0] <= metrics["shin_m_p50"] <= HUMAN_SHIN_M[1]:
        lines.append(f"WARNING: the bodies' median shin (knee to ankle) is {1000 * metrics['shin_m_p50']:.0f} mm, "
                     f"no human's ({1000 * HUMAN_SHIN_M[0]:.0f}-{1000 * HUMAN_SHIN_M[1]:.0f} mm): check the keypoint layout "
                     "(--layout) and the calibration's units")
    lat = metrics["latency_ms"]
    if policy == "live":
        lines.append(f"latency p50 {lat['p50']:.1f} ms p99 {lat['p99']:.1f} ms (last camera message -> bodies published)")
    else:
        lines.append(f"latency p50 {lat['p50']:.1f} ms p99 {lat['p99']:.1f} ms, queueing included (an offline source reads "
                     "ahead and frames wait in the stage queues; live latency: tools/bench_engine.py)")
    stages = ", ".join(f"{k} {v:.1f}" for k, v in metrics["stage_ms_p50"].items())
    queues = ", ".join(f"{k} {v:.1f}" for k, v in metrics["queue_ms_p50"].items())
    lines.append(f"per stage p50 ms: compute {stages or 'none'}; waiting in queue {queues or 'none'}")
    return lines


def run_config(args: argparse.Namespace):
    """The validated configuration `streamcap run` builds from its parsed arguments (what
    tools/bench_realdata.py runs too, so that a benchmark and the command line cannot differ)."""
    from streamcap.engine.config import from_dict, load_pipeline, validate  # lazy: a sub-command loads only what it uses (start-up time)

    if args.pipeline and args.source:
        raise ConfigError("give either a pipeline TOML or --source, not both")
    if args.pipeline:
        base = load_pipeline(args.pipeline)
    elif args.source:
        base = from_dict({"source": _source_config(args.source, args)}, f"--source {args.source}")
    else:
        raise ConfigError("run: expected a pipeline TOML or --source openpose:<DIR> | video:<DIR|GLOB> | 4da:<DIR> | mcap:<REC> | studio | zenoh")
    return validate(_config_from_args(args, base), args.pipeline or "command line")


def config_for_run(argv: list[str]):
    """`streamcap run ARGV...` -> the configuration it runs (parses like the command line)."""
    return run_config(build_parser().parse_args(["run", *argv]))


def cmd_run(args) -> int:
    config = run_config(args)
    step, step_feedback = _stdin_step(config.source.path) if config.source.step else (None, None)
    outcome = _run_with_progress(config, args.quiet, step, step_feedback)
    _require_frames(outcome, "--step: stdin ended or q before the first frame" if step else "the source yielded no frames")
    _report(outcome)
    return exit_code(outcome)


def demo_config(args: argparse.Namespace):
    """The configuration `streamcap demo` runs."""
    from streamcap.engine.config import from_dict  # lazy: a sub-command loads only what it uses (start-up time)

    base = from_dict({
        "session": {"id": "demo"},
        "source": {"kind": "studio", "scene": args.scene, "frames": args.frames, "views": args.views, "people": args.people,
                   "speed": 0.0 if args.fast or args.no_zenoh else 1.0},
        "sinks": {"mcap": {"path": DEMO_MCAP}},
    }, "streamcap demo")
    if not args.no_zenoh:
        # listens on the default endpoint only when told nowhere else (a failure to start is an error)
        listen = args.zenoh_listen or ([] if args.zenoh_connect or args.zenoh_config else [DEMO_ENDPOINT])
        base = from_dict({"sinks": {"zenoh": {"enabled": True, "listen": listen, "connect": args.zenoh_connect,
                                              "config": args.zenoh_config or "", "mode": args.zenoh_mode or ""}}},
                         "streamcap demo", base=base)
    args.zenoh_listen, args.zenoh_connect, args.zenoh_config, args.zenoh_mode = [], [], None, None
    return _config_from_args(args, base)


def cmd_demo(args) -> int:
    config = demo_config(args)
    outcome = _run_with_progress(config, args.quiet)
    _report(outcome)
    if outcome.zenoh_keys is not None:
        print(f"  (the session has ended; `{command_name()} replay {outcome.mcap_paths[0]} --speed 1 --zenoh-listen {DEMO_ENDPOINT}` "
              f"publishes it again, as session {outcome.session_id}, for a client)")
    return exit_code(outcome)


def _stdin_step(recording: str):
    """--step: (step, on_frame). Each Enter lets one frame through; the next prompt waits for that
    frame's line: index, t (seconds since the recording's first input frame), people, fit statuses."""
    from streamcap.io import recording as R  # lazy: a sub-command loads only what it uses (start-up time)

    with R.RecordingReader(recording) as reader:
        first = next(iter(reader.messages(R.TOPIC_INPUT_FRAMES)), None)
    origin_ns = first.message.timestamp_ns if first is not None else 0
    steps = {"asked": 0, "shown": 0}

    async def step() -> bool:
        deadline = time.monotonic() + 60.0  # a frame the engine never finishes must not hang the prompt
        while steps["shown"] < steps["asked"] and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        sys.stderr.write("[Enter: next frame, q: quit] ")
        sys.stderr.flush()
        line = await asyncio.to_thread(sys.stdin.readline)
        steps["asked"] += 1
        return bool(line) and line.strip().lower() != "q"

    def on_frame(result, metrics) -> None:
        statuses = Counter(getattr(p.status, "value", p.status) for p in result.people)
        fit = ", ".join(f"{n} {s}" for s, n in sorted(statuses.items())) or "nobody"
        sys.stderr.write(f"frame {result.frame.index}  t {(result.frame.timestamp_ns - origin_ns) / 1e9:.3f} s  "
                         f"people {len(result.people)}  fit: {fit}\n")
        sys.stderr.flush()
        steps["shown"] += 1

    return step, on_frame


def cmd_replay(args) -> int:
    from streamcap.engine.config import from_dict  # lazy: a sub-command loads only what it uses (start-up time)

    src = {"kind": "mcap", "path": args.recording, "speed": args.speed or 0.0, "step": bool(args.step), "start_s": args.start_s}
    config = _config_from_args(args, from_dict({"source": src}, "streamcap replay"))
    step, step_feedback = _stdin_step(args.recording) if args.step else (None, None)
    outcome = _run_with_progress(config, args.quiet or args.step, step, step_feedback)
    _require_frames(outcome, "--step: stdin ended or q before the first frame" if step else "its input frames yielded nothing")
    _report(outcome)
    return exit_code(outcome)


def inspect_recording(path: str | Path) -> dict:
    """What `streamcap inspect` prints, as a dict (sessions, topics, people, frames, drops, latency)."""
    from streamcap.io import recording as R  # lazy: a sub-command loads only what it uses (start-up time)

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
    if args.plot:
        from streamcap.io.plot import plot_recording  # lazy: a sub-command loads only what it uses (start-up time)

        plot_recording(args.recording, args.plot)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"{info['path']}{'  (TRUNCATED: ' + info['recovery_note'] + ')' if info['truncated'] else ''}")
    for s in info["sessions"]:
        print(f"session {s['id']}: source {s['source']}, body model {s['body_model']}, cameras {', '.join(s['cameras'])}")
    print(f"frames recorded: {info['frames']} over {info['duration_s']:.2f} s")
    print("people: " + (", ".join(f"track {t}: {n} frames" for t, n in info["people"].items()) or "none"))
    if info["body_frames_by_status"]:
        print(f"body frames by status: {info['body_frames_by_status']}")
    if "dropped" in info:
        if info["frames_processed"] != info["frames"]:  # statistics go out every few frames: say when these were
            print(f"statistics after {info['frames_processed']} frames (the last statistics message"
                  f"{'; the recording was cut off after it' if info['truncated'] else ''}):")
        print(f"processed {info['frames_processed']} frames at {info['frames_per_second']} frames/s; "
              f"dropped: {info['dropped'] or 'none'}; rejected: {info['rejected'] or 'none'}")
        print("latency ms (p50 / p99 / max): " + ", ".join(
            f"{k} {v['p50']:.2f}/{v['p99']:.2f}/{v['max']:.2f}" for k, v in info["latency_ms"].items()))
    print("topics:")
    for t, d in info["topics"].items():
        print(f"  {t:28s} {d['type']:34s} {d['messages']}")
    if args.plot:
        print(f"plot: {args.plot}")
    return 0


def cmd_render(args) -> int:
    from streamcap.io.render import render_recording  # lazy: a sub-command loads only what it uses (start-up time)

    cameras = _camera_names(args.camera) if args.camera else None
    done = render_recording(args.recording, args.out, cameras=cameras, frame_index=args.frame, tile_width=args.width,
                            zoom=args.zoom, max_frames=args.max_frames)
    w, h = done["size"]
    print(f"{done['path']}: {done['frames']} frame{'s' if done['frames'] != 1 else ''} from frame {done['first_frame']}, {w}x{h} px, "
          f"cameras {', '.join(done['cameras'])}" + (f", {done['fps']:.2f} frames/s" if done["frames"] > 1 else ""))
    return 0


def cmd_repair(args) -> int:
    from streamcap.io.recording import repair_recording  # lazy: a sub-command loads only what it uses (start-up time)

    src = Path(args.recording)
    out = Path(args.out) if args.out else src.with_name(src.stem + ".repaired.mcap")
    summary = repair_recording(src, out)
    frames = summary.message_counts.get("/streamcap/input/frames", 0)
    print(f"{out}: {summary.message_count} messages ({frames} frames) in {summary.chunk_count} chunks, with summary and indexes")
    return 0


def cmd_cameras(args) -> int:
    """Publish a recording's input frames per camera on streamcap/<session>/input/<camera>, paced at
    --fps on the wall clock and stamped with each tick's time: a live camera rig (or, with
    --cameras and a shared --start-at, one node of it) for `run pipelines/live_zenoh.toml`."""
    from streamcap.io import recording as R  # lazy: a sub-command loads only what it uses (start-up time)
    from streamcap.io.convert import frame_from_proto  # lazy: a sub-command loads only what it uses (start-up time)
    from streamcap.io.zenoh_transport import CameraPublisher, camera_message, open_session, zenoh_config  # lazy: a sub-command loads only what it uses (start-up time)

    cfg = zenoh_config(listen=args.zenoh_listen, connect=args.zenoh_connect, mode=args.zenoh_mode, config_file=args.zenoh_config)
    with R.RecordingReader(args.recording) as reader, open_session(cfg) as session:
        if reader.truncated:
            logging.getLogger(__name__).warning("%s is truncated (the writer did not finish): publishing its complete part (%s)",
                                                args.recording, reader.summary().recovery_note)
        cameras = [c.name for c in reader.session_info().rig.cameras]
        if args.cameras:
            wanted = _camera_names(args.cameras)
            unknown = sorted(set(wanted) - set(cameras))
            if unknown:
                raise ValueError(f"--cameras: {unknown} not in {args.recording}'s rig {cameras}")
            cameras = [c for c in cameras if c in wanted]
        pub = CameraPublisher(session, args.session, cameras)
        if not pub.wait_for_subscriber(args.wait):
            raise RuntimeError(f"no subscriber on streamcap/{args.session}/input/* after {args.wait} s: is the engine running?")
        take = [frame_from_proto(m.message) for m in reader.messages(R.TOPIC_INPUT_FRAMES)]
        if not take:
            raise ValueError(f"{args.recording}: no input frames to publish")
        total = args.frames or len(take)
        period = 1.0 / args.fps
        start = time.time() if args.start_at is None else args.start_at
        # tick i is captured at start + i * period on every node of the rig; a node that starts (or
        # restarts) late joins at the rig's current tick, as a hardware-triggered camera would
        first = max(0, math.ceil((time.time() - start) / period))
        print(f"cameras {', '.join(cameras)}: publishing ticks {first}..{total - 1} on streamcap/{args.session}/input/*",
              flush=True)
        for i in range(first, total):
            at = start + i * period
            delay = at - time.time()
            if delay > 0:
                time.sleep(delay)
            stamp = int(at * 1e9)
            for cam, detections in take[i % len(take)].views.items():
                if cam in cameras:
                    pub.publish(cam, camera_message(cam, i, stamp, detections))
        pub.close()
    print(f"published {max(0, total - first)} frames × {len(cameras)} cameras on streamcap/{args.session}/input/*")
    return 0


def cmd_router(args) -> int:
    """A Zenoh router in this process (no zenohd binary needed) until SIGINT (130) or SIGTERM (143)."""
    import signal

    from streamcap.io.zenoh_transport import listen_endpoints, open_session, zenoh_config  # lazy: a sub-command loads only what it uses (start-up time)

    cfg = zenoh_config(listen=args.listen, connect=args.connect, mode="router", config_file=args.config)
    endpoints = listen_endpoints(cfg)
    if not endpoints:
        raise ValueError("router: expected --listen ENDPOINT (or listen/endpoints in --config)")
    stop = threading.Event()
    received = []

    def on_signal(signum, _frame):
        received.append(signum)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    with open_session(cfg) as session:
        print(f"router {session.zid()} listening on {', '.join(endpoints)}"
              + (f", connected to {', '.join(args.connect)}" if args.connect else ""), flush=True)
        while not stop.wait(1.0):
            pass
    return 128 + received[0]


def cmd_certs(args) -> int:
    from streamcap.io.certs import make_test_certificates  # lazy: a sub-command loads only what it uses (start-up time)

    written = make_test_certificates(args.out, hosts=args.host or ["localhost", "127.0.0.1"],
                                     clients=args.client or ["client"], days=args.days)
    for name, path in written.items():
        print(f"{name:14s} {path}")
    print("test certificates only (keys unencrypted): README 'Deploying across machines' shows the Zenoh config that uses them")
    return 0


def cmd_detect(args) -> int:
    """Detect every frame of each video and write OpenPose JSON folders (readable by --source openpose:)."""
    from streamcap.session import detector_config  # lazy: a sub-command loads only what it uses (start-up time)
    from streamcap.io.video import detect_to_openpose, find_videos  # lazy: a sub-command loads only what it uses (start-up time)

    videos = [v for spec in args.videos for v in find_videos(spec)]
    total = detect_to_openpose(videos, args.out, detector_config(_detector_source(args)), layout=args.layout,
                               progress=not args.quiet)
    print(f"detected {total} frames in {len(videos)} videos; OpenPose JSON folders in {args.out}/ "
          f"(streamcap run --source openpose:{args.out} --calibration ...)")
    return 0


def cmd_camera(args) -> int:
    from streamcap.session import detector_config  # lazy: a sub-command loads only what it uses (start-up time)
    from streamcap.io.camera_node import run_camera_node  # lazy: a sub-command loads only what it uses (start-up time)

    stats = run_camera_node(args.input, args.name, args.session, connect=args.zenoh_connect, listen=args.zenoh_listen,
                            detector=detector_config(_detector_source(args)), realtime=False if args.no_realtime else None,
                            loop=args.loop, max_frames=args.max_frames, wait_s=args.wait,
                            send_images_fps=args.send_images, image_width=args.image_width)
    print(f"camera {args.name}: {stats.summary()} on streamcap/{args.session}/input/{args.name}")
    return 0


def cmd_calibrate(args) -> int:
    from streamcap.calibrate.command import run  # lazy: a sub-command loads only what it uses (start-up time)

    return run(args)


SESSION_COMMANDS = ("run", "demo", "replay")  # through `_run_with_progress`, which resumes garbage collection
COMMANDS = {"run": cmd_run, "demo": cmd_demo, "replay": cmd_replay, "inspect": cmd_inspect, "repair": cmd_repair, "cameras": cmd_cameras,
            "render": cmd_render, "router": cmd_router, "certs": cmd_certs, "detect": cmd_detect, "camera": cmd_camera,
            "calibrate": cmd_calibrate}


def exit_now(code: int) -> None:
    """End the process with `code` once output is flushed and atexit handlers ran, skipping the
    interpreter's teardown of torch, numba and zenoh (1-4 s after the summary, measured). Every
    recording is closed before the summary is printed."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    atexit._run_exitfuncs()
    os._exit(code)


def main(argv: list[str] | None = None) -> int:
    if argv is None:  # the command itself (not a call from Python): the process ends with the command
        pause_gc()  # until a session is built (`_run_with_progress`) or a command that builds none starts
        exit_now(main(sys.argv[1:]))
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command not in SESSION_COMMANDS:
        resume_gc()
    logging.basicConfig(level=logging.DEBUG if args.debug else logging.WARNING, format="streamcap: %(levelname)s: %(message)s")
    if args.command is None:
        parser.print_help()
        return 0
    return run_guarded(f"streamcap {args.command}", lambda: COMMANDS[args.command](args), debug=args.debug)


if __name__ == "__main__":
    sys.exit(main())
