"""OpenPose JSON folders: one subfolder per camera, one JSON file per frame (OpenPose 1.x keys).

Frames are aligned across cameras by the frame number in the file name (the last run of digits in
the stem: `cam01.0042.json`, `000042_keypoints.json`, `video_000000000042_keypoints.json`).
Frame number n has timestamp n / fps (default 60 Hz, the rate of the Pose2Sim demo; OpenPose files
carry no time). A file that is missing, malformed, has a wrong number of values, NaN/inf or a
negative confidence rejects that view of that frame only: the view is read as no detections, the
reason (file, field, expectation) goes to `MultiViewFrame.rejected` and the log, and it is counted
in `OpenPoseSequence.stats`. So does a file over the input caps (streamcap.engine.limits: bytes
per file, checked before reading; people per file; JSON nested too deep to parse): such a view is
counted "<camera>: over_cap". Face points: 70 (OpenPose; the 2 pupils are dropped) or 68.
"""

from __future__ import annotations

import json
import logging
import math
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from streamcap.engine.limits import OVER_CAP, InputLimits
from streamcap.frames import Detection2D, MultiViewFrame
from streamcap.keypoints import wholebody135 as wb
from streamcap.keypoints.maps import from_wholebody135, get_layout, layout_misfit, to_wholebody135

log = logging.getLogger(__name__)

FACE_POINTS_ACCEPTED = (70, 68)
# the 25-point OpenPose layouts: the files do not say which, the keypoints' geometry does
BODY25_LAYOUTS = ("body25", "body25b")
LAYOUT_MARGIN = 1.3  # one layout is recognised when it fits this many times better than the other
HAND_POINTS = 21
_HAND_KEYS = (("hand_left_keypoints_2d", wb.LEFT_HAND), ("hand_right_keypoints_2d", wb.RIGHT_HAND))


class OpenPoseFormatError(ValueError):
    """An OpenPose JSON file breaks the format; the message names the file, field and expectation."""


@dataclass
class OpenPoseStats:
    """Counts for one pass over an OpenPoseSequence (missing files are known from the scan)."""

    frames: int = 0
    views_read: int = 0
    detections: int = 0
    missing: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    messages: list[str] = field(default_factory=list)

    @property
    def num_missing(self) -> int:
        return sum(self.missing.values())

    @property
    def num_rejected(self) -> int:
        return sum(self.rejected.values())

    def summary(self) -> str:
        return (f"{self.frames} frames, {self.views_read} views read, {self.detections} detections, "
                f"{self.num_missing} missing files {self.missing}, {self.num_rejected} rejected {self.rejected}")


def frame_number(path: str | Path) -> int:
    """The frame number of an OpenPose JSON file: the last run of digits in its stem."""
    runs = re.findall(r"\d+", Path(path).stem)
    if not runs:
        raise OpenPoseFormatError(f"{path}: file name: expected a frame number (digits) in the name")
    return int(runs[-1])


def _normalise_name(name: str) -> str:
    """Camera/folder name key: lower case, no `json` suffix, no separators, numbers without leading zeros."""
    s = name.lower()
    s = re.sub(r"[-_. ]?json$", "", s)
    s = re.sub(r"[-_. ]", "", s)
    return re.sub(r"\d+", lambda m: str(int(m.group())), s)


def match_camera_folders(folders: Sequence[str], camera_names: Sequence[str]) -> dict[str, str]:
    """Map calibration camera names to folder names by normalised name (`_normalise_name`).

    Equal counts: when the names do not all match one-to-one, folders are paired in sorted order
    (with a warning). More folders than cameras (a camera subset, or a tree with extra cameras):
    every camera must match exactly one folder by name, else ValueError naming the unmatched
    cameras. Fewer folders than cameras raises ValueError listing both sides.
    """
    if len(folders) < len(camera_names):
        raise ValueError(
            f"OpenPose folders and calibration cameras differ in number: folders {sorted(folders)} "
            f"vs cameras {list(camera_names)}"
        )
    by_key: dict[str, list[str]] = {}
    for f in folders:
        by_key.setdefault(_normalise_name(f), []).append(f)
    matched = {c: by_key.get(_normalise_name(c), []) for c in camera_names}
    if all(len(v) == 1 for v in matched.values()) and len({v[0] for v in matched.values()}) == len(camera_names):
        return {c: v[0] for c, v in matched.items()}
    if len(folders) > len(camera_names):
        problems = [f"{c!r} matches no folder" if not v else f"{c!r} matches {sorted(v)}" for c, v in matched.items() if len(v) != 1]
        shared = sorted({v[0] for v in matched.values() if len(v) == 1 and sum(w == v for w in matched.values()) > 1})
        problems += [f"folder {f!r} matches several cameras" for f in shared]
        raise ValueError(
            f"OpenPose folders {sorted(folders)} outnumber the cameras {list(camera_names)}, so every camera must match "
            f"one folder by name: {'; '.join(problems)}"
        )
    pairs = dict(zip(camera_names, sorted(folders)))
    warnings.warn(f"OpenPose folders do not match camera names {list(camera_names)}; pairing by sorted order: {pairs}",
                  stacklevel=2)
    return pairs


