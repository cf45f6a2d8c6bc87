"""Pipeline configuration: TOML files in pipelines/, `--set key=value` overrides, defaults.

A configuration is a nested dict with these tables (every key optional; DEFAULTS shows all):

    [session]  id, name
    [source]   kind = "studio" | "openpose" | "4da" | "mcap" | "zenoh", plus per-kind keys:
               cameras = ["A", "B"]: only these cameras of the rig (any kind; [] = all; the rig
                 keeps its calibration order; an unknown name is an error listing the cameras)
               openpose: path, calibration, layout, fps, videos = {camera = "file.mp4"},
                 time_offsets (a `streamcap calibrate sync` file: each camera's frames shifted by it)
               4da: path, fps;  mcap: path, speed (0 = as fast as possible), step, start_s
               studio: scene, views, people, frames, seed, detector (realistic | clean)
               zenoh: calibration, fps, tolerance_s, max_wait_s, idle_timeout_s
    [engine]   policy = "replay" | "live" (default: live for zenoh, replay otherwise), queue_size,
               max_frames (0 = all), stats_every,
               independent_frames (snapshot data: frames unrelated in time; the tracker and the
               fitter keep no state across frames; CLI --independent-frames)
    [tracking] options of streamcap.tracking.TrackerConfig (independent_frames is engine.independent_frames)
    [fit]      enabled, solver = "streaming" | "paper", body_model = "default" | path
    [sinks.mcap]  path ("" = off), scene
    [sinks.jsonl] path;  [sinks.npz] path (a folder)
    [sinks.zenoh] enabled, listen = [...], connect = [...], history_size, congestion
"""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A configuration that cannot run: the message names the file or option and what was expected."""


DEFAULTS: dict[str, Any] = {
    "session": {"id": ""},
    "source": {"kind": "studio", "scene": "hug", "views": 8, "people": 2, "frames": 120, "seed": 0, "detector": "realistic",
               "layout": "body25", "fps": 0.0, "speed": 0.0, "step": False, "start_s": 0.0, "cameras": []},
    "engine": {"policy": "", "queue_size": 4, "max_frames": 0, "stats_every": 30, "independent_frames": False},
    "tracking": {},
    "fit": {"enabled": True, "solver": "streaming", "body_model": "default"},
    "sinks": {
        "mcap": {"path": "", "scene": True},
        "jsonl": {"path": ""},
        "npz": {"path": ""},
        "zenoh": {"enabled": False, "listen": [], "connect": [], "history_size": 4096, "congestion": ""},
    },
}
SOURCE_KINDS = ("studio", "openpose", "4da", "mcap", "zenoh")
SOLVERS = ("streaming", "paper")


def merge(base: dict, override: dict) -> dict:
    """Recursive dict merge (override wins), copying."""
    out = copy.deepcopy(base)
    for k, v in override.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def parse_value(text: str) -> Any:
    """A --set value as TOML (numbers, booleans, strings in quotes, arrays), else the plain string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_set(config: dict, assignment: str) -> dict:
    """Apply one `--set dotted.key=value` override (returns a new dict)."""
    if "=" not in assignment:
        raise ConfigError(f"--set {assignment!r}: expected key=value, e.g. source.frames=60")
    key, value = assignment.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise ConfigError(f"--set {assignment!r}: empty key")
    override: dict = {}
    node = override
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = parse_value(value.strip())
    return merge(config, override)


def load_pipeline(path: str | Path, overrides: list[str] = ()) -> dict:
    """Read a pipeline TOML, merge it over DEFAULTS, apply --set overrides, validate.

    Relative paths inside the file are taken relative to the current directory (run from the
    repository root, as the pipelines/ files expect).
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"pipeline file not found: {path}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    config = merge(DEFAULTS, data)
    for a in overrides:
        config = apply_set(config, a)
    return validate(config, str(path))


def validate(config: dict, where: str = "configuration") -> dict:
    """Check kinds and value ranges; fill the policy default. Returns the config."""
    known = set(DEFAULTS)
    unknown = set(config) - known
    if unknown:
        raise ConfigError(f"{where}: unknown table(s) {sorted(unknown)}; expected some of {sorted(known)}")
    src = config["source"]
    if src.get("kind") not in SOURCE_KINDS:
        raise ConfigError(f"{where}: source.kind: expected one of {SOURCE_KINDS}, got {src.get('kind')!r}")
    if src["kind"] in ("openpose", "4da", "mcap") and not src.get("path"):
        raise ConfigError(f"{where}: source.path: a {src['kind']} source needs a path")
    if src["kind"] in ("openpose", "zenoh") and not src.get("calibration"):
        raise ConfigError(f"{where}: source.calibration: a {src['kind']} source needs a calibration file or folder")
    src["cameras"] = _camera_list(src.get("cameras"), where)
    eng = config["engine"]
    if not isinstance(eng.get("independent_frames", False), bool):
        raise ConfigError(f"{where}: engine.independent_frames: expected true or false, got {eng.get('independent_frames')!r}")
    eng.setdefault("independent_frames", False)
    tracking = config["tracking"] = config.get("tracking") or {}
    if not isinstance(tracking, dict):
        raise ConfigError(f"{where}: tracking: expected a table of streamcap.tracking.TrackerConfig options, got {tracking!r}")
    if "independent_frames" in tracking:
        raise ConfigError(f"{where}: tracking.independent_frames: set engine.independent_frames instead "
                          "(it switches the tracker and the fitter together)")
    if not eng.get("policy"):
        eng["policy"] = "live" if src["kind"] == "zenoh" else "replay"
    if eng["policy"] not in ("live", "replay"):
        raise ConfigError(f"{where}: engine.policy: expected 'live' or 'replay', got {eng['policy']!r}")
    for key in ("queue_size", "stats_every"):
        if not isinstance(eng.get(key), int) or eng[key] < 1:
            raise ConfigError(f"{where}: engine.{key}: expected an integer >= 1, got {eng.get(key)!r}")
    if not isinstance(eng.get("max_frames"), int) or eng["max_frames"] < 0:
        raise ConfigError(f"{where}: engine.max_frames: expected an integer >= 0 (0 = all), got {eng.get('max_frames')!r}")
    fit = config["fit"]
    if fit.get("solver") not in SOLVERS:
        raise ConfigError(f"{where}: fit.solver: expected one of {SOLVERS}, got {fit.get('solver')!r}")
    z = config["sinks"]["zenoh"]
    for key in ("listen", "connect"):
        if isinstance(z.get(key), str):
            z[key] = [z[key]] if z[key] else []
    if z.get("congestion") not in ("", "block", "drop"):
        raise ConfigError(f"{where}: sinks.zenoh.congestion: expected 'block' or 'drop', got {z.get('congestion')!r}")
    return config


def _camera_list(value: Any, where: str) -> list[str]:
    """source.cameras: a list of distinct non-empty names, or a comma-separated string ("A,B")."""
    if value is None or value == "":
        return []
    if isinstance(value, str):
        value = [v.strip() for v in value.split(",")]
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) and v.strip() for v in value):
        raise ConfigError(f"{where}: source.cameras: expected a list of camera names, e.g. [\"cam_01\", \"cam_02\"], got {value!r}")
    names = [v.strip() for v in value]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"{where}: source.cameras: camera(s) {dup} named more than once in {names}")
    return names
