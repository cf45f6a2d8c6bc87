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

import numpy as np

from streamcap.cameras.calibration import check_capture_rig
from streamcap.engine.config import validate
from streamcap.engine.metrics import SessionMetrics
from streamcap.engine.pipeline import Pipeline
from streamcap.engine.stages import FrameResult, create_fitter, create_tracker
from streamcap.io.convert import session_info_to_proto, skeleton_to_proto
from streamcap.io.schema import pb

log = logging.getLogger(__name__)


@dataclass
class SessionOutcome:
    session_id: str
    metrics: SessionMetrics
    source: str
    fitter: str
    skeleton_note: str
    mcap_path: Path | None = None
    jsonl_path: Path | None = None
    npz_path: Path | None = None
    zenoh_keys: Any = None  # streamcap.io.zenoh_transport.Keys when publishing on Zenoh
    zenoh_endpoints: list[str] = field(default_factory=list)
    stats: pb.PipelineStats | None = None
    stopped_by_signal: bool = False


def skeleton_template(body_model: str, num_betas: int | None = None, num_expression: int | None = None
                      ) -> tuple[pb.SkeletonDefinition, str]:
    """The body model's template SkeletonDefinition (betas 0) and a note on where it came from.

    num_betas / num_expression: the lengths the fitter's BodyFrames carry (default: the model's).
    When the model cannot be loaded the definition still names the 55 SMPL-X joints, their parents
    and the 135 keypoints, but its rest offsets are zero and model_name says why.
    """
    try:
        import torch

        from streamcap.body import load_model

        model = load_model(body_model)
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
        from streamcap.io.convert import rig_from_proto
        from streamcap.io.recording import RecordingReader

        with RecordingReader(path) as reader:
            return rig_from_proto(reader.session_info().rig, where=str(path))
    from streamcap.cameras.calibration import load_calibration

    return load_calibration(path)


def build_source(config: dict, zenoh_session=None, step=None):
    """The configured source (streamcap.io.sources / zenoh_transport), restricted to
    source.cameras when that is given (every kind; the rig keeps its calibration order)."""
    from streamcap.io import sources

    src = config["source"]
    kind = src["kind"]
    fps = float(src.get("fps") or 0)
    cameras = list(src.get("cameras") or []) or None
    if kind == "studio":
        return sources.studio_source(scene=src["scene"], views=int(src["views"]), people=int(src["people"]),
                                     frames=int(src["frames"]), seed=int(src["seed"]), fps=fps or 30.0,
                                     detector=src.get("detector", "realistic"), cameras=cameras)
    if kind == "openpose":
        return sources.openpose_source(src["path"], src["calibration"], layout=src.get("layout", "body25"),
                                       fps=fps or 30.0, videos=src.get("videos") or None, cameras=cameras,
                                       time_offsets=src.get("time_offsets") or None)
    if kind == "4da":
        return sources.fourdassoc_source(src["path"], fps=fps or 25.0, cameras=cameras)
    if kind == "mcap":
        speed = float(src.get("speed") or 0)
        return sources.mcap_source(src["path"], speed=speed or None, step=step, start_s=float(src.get("start_s") or 0),
                                   cameras=cameras)
    if kind == "zenoh":
        from streamcap.io.zenoh_transport import ZenohCameraSource

        rig = sources.select_cameras(load_rig(src["calibration"]), cameras, f"zenoh:{src['calibration']}: source.cameras")
        idle = src.get("idle_timeout_s")
        return ZenohCameraSource(rig, zenoh_session, config["session"]["id"], fps=fps or 30.0,
                                 tolerance_s=src.get("tolerance_s"), max_wait_s=src.get("max_wait_s"),
                                 idle_timeout_s=float(idle) if idle else None)
    raise ValueError(f"source.kind: unknown {kind!r}")


def default_session_id(config: dict) -> str:
    return config["session"].get("id") or f"{config['source']['kind']}-{time.strftime('%Y%m%dT%H%M%S')}"


