"""Pipeline configuration: one typed model (`PipelineConfig`) for TOML files, the CLI and the API.

A pipeline TOML, a `--set dotted.key=value` and a dict given to `run_session` all go through the
same dataclasses below. An unknown key anywhere is an error naming where it came from (the file,
the --set, the flag) and the closest valid key; a value of the wrong type names the expected type.

    [session]  id
    [source]   kind = "studio" | "openpose" | "video" | "4da" | "mcap" | "zenoh", plus per-kind keys:
               cameras = ["A", "B"]: only these cameras of the rig (any kind; [] = all; the rig
                 keeps its calibration order; an unknown name is an error listing the cameras)
               openpose: path, calibration, layout, fps, videos = {camera = "file.mp4"},
                 time_offsets (a `streamcap calibrate sync` file: each camera's frames shifted by it)
               video: path (folder or glob of videos), calibration, fps (0 = the videos'), time_offsets,
                 hands, face (true: whole body), redetect_every, tile_size, max_people, hand_model, threads,
                 hands_face_every, body_every (detector)
               4da: path, fps;  mcap: path, speed (0 = as fast as possible), step, start_s
               studio: scene, views, people, frames, seed, fps, detector (realistic | clean),
                 speed (0 = as fast as possible, 1 = the scene's frame rate, like a live take)
               zenoh: calibration, fps, tolerance_s, max_wait_s, idle_timeout_s, max_clock_offset_s
                 (a camera message stamped further than this from the engine's clock is dropped)
    [engine]   policy = "replay" | "live" (default: live for zenoh, replay otherwise), queue_size,
               live_stage_slots (live: frames waiting before the fit and publish stages),
               live_births_per_frame (live: new people fitted in a frame the fit stage has slack for,
                 the rest later; 0 = all, always),
               live_birth_stages_per_frame (live: a birth's annealing stages per frame; 0 = all in one),
               max_frames (0 = all), stats_every, stats_interval_s (statistics also on this timer),
               input caps (streamcap.engine.limits): max_people_per_view, max_detections_per_frame,
               max_input_bytes (one file or camera message), image_margin,
               independent_frames (snapshot data: frames unrelated in time; the tracker and the
               fitter keep no state across frames; CLI --independent-frames)
    [tracking] streamcap.tracking.TrackerConfig ([tracking.association]: AssociationConfig;
               [tracking.single_view]: SingleViewConfig, people one camera sees, snapshot mode)
    [fit]      enabled, body_model = "default" | path, threads (torch intra-op threads of the fit
               stage, default 1; 0 = torch's default, one per core), and streamcap.fitting.FitterConfig
               (solver = "streaming" | "paper", iterations, ...; [fit.priors]: PriorWeights)
    [sinks.mcap]  path ("" = off), scene, images (camera images + overlays when the source has
                  video; CLI --mcap-images), image_fps (0 = every frame), image_width, image_quality,
                  split ("" = one file; "1GB", "10min": rotate into <stem>-000.mcap, <stem>-001.mcap, ...;
                  CLI --mcap-split)
    [sinks.jsonl] path;  [sinks.npz] path (a folder)
    [sinks.foxglove] listen = "[HOST:]PORT" ("" = off; loopback when no host), meshes, mesh_fps, backlog
    [sinks.vmc]   target = "HOST:PORT" ("" = off; person k goes to PORT + k), max_people
    [sinks.zenoh] enabled, listen = [...], connect = [...], history_size, congestion,
                  config = "FILE.json5" (a Zenoh config: TLS, authentication, access control; the
                  session the zenoh source uses too; CLI --zenoh-config),
                  mode = "peer" | "client" ("": the config file's, else peer; client to reach a
                  `streamcap router`; CLI --zenoh-mode),
                  alive_grace_s (a person's liveliness token goes this long after its last frame)

Adding an option is one line: a typed field with its default in the table's dataclass below (a new
table: a new dataclass and one field holding it in its parent). Reading it: `config.sinks.mcap.path`.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import functools
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from streamcap.errors import ConfigError
from streamcap.toml_file import read_toml
from streamcap.fitting.fitter import FitterConfig
from streamcap.tracking.tracker import TrackerConfig


@dataclass
class SessionConfig:
    id: str = ""  # "" = <source kind>-<local time>


@dataclass
class SourceConfig:
    kind: Literal["studio", "openpose", "video", "4da", "mcap", "zenoh"] = "studio"
    cameras: list[str] = field(default_factory=list)  # [] = all; "A,B" is read as ["A", "B"]
    path: str = ""
    calibration: str = ""
    layout: Literal["auto", "body25", "body25b"] = "auto"  # auto: the one the keypoints fit (OpenPose files do not say)
    fps: float = 0.0  # 0 = the data's own rate where it says, else the kind's default
    videos: dict[str, str] = field(default_factory=dict)
    time_offsets: str = ""  # openpose, video: a `streamcap calibrate sync` file (each camera's frames shifted by it)
    speed: float = 0.0
    step: bool = False
    start_s: float = 0.0
    scene: str = "hug"
    views: int = 8
    people: int = 2
    frames: int = 120
    seed: int = 0
    detector: Literal["realistic", "clean"] = "realistic"
    tolerance_s: float | None = None
    max_wait_s: float | None = None
    idle_timeout_s: float = 0.0  # 0 = never
    max_clock_offset_s: float = 10.0  # zenoh: camera messages stamped further from the engine's clock are dropped
    # video: the built-in detector (streamcap.detect.DetectorConfig's fields of the same names)
    hands: bool = True
    face: bool = True
    hand_model: Literal["full", "lite"] = "full"
    redetect_every: int = 1
    tile_size: int = 0
    max_people: int = 6
    threads: int = 1
    hands_face_every: int = 1  # run the hand and face models every N frames (carried forward in between)
    body_every: int = 1  # run the body model on each person every N frames (carried by optical flow in between)


@dataclass
class EngineConfig:
    policy: Literal["", "live", "replay"] = ""  # "" = live for a zenoh source, replay otherwise
    queue_size: int = 4
    # live: frames that may wait in front of the fit and publish stages. 2 absorbs one slow frame
    # (a birth or a restart, 2-3 frame times) without dropping the next, which would widen the
    # track's gap and cost a restart itself; 1 always takes the newest frame (lowest latency)
    live_stage_slots: int = 2
    # live: new people fitted in one frame, and only when the fit stage has slack (idle when the
    # frame reached it, no frame waiting): a birth is ~40 ms of CPU, a frame 33 ms at 30 fps. The
    # others go out triangulated (status "triangulated") and are fitted in a later frame. 0 = all, always
    live_births_per_frame: int = 1
    # live: annealing stages of a birth run per frame (a stage is ~8-12 ms; all three and the 3D
    # alignment in one frame are 45-75 ms, more than a 30 fps frame); the person goes out
    # triangulated until its last stage. 0 (or >= the stage count) = all in the birth's first frame
    live_birth_stages_per_frame: int = 1
    max_frames: int = 0  # 0 = all
    stats_every: int = 30
    independent_frames: bool = False
    stats_interval_s: float = 1.0  # statistics also go out on this timer, frames or not
    # input caps (streamcap.engine.limits): a view or message over them is counted and left out
    max_people_per_view: int = 64
    max_detections_per_frame: int = 256
    max_input_bytes: int = 4 * 1024 * 1024
    image_margin: float = 0.5  # confident keypoints further outside the image (in image sizes) reject the view


@dataclass
class FitConfig(FitterConfig):
    """[fit]: whether to fit, the body model, and the fitter's own options (FitterConfig's fields)."""

    enabled: bool = True
    body_model: str = "default"
    # torch intra-op threads of the fit worker (0 = torch's default, one per core). 1: the fit's ops
    # are too small to split, and idle OpenMP workers spin on the cores the other stages need
    # (docs/FITTING.md "BLAS threads")
    threads: int = 1


@dataclass
class McapSinkConfig:
    path: str = ""  # "" = off
    scene: bool = True
    images: bool = False  # camera images (JPEG) with overlays, when the source has video or camera nodes send them
    image_fps: float = 5.0  # 0 = every frame
    image_width: int = 640
    image_quality: int = 80
    split: str = ""  # "" = one file; "1GB", "10min": rotate (streamcap.io.recording.parse_split)


@dataclass
class JsonlSinkConfig:
    path: str = ""


@dataclass
class NpzSinkConfig:
    path: str = ""  # a folder


@dataclass
class ZenohSinkConfig:
    enabled: bool = False
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    history_size: int = 4096
    congestion: Literal["", "block", "drop"] = ""  # "" = drop under the live policy, block otherwise
    config: str = ""  # a Zenoh JSON5 config file (TLS, authentication, access control)
    mode: Literal["", "peer", "client"] = ""  # "" = the config file's, else peer
    alive_grace_s: float = 2.0  # a person's liveliness token goes this long after its last frame


@dataclass
class FoxgloveSinkConfig:
    listen: str = ""  # "[HOST:]PORT", "" = off; loopback when no host; port 0 = a free one
    meshes: bool = False
    mesh_fps: float = 10.0  # 0 = every frame
    backlog: int = 128  # messages buffered per client before its oldest are dropped (the SDK's message_backlog_size)


@dataclass
class VmcSinkConfig:
    target: str = ""  # "HOST:PORT", "" = off; person k goes to PORT + k
    max_people: int = 4


@dataclass
class SinksConfig:
    mcap: McapSinkConfig = field(default_factory=McapSinkConfig)
    jsonl: JsonlSinkConfig = field(default_factory=JsonlSinkConfig)
    npz: NpzSinkConfig = field(default_factory=NpzSinkConfig)
    zenoh: ZenohSinkConfig = field(default_factory=ZenohSinkConfig)
    foxglove: FoxgloveSinkConfig = field(default_factory=FoxgloveSinkConfig)
    vmc: VmcSinkConfig = field(default_factory=VmcSinkConfig)


@dataclass
class PipelineConfig:
    session: SessionConfig = field(default_factory=SessionConfig)
    source: SourceConfig = field(default_factory=SourceConfig)
    engine: EngineConfig = field(default_factory=EngineConfig)
    tracking: TrackerConfig = field(default_factory=TrackerConfig)
    fit: FitConfig = field(default_factory=FitConfig)
    sinks: SinksConfig = field(default_factory=SinksConfig)

    def to_dict(self) -> dict:
        """The configuration as nested dicts (TOML-shaped, what `from_dict` reads back; what
        SessionInfo.config_json records)."""
        out = dataclasses.asdict(self)
        for key in SET_ELSEWHERE:
            table, name = key.split(".")
            del out[table][name]
        return out


# keys of the tracker's and fitter's own configs that the pipeline sets from one place
SET_ELSEWHERE = {"tracking.independent_frames": "engine.independent_frames", "fit.independent_frames": "engine.independent_frames",
                "fit.birth_stages_per_frame": "engine.live_birth_stages_per_frame"}


def from_dict(data: dict, where: str = "configuration", base: PipelineConfig | None = None) -> PipelineConfig:
    """A nested dict (TOML-shaped, every key optional) over `base` (default: the defaults) ->
    PipelineConfig. ConfigError names `where`, the key and what was expected."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table of pipeline options, got {data!r}")
    return _build(PipelineConfig, data, where, "", copy.deepcopy(base) if base is not None else PipelineConfig())


