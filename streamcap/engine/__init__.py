"""The streaming engine: asyncio pipeline, stage interfaces, live synchroniser, configuration.
A session (source, stages and sinks from a configuration) is run by streamcap.session:

    from streamcap.engine import load_pipeline
    from streamcap.session import run_session
    outcome = run_session(load_pipeline("pipelines/demo.toml", ["source.frames=60"]))
"""

from streamcap.engine.config import ConfigError, PipelineConfig, apply_set, from_dict, load_pipeline, validate
from streamcap.engine.metrics import SessionMetrics
from streamcap.engine.pipeline import Pipeline
from streamcap.engine.stages import Fitter, TriangulatedPassThrough, create_fitter
from streamcap.engine.sync import CameraMessage, FrameSynchronizer

__all__ = [
    "CameraMessage", "ConfigError", "Fitter", "FrameSynchronizer",
    "Pipeline", "PipelineConfig", "SessionMetrics", "TriangulatedPassThrough",
    "apply_set", "create_fitter", "from_dict", "load_pipeline", "validate",
]
