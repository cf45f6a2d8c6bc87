"""The streaming engine: asyncio pipeline, stage interfaces, live synchroniser, sessions.

    from streamcap.engine import load_pipeline, run_session
    outcome = run_session(load_pipeline("pipelines/demo.toml", ["source.frames=60"]))
"""

from streamcap.engine.config import DEFAULTS, ConfigError, apply_set, load_pipeline, merge, validate
from streamcap.engine.metrics import FrameTiming, SessionMetrics
from streamcap.engine.pipeline import Pipeline, SourceItem
from streamcap.engine.session import SessionOutcome, run_session, run_session_async
from streamcap.engine.stages import FitStatus, Fitter, FrameResult, PersonFit, TriangulatedPassThrough, create_fitter
from streamcap.engine.sync import CameraMessage, FrameSynchronizer

__all__ = [
    "DEFAULTS", "CameraMessage", "ConfigError", "FitStatus", "Fitter", "FrameResult", "FrameSynchronizer", "FrameTiming",
    "PersonFit", "Pipeline", "SessionMetrics", "SessionOutcome", "SourceItem", "TriangulatedPassThrough", "apply_set",
    "create_fitter", "load_pipeline", "merge", "run_session", "run_session_async", "validate",
]