def parse_value(text: str) -> Any:
    """A --set value as TOML (numbers, booleans, strings in quotes, arrays), else the plain string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_set(config: PipelineConfig, assignment: str) -> PipelineConfig:
    """Apply one `--set dotted.key=value` override (returns a new configuration)."""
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
    return from_dict(override, f"--set {assignment}", base=config)


def load_pipeline(path: str | Path, overrides: list[str] = ()) -> PipelineConfig:
    """Read a pipeline TOML over the defaults, apply --set overrides, validate.

    Relative paths inside the file are taken relative to the current directory (run from the
    repository root, as the pipelines/ files expect).
    """
    path = Path(path)
    data = read_toml(path, "pipeline file", ConfigError)
    config = from_dict(data, str(path))
    for a in overrides:
        config = apply_set(config, a)
    return validate(config, str(path))


def validate(config: PipelineConfig | dict, where: str = "configuration") -> PipelineConfig:
    """Check what the types alone cannot (paths a kind needs, value ranges) and fill the policy
    default. A dict is read with `from_dict` first. Returns a new PipelineConfig."""
    config = copy.deepcopy(config) if isinstance(config, PipelineConfig) else from_dict(config, where)
    src, eng = config.source, config.engine
    if src.kind in ("openpose", "video", "4da", "mcap") and not src.path:
        raise ConfigError(f"{where}: source.path: source kind {src.kind!r} needs a path")
    if src.kind in ("openpose", "video", "zenoh") and not src.calibration:
        raise ConfigError(f"{where}: source.calibration: source kind {src.kind!r} needs a calibration file or folder")
    src.cameras = [c.strip() for c in src.cameras]
    if not all(src.cameras):
        raise ConfigError(f"{where}: source.cameras: expected a list of camera names, e.g. [\"cam_01\", \"cam_02\"], got {src.cameras!r}")
    dup = sorted({n for n in src.cameras if src.cameras.count(n) > 1})
    if dup:
        raise ConfigError(f"{where}: source.cameras: camera(s) {dup} named more than once in {src.cameras}")
    if src.fps < 0:
        raise ConfigError(f"{where}: source.fps: expected a frame rate > 0 (or 0 = the data's own), got {src.fps!r}")
    if not eng.policy:
        eng.policy = "live" if src.kind == "zenoh" else "replay"
    _at_least(where, "source", src, (("redetect_every", 1), ("max_people", 1), ("tile_size", 0), ("threads", 1), ("hands_face_every", 1), ("body_every", 1),
                                     ("max_clock_offset_s", 1e-9)))
    _at_least(where, "engine", eng, (("queue_size", 1), ("live_stage_slots", 1), ("live_births_per_frame", 0), ("live_birth_stages_per_frame", 0), ("stats_every", 1), ("max_frames", 0), ("max_people_per_view", 1),
                                     ("max_detections_per_frame", 1), ("max_input_bytes", 1), ("stats_interval_s", 1e-9),
                                     ("image_margin", 1e-9)))
    sinks = config.sinks
    _at_least(where, "fit", config.fit, (("threads", 0),))
    _at_least(where, "sinks.mcap", sinks.mcap, (("image_fps", 0), ("image_width", 16)))
    if not 1 <= sinks.mcap.image_quality <= 100:
        raise ConfigError(f"{where}: sinks.mcap.image_quality: expected a number >= 1 and <= 100, got {sinks.mcap.image_quality!r}")
    _at_least(where, "sinks.zenoh", sinks.zenoh, (("alive_grace_s", 1e-9),))
    _at_least(where, "sinks.foxglove", sinks.foxglove, (("mesh_fps", 0), ("backlog", 1)))
    _at_least(where, "sinks.vmc", sinks.vmc, (("max_people", 1),))
    if sinks.foxglove.listen:
        parse_host_port(sinks.foxglove.listen, f"{where}: sinks.foxglove.listen", "8765 or 0.0.0.0:8765", allow_any_port=True)
    if sinks.vmc.target:
        parse_host_port(sinks.vmc.target, f"{where}: sinks.vmc.target", "127.0.0.1:39539")
    return config


def _at_least(where: str, table: str, values: Any, bounds: tuple[tuple[str, float], ...]) -> None:
    """Each named number of a table is >= its bound (a bound of 1e-9 reads as "> 0")."""
    for key, low in bounds:
        v = getattr(values, key)
        if v < low:
            expected = "> 0" if low == 1e-9 else f">= {low:g}"
            raise ConfigError(f"{where}: {table}.{key}: expected a number {expected}, got {v!r}")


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


# --- the typed reader -------------------------------------------------------------------------

@functools.cache
def _fields(cls: type) -> dict[str, Any]:
    """A dataclass's init fields -> their resolved types."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if f.init}


