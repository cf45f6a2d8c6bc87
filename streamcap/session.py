"""One engine session from a configuration: build source, stages and sinks, run, close.

`run_session(config)` is what `streamcap run/demo/replay` call; it returns a `SessionOutcome`
that says where everything went (MCAP path, Zenoh keys) and the session's metrics.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numba.core.event
import numpy as np

from streamcap.cameras.calibration import check_capture_rig
from streamcap.engine.config import PipelineConfig, SourceConfig, parse_host_port, validate
from streamcap.engine.limits import InputLimits
from streamcap.engine.metrics import SessionMetrics
from streamcap.engine.pipeline import Pipeline
from streamcap.engine.stages import create_fitter, create_tracker
from streamcap.io.convert import session_info_to_proto, skeleton_to_proto
from streamcap.io.schema import pb
from streamcap.results import ProcessedFrame

log = logging.getLogger(__name__)


@dataclass
class SessionOutcome:
    session_id: str
    metrics: SessionMetrics
    source: str
    fitter: str
    skeleton_note: str
    mcap_path: Path | None = None
    mcap_paths: list[Path] = field(default_factory=list)  # the files of a split recording (sinks.mcap.split), else [mcap_path]
    jsonl_path: Path | None = None
    npz_path: Path | None = None
    zenoh_keys: Any = None  # streamcap.io.zenoh_transport.Keys when publishing on Zenoh
    zenoh_endpoints: list[str] = field(default_factory=list)
    stats: pb.PipelineStats | None = None
    stopped_by_signal: bool = False
    foxglove_url: str | None = None  # ws://host:port of the live Foxglove server
    vmc_targets: str | None = None  # "host:port..port" the VMC bundles went to
    stop_signal: int = 0  # the signal that stopped it (SIGINT, SIGTERM), 0 when none did
    policy: str = ""  # "live" | "replay" (engine.policy)
    fps: float = 0.0  # the source's frame rate
    fps_origin: str = ""  # where that rate came from: "source.fps", "the videos", "assumed: ..."


def skeleton_template(body_model: str, num_betas: int | None = None, num_expression: int | None = None,
                      model=None) -> tuple[pb.SkeletonDefinition, str]:
    """The body model's template SkeletonDefinition (betas 0) and a note on where it came from.

    num_betas / num_expression: the lengths the fitter's BodyFrames carry (default: the model's).
    model: that body model already loaded (the fitter's; its rest joints at betas 0 are the same
    whatever number of coefficients it keeps), else it is loaded here.
    When the model cannot be loaded the definition still names the 55 SMPL-X joints, their parents
    and the 135 keypoints, but its rest offsets are zero and model_name says why.
    """
    try:
        import torch

        from streamcap.body import load_model  # lazy: a session loads only the source, sinks and model its configuration names

        model = model if model is not None else load_model(body_model)
        with torch.no_grad():
            out = model.forward(keypoints_only=True)
        joints = out.joints[0].detach().cpu().numpy().astype(np.float64)
        valid = np.asarray(out.keypoint_valid.detach().cpu().numpy() if hasattr(out.keypoint_valid, "detach") else out.keypoint_valid)
        data = model.data
        name = body_model if body_model == "default" else Path(body_model).name
        msg = skeleton_to_proto(name, joints, num_betas=num_betas or data.num_betas,
                                num_expression=data.num_expression if num_expression is None else num_expression,
                                keypoint_valid=valid)
        return msg, f"body model {name}"
    except Exception as e:  # the engine still runs (triangulated keypoints) without a body model
        note = f"body model {body_model!r} unavailable ({type(e).__name__}: {e}); skeleton has zero rest offsets"
        log.warning(note)
        return skeleton_to_proto(f"unavailable:{body_model}", np.zeros((55, 3))), note


def load_rig(path: str | Path):
    """A calibration file/folder (any format streamcap.cameras.calibration reads) or a streamcap
    recording (the rig of its SessionInfo)."""
    if str(path).endswith(".mcap"):
        from streamcap.io.convert import rig_from_proto  # lazy: a session loads only the source, sinks and model its configuration names
        from streamcap.io.recording import RecordingReader  # lazy: a session loads only the source, sinks and model its configuration names

        with RecordingReader(path) as reader:
            return rig_from_proto(reader.session_info().rig, where=str(path))
    from streamcap.cameras.calibration import load_calibration  # lazy: a session loads only the source, sinks and model its configuration names

    return load_calibration(path)


def build_source(config: PipelineConfig, zenoh_session=None, step=None):
    """The configured source (streamcap.io.sources / zenoh_transport), restricted to
    source.cameras when that is given (every kind; the rig keeps its calibration order)."""
    from streamcap.io import sources  # lazy: a session loads only the source, sinks and model its configuration names

    src = config.source
    limits = InputLimits.from_config(config.engine)
    kind = src.kind
    fps = src.fps
    cameras = list(src.cameras) or None
    if kind == "studio":
        return sources.studio_source(scene=src.scene, views=src.views, people=src.people, frames=src.frames, seed=src.seed,
                                     fps=fps, detector=src.detector, cameras=cameras, speed=src.speed or None)
    if kind == "openpose":
        return sources.openpose_source(src.path, src.calibration, layout=src.layout, fps=fps,
                                       videos=src.videos or None, cameras=cameras, limits=limits,
                                       time_offsets=src.time_offsets or None)
    if kind == "video":
        return sources.video_source(src.path, src.calibration, fps=fps, cameras=cameras, detector=detector_config(src),
                                    time_offsets=src.time_offsets or None)
    if kind == "4da":
        return sources.fourdassoc_source(src.path, fps=fps, cameras=cameras)
    if kind == "mcap":
        return sources.mcap_source(src.path, speed=src.speed or None, step=step, start_s=src.start_s, cameras=cameras)
    if kind == "zenoh":
        from streamcap.io.zenoh_transport import ZenohCameraSource  # lazy: a session loads only the source, sinks and model its configuration names

        rig = sources.select_cameras(load_rig(src.calibration), cameras, f"zenoh:{src.calibration}: source.cameras")
        return ZenohCameraSource(rig, zenoh_session, config.session.id, fps=fps or 30.0,
                                 tolerance_s=src.tolerance_s, max_wait_s=src.max_wait_s,
                                 idle_timeout_s=src.idle_timeout_s or None, limits=limits,
                                 max_clock_offset_s=src.max_clock_offset_s)
    raise ValueError(f"source.kind: unknown {kind!r}")


def detector_config(src: SourceConfig):
    """The built-in detector's options from a video source's keys (the fields of the same names)."""
    from streamcap.detect.detector import DetectorConfig  # lazy: a session loads only the source, sinks and model its configuration names

    return DetectorConfig(hands=src.hands, face=src.face, hand_model=src.hand_model, redetect_every=src.redetect_every,
                          tile_size=src.tile_size, max_people=src.max_people, threads=src.threads,
                          hands_face_every=src.hands_face_every, body_every=src.body_every)


def default_session_id(config: PipelineConfig) -> str:
    """session.id, else a replayed recording's own session id (so its clients' URIs still work),
    else <source kind>-<local time>."""
    if config.session.id:
        return config.session.id
    src = config.source
    if src.kind == "mcap" and Path(src.path or "").is_file():
        from streamcap.io.recording import RecordingReader  # lazy: a session loads only the source, sinks and model its configuration names

        with RecordingReader(src.path) as reader:
            return reader.session_info().session_id
    return f"{src.kind}-{time.strftime('%Y%m%dT%H%M%S')}"


class StartupClock:
    """Wall and CPU seconds of a session's start-up stages, for `--debug`'s `start-up:` line
    (tools/bench_startup.py --stages reads it). The CPU seconds before the first stage are the
    process's until the session began: its imports and configuration."""

    def __init__(self) -> None:
        self.stages: list[tuple[str, float, float]] = [("before the session", 0.0, time.process_time())]
        self._wall, self._cpu = time.perf_counter(), time.process_time()

    def mark(self, stage: str) -> None:
        wall, cpu = time.perf_counter(), time.process_time()
        self.stages.append((stage, wall - self._wall, cpu - self._cpu))
        self._wall, self._cpu = wall, cpu

    def __str__(self) -> str:
        return ", ".join(f"{name} {wall:.3f} s wall {cpu:.3f} s CPU" if wall else f"{name} {cpu:.3f} s CPU"
                         for name, wall, cpu in self.stages)


