"""Pipeline configuration: TOML files in pipelines/, `--set key=value` overrides, defaults.

A configuration is a nested dict with these tables (every key optional; DEFAULTS shows all):

    [session]  id, name
    [source]   kind = "studio" | "openpose" | "video" | "4da" | "mcap" | "zenoh", plus per-kind keys:
               cameras = ["A", "B"]: only these cameras of the rig (any kind; [] = all; the rig
                 keeps its calibration order; an unknown name is an error listing the cameras)
               openpose: path, calibration, layout, fps, videos = {camera = "file.mp4"}
               video: path (folder or glob of videos), calibration, fps (0 = the videos'),
                 hands, face (true: whole body), redetect_every, tile_size, max_people, hand_model, threads (detector)
               4da: path, fps;  mcap: path, speed (0 = as fast as possible), step, start_s
               studio: scene, views, people, frames, seed, detector (realistic | clean),
                 speed (0 = as fast as possible, 1 = the scene's frame rate, like a live take)
               zenoh: calibration, fps, tolerance_s, max_wait_s, idle_timeout_s, max_clock_offset_s
                 (a camera message stamped further than this from the engine's clock is dropped)
    [engine]   policy = "replay" | "live" (default: live for zenoh, replay otherwise), queue_size,
               max_frames (0 = all), stats_every, stats_interval_s (statistics also on this timer),
               input caps (streamcap.engine.limits): max_people_per_view, max_detections_per_frame,
               max_input_bytes (one file or camera message), image_margin,
               independent_frames (snapshot data: frames unrelated in time; the tracker and the
               fitter keep no state across frames; CLI --independent-frames)
    [tracking] options of streamcap.tracking.TrackerConfig (independent_frames is engine.independent_frames)
    [fit]      enabled, solver = "streaming" | "paper", body_model = "default" | path
    [sinks.mcap]  path ("" = off), scene, images (camera images + overlays when the source has
                  video; CLI --mcap-images), image_fps (0 = every frame), image_width, image_quality,
                  split ("" = one file; "1GB", "10min": rotate into <stem>-000.mcap, <stem>-001.mcap, ...;
                  CLI --mcap-split)
    [sinks.jsonl] path;  [sinks.npz] path (a folder)
    [sinks.foxglove] listen = "[HOST:]PORT" ("" = off; loopback when no host), meshes, mesh_fps
    [sinks.vmc]   target = "HOST:PORT" ("" = off; person k goes to PORT + k), max_people
    [sinks.zenoh] enabled, listen = [...], connect = [...], history_size, congestion,
                  config = "FILE.json5" (a Zenoh config: TLS, authentication, access control; the
                  session the zenoh source uses too; CLI --zenoh-config),
                  mode = "peer" | "client" ("": the config file's, else peer; client to reach a
                  `streamcap router`; CLI --zenoh-mode),
                  alive_grace_s (a person's liveliness token goes this long after its last frame)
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
               "layout": "body25", "fps": 0.0, "speed": 0.0, "step": False, "start_s": 0.0, "cameras": [],
               "max_clock_offset_s": 10.0},
    "engine": {"policy": "", "queue_size": 4, "max_frames": 0, "stats_every": 30, "independent_frames": False,
               "stats_interval_s": 1.0, "max_people_per_view": 64, "max_detections_per_frame": 256,
               "max_input_bytes": 4 * 1024 * 1024, "image_margin": 0.5},
    "tracking": {},
    "fit": {"enabled": True, "solver": "streaming", "body_model": "default"},
    "sinks": {
        "mcap": {"path": "", "scene": True, "images": False, "image_fps": 5.0, "image_width": 640, "image_quality": 80, "split": ""},
        "jsonl": {"path": ""},
        "npz": {"path": ""},
        "foxglove": {"listen": "", "meshes": False, "mesh_fps": 10.0},
        "vmc": {"target": "", "max_people": 4},
        "zenoh": {"enabled": False, "listen": [], "connect": [], "config": "", "mode": "", "history_size": 4096, "congestion": "",
                  "alive_grace_s": 2.0},
    },
}
SOURCE_KINDS = ("studio", "openpose", "video", "4da", "mcap", "zenoh")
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
    if src["kind"] in ("openpose", "video", "4da", "mcap") and not src.get("path"):
        raise ConfigError(f"{where}: source.path: source kind {src['kind']!r} needs a path")
    if src["kind"] in ("openpose", "video", "zenoh") and not src.get("calibration"):
        raise ConfigError(f"{where}: source.calibration: source kind {src['kind']!r} needs a calibration file or folder")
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
    for key in ("stats_interval_s", "max_people_per_view", "max_detections_per_frame", "max_input_bytes", "image_margin"):
        eng.setdefault(key, DEFAULTS["engine"][key])  # configurations written before these keys existed
    src.setdefault("max_clock_offset_s", DEFAULTS["source"]["max_clock_offset_s"])
    for key in ("queue_size", "stats_every", "max_people_per_view", "max_detections_per_frame", "max_input_bytes"):
        if not isinstance(eng.get(key), int) or eng[key] < 1:
            raise ConfigError(f"{where}: engine.{key}: expected an integer >= 1, got {eng.get(key)!r}")
    for key in ("stats_interval_s", "image_margin"):
        if isinstance(eng.get(key), bool) or not isinstance(eng.get(key), (int, float)) or not eng[key] > 0:
            raise ConfigError(f"{where}: engine.{key}: expected a number > 0, got {eng.get(key)!r}")
    if not isinstance(eng.get("max_frames"), int) or eng["max_frames"] < 0:
        raise ConfigError(f"{where}: engine.max_frames: expected an integer >= 0 (0 = all), got {eng.get('max_frames')!r}")
    fit = config["fit"]
    if fit.get("solver") not in SOLVERS:
        raise ConfigError(f"{where}: fit.solver: expected one of {SOLVERS}, got {fit.get('solver')!r}")
    m = config["sinks"]["mcap"]
    for key, low, high in (("image_fps", 0, None), ("image_width", 16, None), ("image_quality", 1, 100)):
        v = m.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v < low or (high is not None and v > high):
            raise ConfigError(f"{where}: sinks.mcap.{key}: expected a number >= {low}{f' and <= {high}' if high else ''}, got {v!r}")
    z = config["sinks"]["zenoh"]
    for key in ("listen", "connect"):
        if isinstance(z.get(key), str):
            z[key] = [z[key]] if z[key] else []
    if not isinstance(z.get("config", ""), str):
        raise ConfigError(f"{where}: sinks.zenoh.config: expected the path of a Zenoh JSON5 config file, got {z.get('config')!r}")
    if z.get("mode", "") not in ("", "peer", "client"):
        raise ConfigError(f"{where}: sinks.zenoh.mode: expected 'peer' or 'client', got {z.get('mode')!r}")
    z.setdefault("alive_grace_s", DEFAULTS["sinks"]["zenoh"]["alive_grace_s"])
    if isinstance(z["alive_grace_s"], bool) or not isinstance(z["alive_grace_s"], (int, float)) or not z["alive_grace_s"] > 0:
        raise ConfigError(f"{where}: sinks.zenoh.alive_grace_s: expected a number of seconds > 0, got {z['alive_grace_s']!r}")
    if z.get("congestion") not in ("", "block", "drop"):
        raise ConfigError(f"{where}: sinks.zenoh.congestion: expected 'block' or 'drop', got {z.get('congestion')!r}")
    _check_live_outputs(config["sinks"], where)
    return config


def parse_host_port(text: Any, where: str, example: str, allow_any_port: bool = False) -> tuple[str, int]:
    """"[HOST:]PORT" -> (host, port), host 127.0.0.1 when not given; port 0 ("any free port")
    only with allow_any_port. ConfigError naming `where` otherwise."""
    host, sep, port = str(text).rpartition(":")
    host = host.strip("[]") if sep else "127.0.0.1"
    try:
        p = int(port)
    except ValueError:
        p = -1
    if not host or not (0 if allow_any_port else 1) <= p <= 65535:
        raise ConfigError(f"{where} {text!r}: expected [HOST:]PORT with PORT {0 if allow_any_port else 1}..65535, e.g. {example}")
    return host, p


def _check_live_outputs(sinks: dict, where: str) -> None:
    """[sinks.foxglove] and [sinks.vmc]: addresses that parse, sane numbers."""
    fox, vmc = sinks["foxglove"], sinks["vmc"]
    if str(fox.get("listen", "")):
        parse_host_port(fox["listen"], f"{where}: sinks.foxglove.listen", "8765 or 0.0.0.0:8765", allow_any_port=True)
    if str(vmc.get("target", "")):
        parse_host_port(vmc["target"], f"{where}: sinks.vmc.target", "127.0.0.1:39539")
    if not isinstance(fox.get("meshes"), bool):
        raise ConfigError(f"{where}: sinks.foxglove.meshes: expected true or false, got {fox.get('meshes')!r}")
    if not isinstance(fox.get("mesh_fps"), (int, float)) or fox["mesh_fps"] < 0:
        raise ConfigError(f"{where}: sinks.foxglove.mesh_fps: expected a number >= 0 (0 = every frame), got {fox.get('mesh_fps')!r}")
    if not isinstance(vmc.get("max_people"), int) or vmc["max_people"] < 1:
        raise ConfigError(f"{where}: sinks.vmc.max_people: expected an integer >= 1, got {vmc.get('max_people')!r}")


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