def _values(person: dict, key: str, path: Path, person_index: int, allowed_points: Sequence[int]) -> np.ndarray | None:
    """(N, 3) keypoints of one field, None when absent or empty; OpenPoseFormatError when invalid."""
    where = f"{path}: people[{person_index}].{key}"
    raw = person.get(key)
    if raw is None or (isinstance(raw, list) and len(raw) == 0):
        return None
    if not isinstance(raw, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in raw):
        raise OpenPoseFormatError(f"{where}: expected a flat list of numbers")
    if len(raw) not in [3 * n for n in allowed_points]:
        raise OpenPoseFormatError(
            f"{where}: expected {' or '.join(str(3 * n) for n in allowed_points)} values "
            f"({'/'.join(map(str, allowed_points))} points x 3), got {len(raw)}"
        )
    if not all(math.isfinite(v) for v in raw):
        raise OpenPoseFormatError(f"{where}: expected finite values, found NaN/inf")
    kp = np.asarray(raw, dtype=np.float64).reshape(-1, 3)
    if np.any(kp[:, 2] < 0):
        raise OpenPoseFormatError(f"{where}: expected confidences >= 0, got {kp[:, 2].min()}")
    return kp


def parse_openpose_json(path: str | Path, layout: str = "body25", text: str | None = None,
                        limits: InputLimits | None = None) -> list[Detection2D]:
    """One OpenPose JSON file -> its people as Detection2D (wholebody135). Raises OpenPoseFormatError.

    People with no confident keypoint are skipped; source_index is the position in `people`.
    limits: max_input_bytes (the file's size, checked before it is read) and max_people_per_view.
    """
    path = Path(path)
    lay = get_layout(layout)
    limits = limits or InputLimits()
    if text is None:
        size = path.stat().st_size
        if size > limits.max_input_bytes:
            raise OpenPoseFormatError(f"{path}: {OVER_CAP}: file size {size} bytes > engine.max_input_bytes = "
                                      f"{limits.max_input_bytes} (not read)")
    elif len(text) > limits.max_input_bytes:
        raise OpenPoseFormatError(f"{path}: {OVER_CAP}: {len(text)} characters > engine.max_input_bytes = {limits.max_input_bytes}")
    try:
        data = json.loads(path.read_text(encoding="utf-8") if text is None else text)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise OpenPoseFormatError(f"{path}: malformed JSON ({e})") from None
    except RecursionError:
        raise OpenPoseFormatError(f"{path}: {OVER_CAP}: JSON nested too deep to parse") from None
    if not isinstance(data, dict) or not isinstance(data.get("people"), list):
        raise OpenPoseFormatError(f"{path}: people: expected an object with a 'people' list")
    if len(data["people"]) > limits.max_people_per_view:
        raise OpenPoseFormatError(f"{path}: people: {OVER_CAP}: {len(data['people'])} people > "
                                  f"engine.max_people_per_view = {limits.max_people_per_view}")
    detections = []
    for i, person in enumerate(data["people"]):
        if not isinstance(person, dict):
            raise OpenPoseFormatError(f"{path}: people[{i}]: expected an object")
        kp = np.zeros((wb.NUM_KEYPOINTS, 3))
        body = _values(person, "pose_keypoints_2d", path, i, (lay.num_keypoints,))
        if body is not None:
            kp = to_wholebody135(body, lay)
        face = _values(person, "face_keypoints_2d", path, i, FACE_POINTS_ACCEPTED)
        if face is not None:
            kp[wb.FACE] = face[:68]
        for key, part in _HAND_KEYS:
            hand = _values(person, key, path, i, (HAND_POINTS,))
            if hand is not None:
                kp[part] = hand
        if np.any(kp[:, 2] > 0):
            detections.append(Detection2D(kp, source_index=i))
    return detections