async def run_session_async(
    config: PipelineConfig | dict,
    *,
    on_frame: Callable[[ProcessedFrame, SessionMetrics], None] | None = None,
    step=None,
    handle_signals: bool = True,
    on_start: Callable[[SessionOutcome, Any], None] | None = None,
) -> SessionOutcome:
    """Run one session to its end (source exhausted, max_frames, or SIGINT/SIGTERM). `config`: a
    PipelineConfig, or a TOML-shaped dict of the options that differ from the defaults."""
    from streamcap.io import sinks as S  # lazy: a session loads only the source, sinks and model its configuration names
    from streamcap.io import sources  # lazy: a session loads only the source, sinks and model its configuration names
    from streamcap.io.zenoh_transport import ZENOH_MESSAGE_HEADROOM, Keys, open_session, zenoh_config  # lazy: a session loads only the source, sinks and model its configuration names

    clock = StartupClock()
    config = validate(config)
    config.session.id = session_id = default_session_id(config)
    zcfg = config.sinks.zenoh
    use_zenoh = zcfg.enabled or config.source.kind == "zenoh"
    policy = config.engine.policy
    async with contextlib.AsyncExitStack() as stack:
        zsession = None
        if use_zenoh:
            # Zenoh refuses a message well over the camera-message cap before reassembling it (the
            # source counts one over the cap itself as oversize)
            zsession = stack.enter_context(open_session(zenoh_config(
                listen=zcfg.listen, connect=zcfg.connect, mode=zcfg.mode or None, config_file=zcfg.config or None,
                max_message_bytes=config.engine.max_input_bytes + ZENOH_MESSAGE_HEADROOM)))
        clock.mark("configuration" + (" and Zenoh" if use_zenoh else ""))
        source = build_source(config, zsession, step)
        check_capture_rig(source.rig, source.description)
        clock.mark("source")
        independent = config.engine.independent_frames
        # replay births in one frame, so that its output does not depend on timing
        fitter, fitter_note = create_fitter(config.fit, rig=source.rig, independent_frames=independent,
                                            birth_stages_per_frame=config.engine.live_birth_stages_per_frame if policy == "live" else 0)
        clock.mark("fitter")
        tracker = create_tracker(source.rig, config.tracking, independent_frames=independent)
        clock.mark("tracker")
        # a fitter may fit fewer shape/expression coefficients than the model has
        skeleton, skeleton_note = skeleton_template(config.fit.body_model, getattr(fitter, "num_betas", None),
                                                    getattr(fitter, "num_expression", None), model=getattr(fitter, "model", None))
        info = session_info_to_proto(session_id, getattr(source, "clock_start_ns", 0), source.rig, body_model=config.fit.body_model,
                                     config=config.to_dict(), source=source.description)
        outcome = SessionOutcome(session_id=session_id, metrics=None, source=source.description, fitter=fitter_note,
                                 skeleton_note=skeleton_note, policy=policy)
        if config.source.kind == "zenoh":
            outcome.fps, outcome.fps_origin = config.source.fps or 30.0, "source.fps" if config.source.fps else sources.ASSUMED
        else:
            outcome.fps, outcome.fps_origin = getattr(source, "fps", 0.0), getattr(source, "fps_origin", "")
        file_sinks, stream_sinks = [], []
        try:
            sc = config.sinks
            if sc.mcap.path:
                m = sc.mcap
                outcome.mcap_path = Path(m.path)
                images = S.ImageOptions(fps=m.image_fps, width=m.image_width, quality=m.image_quality) if m.images else None
                feed = None
                if images is not None and config.source.kind == "zenoh":  # camera nodes' --send-images
                    from streamcap.io.zenoh_images import ZenohImageFeed  # lazy: a session loads only the source, sinks and model its configuration names

                    feed = ZenohImageFeed(zsession, session_id, source.rig.names, window_ns=2 * source.synchronizer.tolerance_ns,
                                          count=source.synchronizer.stats.count, limits=InputLimits.from_config(config.engine),
                                          max_clock_offset_s=config.source.max_clock_offset_s)
                mcap_sink = S.McapSink(outcome.mcap_path, info, skeleton, scene=m.scene, images=images, split=m.split,
                                       image_feed=feed)
                file_sinks.append(mcap_sink)
                outcome.mcap_paths = mcap_sink.paths
            if sc.jsonl.path:
                outcome.jsonl_path = Path(sc.jsonl.path)
                file_sinks.append(S.JsonlSink(outcome.jsonl_path))
            if sc.npz.path:
                outcome.npz_path = Path(sc.npz.path)
                file_sinks.append(S.NpzSink(outcome.npz_path))
            if zcfg.enabled:
                congestion = zcfg.congestion or ("drop" if policy == "live" else "block")
                stream_sinks.append(S.ZenohSink(zsession, session_id, info, skeleton, history_size=zcfg.history_size,
                                                 congestion=congestion, alive_grace_s=zcfg.alive_grace_s))
                outcome.zenoh_keys = Keys(session_id)
                outcome.zenoh_endpoints = list(zcfg.listen) + list(zcfg.connect)
            fox = sc.foxglove
            if fox.listen:
                from streamcap.io.foxglove_live import FoxgloveLiveSink  # lazy: a session loads only the source, sinks and model its configuration names

                host, port = parse_host_port(fox.listen, "sinks.foxglove.listen", "8765", allow_any_port=True)
                live = FoxgloveLiveSink(host, port, session_id, source.rig, meshes=fox.meshes,
                                        body_model=config.fit.body_model, mesh_fps=fox.mesh_fps, backlog=fox.backlog)
                stream_sinks.append(live)
                outcome.foxglove_url = live.url
            vmc = sc.vmc
            if vmc.target:
                from streamcap.io.vmc import VmcSink  # lazy: a session loads only the source, sinks and model its configuration names

                host, port = parse_host_port(vmc.target, "sinks.vmc.target", "127.0.0.1:39539")
                stream_sinks.append(VmcSink(host, port, world_up=info.world_up, max_people=vmc.max_people))
                outcome.vmc_targets = f"{host}:{port}..{port + vmc.max_people - 1}"
        except BaseException:
            for s in stream_sinks + file_sinks:
                s.close()
            raise
        synchronizer = getattr(source, "synchronizer", None)
        # the live streams first: a client's latency does not include the recording's encoding and writes
        fanout = S.Fanout(stream_sinks + file_sinks, session_id, source.rig.names, template=skeleton,
                          extra_dropped=(lambda: {f"sync_{k}": v for k, v in synchronizer.stats.snapshot().items()}) if synchronizer else None)
        pipeline = Pipeline(source, tracker, fitter, [fanout], policy=policy, queue_size=config.engine.queue_size,
                            live_stage_slots=config.engine.live_stage_slots,
                            live_births_per_frame=config.engine.live_births_per_frame,
                            max_frames=config.engine.max_frames or None, stats_every=config.engine.stats_every,
                            stats_interval_s=config.engine.stats_interval_s,
                            limits=InputLimits.from_config(config.engine), on_frame=on_frame)
        clock.mark("skeleton and sinks")
        log.debug("start-up: %s", clock)
        loop = asyncio.get_running_loop()
        signals_installed = []
        if handle_signals:
            def stop(sig):
                outcome.stopped_by_signal = True
                outcome.stop_signal = int(sig)
                pipeline.request_stop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                try:
                    loop.add_signal_handler(sig, stop, sig)
                    signals_installed.append(sig)
                except (NotImplementedError, RuntimeError, ValueError):
                    pass  # not the main thread: the caller stops the pipeline itself
        if on_start is not None:
            on_start(outcome, pipeline)
        try:
            outcome.metrics = await pipeline.run()
        finally:
            for sig in signals_installed:
                loop.remove_signal_handler(sig)
        outcome.stats = fanout.last_stats
    return outcome