async def run_session_async(
    config: dict,
    *,
    on_frame: Callable[[FrameResult, SessionMetrics], None] | None = None,
    step=None,
    handle_signals: bool = True,
    on_start: Callable[[SessionOutcome, Any], None] | None = None,
) -> SessionOutcome:
    """Run one session to its end (source exhausted, max_frames, or SIGINT/SIGTERM)."""
    import zenoh

    from streamcap.io import sinks as S
    from streamcap.io.zenoh_transport import Keys, zenoh_config

    config = validate(config)
    config["session"]["id"] = session_id = default_session_id(config)
    zcfg = config["sinks"]["zenoh"]
    use_zenoh = bool(zcfg.get("enabled")) or config["source"]["kind"] == "zenoh"
    policy = config["engine"]["policy"]
    async with contextlib.AsyncExitStack() as stack:
        zsession = None
        if use_zenoh:
            zsession = stack.enter_context(zenoh.open(zenoh_config(listen=zcfg["listen"], connect=zcfg["connect"])))
        source = build_source(config, zsession, step)
        check_capture_rig(source.rig, source.description)
        independent = bool(config["engine"]["independent_frames"])
        fitter, fitter_note = create_fitter(config["fit"]["solver"], config["fit"]["body_model"], bool(config["fit"]["enabled"]),
                                          rig=source.rig, independent_frames=independent)
        tracker = create_tracker(source.rig, config.get("tracking") or None, independent_frames=independent)
        # a fitter may fit fewer shape/expression coefficients than the model has
        skeleton, skeleton_note = skeleton_template(config["fit"]["body_model"], getattr(fitter, "num_betas", None),
                                                    getattr(fitter, "num_expression", None))
        info = session_info_to_proto(session_id, getattr(source, "clock_start_ns", 0), source.rig, body_model=config["fit"]["body_model"],
                                     config=config, source=source.description)
        outcome = SessionOutcome(session_id=session_id, metrics=None, source=source.description, fitter=fitter_note,
                                 skeleton_note=skeleton_note)
        encoded_sinks = []
        try:
            sc = config["sinks"]
            if sc["mcap"].get("path"):
                outcome.mcap_path = Path(sc["mcap"]["path"])
                encoded_sinks.append(S.McapSink(outcome.mcap_path, info, skeleton, scene=bool(sc["mcap"].get("scene", True))))
            if sc["jsonl"].get("path"):
                outcome.jsonl_path = Path(sc["jsonl"]["path"])
                encoded_sinks.append(S.JsonlSink(outcome.jsonl_path))
            if sc["npz"].get("path"):
                outcome.npz_path = Path(sc["npz"]["path"])
                encoded_sinks.append(S.NpzSink(outcome.npz_path))
            if zcfg.get("enabled"):
                congestion = zcfg.get("congestion") or ("drop" if policy == "live" else "block")
                encoded_sinks.append(S.ZenohSink(zsession, session_id, info, skeleton,
                                                 history_size=int(zcfg["history_size"]), congestion=congestion))
                outcome.zenoh_keys = Keys(session_id)
                outcome.zenoh_endpoints = list(zcfg["listen"]) + list(zcfg["connect"])
        except BaseException:
            for s in encoded_sinks:
                s.close()
            raise
        synchronizer = getattr(source, "synchronizer", None)
        fanout = S.Fanout(encoded_sinks, session_id, source.rig.names, template=skeleton,
                          extra_dropped=(lambda: {f"sync_{k}": v for k, v in synchronizer.stats.dropped.items()}) if synchronizer else None)
        max_frames = int(config["engine"]["max_frames"]) or None
        pipeline = Pipeline(source, tracker, fitter, [fanout], policy=policy, queue_size=int(config["engine"]["queue_size"]),
                            max_frames=max_frames, stats_every=int(config["engine"]["stats_every"]), on_frame=on_frame)
        loop = asyncio.get_running_loop()
        signals_installed = []
        if handle_signals:
            def stop(sig):
                outcome.stopped_by_signal = True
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


def run_session(config: dict, **kwargs) -> SessionOutcome:
    """Synchronous wrapper of `run_session_async` (one event loop for the session)."""
    return asyncio.run(run_session_async(config, **kwargs))


def print_status(stream=sys.stderr, every_s: float = 0.5) -> Callable[[FrameResult, SessionMetrics], None]:
    """An on_frame callback printing a one-line live status at most every `every_s` seconds."""
    last = [0.0]

    def on_frame(result: FrameResult, metrics: SessionMetrics) -> None:
        now = time.monotonic()
        if now - last[0] >= every_s:
            last[0] = now
            stream.write(f"\r{metrics.status_line()}  people {len(result.people)}   ")
            stream.flush()

    return on_frame