class OpenPoseSequence:
    """Iterable of MultiViewFrame over an OpenPose JSON folder tree (see read_openpose_folder).

    folders: {camera name: folder path}; files: {camera name: {frame number: path}};
    frame_shifts: {camera name: k}: frame n of the sequence reads that camera's file n + k (time
    offsets between unsynchronised cameras, streamcap.calibrate.sync); frame_numbers: sorted union
    over cameras (in sequence numbers); stats: OpenPoseStats of the latest pass.
    """

    def __init__(self, folders: dict[str, Path], layout: str, fps: float, limits: InputLimits | None = None,
                 frame_shifts: dict[str, int] | None = None):
        self.folders = folders
        self.limits = limits or InputLimits()
        self.frame_shifts = {cam: int((frame_shifts or {}).get(cam, 0)) for cam in folders}
        self.fps = float(fps)
        self.files: dict[str, dict[int, Path]] = {}
        for cam, folder in folders.items():
            numbered: dict[int, Path] = {}
            for p in sorted(folder.glob("*.json")):
                n = frame_number(p)
                if n in numbered:
                    raise OpenPoseFormatError(f"{p}: file name: frame number {n} also used by {numbered[n].name}")
                numbered[n] = p
            self.files[cam] = numbered
        self.frame_numbers = sorted(set().union(*({n - self.frame_shifts[cam] for n in f} for cam, f in self.files.items())))
        self.layout, self.layout_note = self._choose_layout(layout)
        self.stats = self._fresh_stats()

    def _choose_layout(self, layout: str) -> tuple[str, str]:
        """layout "auto": the 25-point layout the keypoints fit (body25 when they do not tell);
        a named 25-point layout the keypoints contradict is used, with a warning."""
        if layout != "auto" and get_layout(layout).num_keypoints != 25:
            return get_layout(layout).name, f"layout {layout}"
        found, scores = detect_layout([p for f in self.files.values() for p in f.values()], limits=self.limits)
        fits = ", ".join(f"{k} {v:.2f}" for k, v in scores.items())
        if layout == "auto":
            if found is None:
                return "body25", f"layout body25 (assumed: the keypoints do not tell body25 from body25b, misfit {fits})"
            return found, f"layout {found} (detected from the keypoints, misfit {fits})"
        if found is not None and found != layout:
            log.warning("OpenPose folders under %s: the keypoints fit layout %s, not %s (misfit %s): expect garbage; "
                        "pass --layout %s or --layout auto", next(iter(self.folders.values())).parent, found, layout, fits, found)
            return layout, f"layout {layout} (the keypoints look like {found}: misfit {fits})"
        return layout, f"layout {layout}"

    def _fresh_stats(self) -> OpenPoseStats:
        missing = {cam: sum(n + self.frame_shifts[cam] not in f for n in self.frame_numbers) for cam, f in self.files.items()}
        return OpenPoseStats(missing=missing, rejected={cam: 0 for cam in self.files})

    def __len__(self) -> int:
        return len(self.frame_numbers)

    def read_frame(self, number: int) -> MultiViewFrame:
        """The frame with this frame number (views without a file or with a rejected file are empty)."""
        views: dict[str, list[Detection2D]] = {}
        rejected: list[str] = []
        for cam, files in self.files.items():
            path = files.get(number + self.frame_shifts[cam])
            if path is None:
                views[cam] = []
                rejected.append(f"{cam}: no file for frame {number + self.frame_shifts[cam]} in {self.folders[cam]}")
                continue
            try:
                views[cam] = parse_openpose_json(path, self.layout, limits=self.limits)
                self.stats.views_read += 1
                self.stats.detections += len(views[cam])
            except (OpenPoseFormatError, OSError) as e:
                views[cam] = []
                rejected.append(f"{cam}: {e}")
                self.stats.rejected[cam] += 1
                self.stats.messages.append(str(e))
                log.warning("rejected view: %s", e)
        self.stats.frames += 1
        return MultiViewFrame(index=number, timestamp_ns=round(number * 1e9 / self.fps), views=views, rejected=rejected)

    def __iter__(self) -> Iterator[MultiViewFrame]:
        self.stats = self._fresh_stats()
        for n in self.frame_numbers:
            yield self.read_frame(n)
        if self.stats.num_missing or self.stats.num_rejected:
            log.warning("OpenPose folders under %s: %s", next(iter(self.folders.values())).parent, self.stats.summary())