def run_session(config: PipelineConfig | dict, **kwargs) -> SessionOutcome:
    """Synchronous wrapper of `run_session_async` (one event loop for the session)."""
    return asyncio.run(run_session_async(config, **kwargs))


class _FirstCompilation(numba.core.event.Listener):
    def __init__(self, write: Callable[[str], None]) -> None:
        self.write, self.said = write, False

    def on_start(self, event) -> None:
        if not self.said:
            self.said = True
            self.write("streamcap: compiling the tracker's and fitter's kernels (a first run on this machine, "
                       "under a minute; cached on disk for later runs)\n")

    def on_end(self, event) -> None:
        pass


@contextlib.contextmanager
def announce_compilation(write: Callable[[str], None] = sys.stderr.write):
    """While inside, the first numba compilation (a kernel missing from the on-disk cache: numba
    fires "numba:compile" only then) calls `write` once with a note saying so."""
    with numba.core.event.install_listener("numba:compile", _FirstCompilation(write)):
        yield


def print_status(stream=sys.stderr, every_s: float = 0.5) -> Callable[[ProcessedFrame, SessionMetrics], None]:
    """An on_frame callback printing a one-line live status at most every `every_s` seconds."""
    last = [0.0]

    def on_frame(result: ProcessedFrame, metrics: SessionMetrics) -> None:
        now = time.monotonic()
        if now - last[0] >= every_s:
            last[0] = now
            stream.write(f"\r{metrics.status_line()}  people {len(result.people)}   ")
            stream.flush()

    return on_frame
