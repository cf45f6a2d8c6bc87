"""JSON Lines of 3D keypoints, one line per frame (the evaluation/export format of issue 4).

`{"frame": int, "timestamp_ns": int, "people": [{"id": int, "keypoints3d": [[x, y, z, conf] x 135]}]}`
in `wholebody135` order, metres, the calibration's world frame, `null` for a missing joint.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Iterable, Iterator

import numpy as np

from streamcap.keypoints.wholebody135 import NUM_KEYPOINTS


@dataclass
class KeypointsFrame:
    """One line: frame index, timestamp, and {person id: keypoints3d (135, 4)} (NaN xyz, conf 0 = missing)."""

    frame: int
    timestamp_ns: int
    people: dict[int, np.ndarray]


def frame_to_json(frame: int, timestamp_ns: int, people: dict[int, np.ndarray]) -> str:
    """{id: (135, 4)} -> one JSON line (no newline); joints with non-finite xyz or conf <= 0 are null."""
    out = []
    for pid, kp in people.items():
        kp = np.asarray(kp, dtype=np.float64)
        if kp.shape != (NUM_KEYPOINTS, 4):
            raise ValueError(f"frame {frame} person {pid}: keypoints3d must be ({NUM_KEYPOINTS}, 4), got {kp.shape}")
        ok = np.isfinite(kp).all(-1) & (kp[:, 3] > 0)
        out.append({"id": int(pid), "keypoints3d": [[round(float(x), 6) for x in row] if o else None for row, o in zip(kp, ok)]})
    return json.dumps({"frame": int(frame), "timestamp_ns": int(timestamp_ns), "people": out}, separators=(",", ":"))


def result_to_json(result) -> str:
    """A tracker FrameResult (its observed people) or a KeypointsFrame -> one JSON line (no newline)."""
    if isinstance(result, KeypointsFrame):
        return frame_to_json(result.frame, result.timestamp_ns, result.people)
    return frame_to_json(result.index, result.timestamp_ns, {p.track_id: p.keypoints3d for p in result.observed})


class KeypointsJsonlWriter:
    """Streaming writer: `with KeypointsJsonlWriter(path) as w: w.write(result)` (one line per call, flushed)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._file: IO[str] | None = open(self.path, "w", encoding="utf-8")
        self.lines = 0

    def write(self, result) -> None:
        if self._file is None:
            raise ValueError(f"{self.path}: writer is closed")
        self._file.write(result_to_json(result) + "\n")
        self._file.flush()
        self.lines += 1

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> "KeypointsJsonlWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_keypoints_jsonl(path: str | Path, results: Iterable) -> int:
    """Write tracker FrameResults (their observed people) or KeypointsFrames to path -> lines written."""
    with KeypointsJsonlWriter(path) as w:
        for r in results:
            w.write(r)
    return w.lines


def read_keypoints_jsonl(path: str | Path) -> Iterator[KeypointsFrame]:
    """Parse a keypoints JSON Lines file; errors name the file, line and field."""
    path = Path(path)
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            where = f"{path}:{lineno}"
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{where}: not valid JSON ({e.msg})") from None
            for key, kind in (("frame", int), ("timestamp_ns", int), ("people", list)):
                if not isinstance(obj.get(key), kind):
                    raise ValueError(f"{where}: field {key!r} must be {kind.__name__}, got {type(obj.get(key)).__name__}")
            people = {}
            for n, person in enumerate(obj["people"]):
                if not isinstance(person, dict) or not isinstance(person.get("id"), int):
                    raise ValueError(f"{where}: people[{n}].id must be an int")
                rows = person.get("keypoints3d")
                if not isinstance(rows, list) or len(rows) != NUM_KEYPOINTS:
                    raise ValueError(f"{where}: people[{n}].keypoints3d must be a list of {NUM_KEYPOINTS} joints")
                kp = np.zeros((NUM_KEYPOINTS, 4))
                kp[:, :3] = np.nan
                for j, row in enumerate(rows):
                    if row is None:
                        continue
                    if not (isinstance(row, list) and len(row) == 4 and all(isinstance(x, (int, float)) for x in row)):
                        raise ValueError(f"{where}: people[{n}].keypoints3d[{j}] must be null or [x, y, z, conf]")
                    kp[j] = row
                people[person["id"]] = kp
            yield KeypointsFrame(obj["frame"], obj["timestamp_ns"], people)