def _build(cls: type, data: dict, where: str, prefix: str, base: Any) -> Any:
    known = _fields(cls)
    values = {name: getattr(base, name) for name in known}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if name in SET_ELSEWHERE:
            raise ConfigError(f"{where}: {name}: set {SET_ELSEWHERE[name]} instead (the pipeline sets it from there)")
        if key not in known:
            valid = [k for k in known if f"{prefix}{k}" not in SET_ELSEWHERE]
            close = difflib.get_close_matches(key, valid, n=1, cutoff=0.6)
            hint = f"did you mean {prefix + close[0]!r}?" if close else f"valid keys: {', '.join(valid)}"
            table = f"[{prefix[:-1]}]" if prefix else "the top level"
            raise ConfigError(f"{where}: unknown key {name!r} in {table}; {hint}")
        values[key] = _convert(value, known[key], where, name, values[key])
    try:
        return cls(**values)
    except (TypeError, ValueError) as e:  # a dataclass's own __post_init__ check
        raise ConfigError(f"{where}: {prefix[:-1] or 'configuration'}: {e}") from None


def _convert(value: Any, typ: Any, where: str, name: str, current: Any) -> Any:
    origin, args = typing.get_origin(typ), typing.get_args(typ)

    def fail(expected: str) -> typing.NoReturn:
        raise ConfigError(f"{where}: {name}: expected {expected}, got {value!r} ({type(value).__name__})")

    if dataclasses.is_dataclass(typ):
        if not isinstance(value, dict):
            fail(f"a table of {typ.__name__} options")
        return _build(typ, value, where, f"{name}.", current)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _convert(value, inner, where, name, current)
    if origin is Literal:
        if value not in args:
            close = difflib.get_close_matches(str(value), [str(a) for a in args], n=1)
            fail(f"one of {', '.join(repr(a) for a in args)}" + (f" (did you mean {close[0]!r}?)" if close else ""))
        return value
    if typ is bool:
        if not isinstance(value, bool):
            fail("true or false")
        return value
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            fail("an integer")
        return value
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            fail("a number")
        return float(value)
    if typ is str:
        if not isinstance(value, str):
            fail("a string (in quotes in TOML)")
        return value
    if origin is list:
        if isinstance(value, str) and args == (str,):  # "A,B" on the command line
            value = [v.strip() for v in value.split(",")] if value.strip() else []
        if not isinstance(value, list):
            fail(f"a list of {args[0].__name__}")
        return [_convert(v, args[0], where, f"{name}[{i}]", None) for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, dict):
            fail(f"a table of {args[1].__name__} values")
        # a table's keys add to (or replace) the ones set before: --set source.videos.cam_01=...
        return {**(current or {}), **{str(k): _convert(v, args[1], where, f"{name}.{k}", None) for k, v in value.items()}}
    if typ is tuple or origin is tuple:
        if not isinstance(value, (list, tuple)):
            fail("an array")
        return _as_tuple(value)
    raise TypeError(f"configuration field {name}: type {typ!r} has no reader")


def _as_tuple(value: Any) -> Any:
    return tuple(_as_tuple(v) for v in value) if isinstance(value, (list, tuple)) else value
