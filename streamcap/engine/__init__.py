"""The streaming engine: asyncio pipeline, stage interfaces, live synchroniser, configuration.
A session (source, stages and sinks from a configuration) is run by streamcap.session:

    from streamcap.engine import load_pipeline
    from streamcap.session import run_session
    outcome = run_session(load_pipeline("pipelines/demo.toml", ["source.frames=60"]))

The names below load their module on first use: a camera node, a router or a client imports the
light submodules (sync, limits, metrics, pipeline) through streamcap.io.zenoh_transport, and must
not pay for torch and the fitter that the configuration module pulls in (measured on a busy
2-core machine: 10-12 s of start-up instead of 2 s).
"""

import importlib

_EXPORTS = {
    "streamcap.engine.config": ("ConfigError", "PipelineConfig", "apply_set", "from_dict", "load_pipeline", "validate"),
    "streamcap.engine.metrics": ("SessionMetrics",),
    "streamcap.engine.pipeline": ("Pipeline",),
    "streamcap.engine.stages": ("Fitter", "TriangulatedPassThrough", "create_fitter"),
    "streamcap.engine.sync": ("CameraMessage", "FrameSynchronizer"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted(_MODULE_OF)


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'streamcap.engine' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