def detect_layout(files: Sequence[Path], sample: int = 60, limits: InputLimits | None = None
                  ) -> tuple[str | None, dict[str, float]]:
    """Which 25-point layout (BODY25_LAYOUTS) the people of `sample` files spread over `files` fit
    (keypoints.maps.layout_misfit), or None when neither fits LAYOUT_MARGIN times better; and the
    misfit of each. Unreadable files and files over the input caps are skipped (reading them later
    rejects them, with reasons)."""
    limits = limits or InputLimits()
    picked = files[:: max(1, len(files) // sample)][:sample]
    bodies = []
    for path in picked:
        try:
            if Path(path).stat().st_size > limits.max_input_bytes:
                continue
            people = json.loads(Path(path).read_text()).get("people") or []
            if len(people) > limits.max_people_per_view:
                continue
            bodies += [np.asarray(p["pose_keypoints_2d"], dtype=np.float64).reshape(25, 3) for p in people
                       if isinstance(p, dict) and len(p.get("pose_keypoints_2d") or ()) == 75]
        except (OSError, ValueError, TypeError, AttributeError, KeyError, RecursionError):
            continue
    if not bodies:
        return None, {}
    scores = {name: layout_misfit(np.stack(bodies), name) for name in BODY25_LAYOUTS}
    best, other = sorted(scores, key=lambda k: scores[k])
    if not np.isfinite(scores[best]) or not scores[best] * LAYOUT_MARGIN < scores[other]:
        return None, scores
    return best, scores


def read_openpose_folder(
    root: str | Path, rig_or_camera_names, layout: str = "body25", fps: float = 60.0, limits: InputLimits | None = None,
    frame_shifts: dict[str, int] | None = None
) -> OpenPoseSequence:
    """OpenPose JSON folder tree -> OpenPoseSequence of MultiViewFrame keyed by calibration camera name.

    root: folder whose subfolders holding *.json files are the cameras; rig_or_camera_names: a Rig
    or camera names (rig order); layout: "body25", "body25b", ... (pose_keypoints_2d layout) or
    "auto" (the 25-point layout the keypoints fit, detect_layout; the sequence's layout_note says).
    limits: the input caps (streamcap.engine.limits; default InputLimits()).
    Folder-level problems (no frame number in a file name, two files with one number, fewer folders
    than cameras, or more folders than cameras without a name match for each camera) raise at once;
    problems inside a file reject only that view of that frame. Only the matched folders are read.
    frame_shifts: see OpenPoseSequence.
    """
    root = Path(root)
    names = list(getattr(rig_or_camera_names, "names", rig_or_camera_names))
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: OpenPose root folder not found")
    subfolders = sorted(p.name for p in root.iterdir() if p.is_dir() and any(p.glob("*.json")))
    pairs = match_camera_folders(subfolders, names)
    return OpenPoseSequence({cam: root / pairs[cam] for cam in names}, layout, fps, limits, frame_shifts)


def _flat(kp: np.ndarray) -> list[float]:
    return [float(v) for v in kp.reshape(-1)] if np.any(kp[:, 2] > 0) else []


def write_openpose_json(
    path: str | Path, detections: Sequence[Detection2D | np.ndarray], layout: str = "body25"
) -> None:
    """Write people (Detection2D or (135, 3) wholebody135 arrays) as an OpenPose 1.3 JSON file.

    Body in `layout`; face written as 70 points (pupils zero) and hands as 21, or [] where a part
    has no confident point (as OpenPose does when face/hand detection is off).
    """
    people = []
    for d in detections:
        kp = np.asarray(d.keypoints if isinstance(d, Detection2D) else d, dtype=np.float64)
        if kp.shape != (wb.NUM_KEYPOINTS, 3):
            raise ValueError(f"write_openpose_json({path}): expected ({wb.NUM_KEYPOINTS}, 3) keypoints, got {kp.shape}")
        face = np.vstack([kp[wb.FACE], np.zeros((2, 3))])
        people.append({
            "person_id": [-1],
            "pose_keypoints_2d": _flat(from_wholebody135(kp, layout)),
            "face_keypoints_2d": _flat(face),
            "hand_left_keypoints_2d": _flat(kp[wb.LEFT_HAND]),
            "hand_right_keypoints_2d": _flat(kp[wb.RIGHT_HAND]),
            "pose_keypoints_3d": [], "face_keypoints_3d": [],
            "hand_left_keypoints_3d": [], "hand_right_keypoints_3d": [],
        })
    Path(path).write_text(json.dumps({"version": 1.3, "people": people}))
