"""JSON Lines of 3D keypoints, one line per frame (the evaluation/export format of issue 4).

`{"frame": int, "timestamp_ns": int, "people": [{"id": int, "keypoints3d": [[x, y, z, conf] x 135], "evidence": str}]}`
in `wholebody135` order, metres, the calibration's world frame.

"evidence" (when the producer said what each keypoint rests on; docs/CONVENTIONS.md "Keypoint
evidence and confidence"): 135 letters, one per keypoint, `m` measured (>= 2 views this frame),
`p` predicted (from the track, confidence scaled down), `i` implied by the body model only
(confidence 0, its xyz given), `s` seen by a single view (depth from the floor or the body's size),
`-` missing. With it, a row is `null` exactly where the letter is
`-`. Without it (older files, producers that do not say) a row is `null` where the joint is
missing or its confidence <= 0.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Iterable, Iterator

import numpy as np

from streamcap.io.convert import keypoints_with_evidence
from streamcap.keypoints import evidence as kp_evidence
from streamcap.keypoints.wholebody135 import NUM_KEYPOINTS


@dataclass
class KeypointsFrame:
    """One line: frame index, timestamp, {person id: keypoints3d (135, 4)} (NaN xyz, conf 0 =
    missing) and {person id: (135,) uint8 evidence codes} for the people whose line said
    (streamcap.keypoints.evidence; people without are absent from `evidence`)."""

    frame: int
    timestamp_ns: int
    people: dict[int, np.ndarray]
    evidence: dict[int, np.ndarray] = field(default_factory=dict)


def frame_to_json(frame: int, timestamp_ns: int, people: dict[int, np.ndarray],
                  evidence: dict[int, np.ndarray] | None = None) -> str:
    """{id: (135, 4)} (+ {id: (135,) evidence codes}) -> one JSON line (no newline).

    A person with evidence: keypoints and evidence are made to agree first
    (streamcap.io.convert.keypoints_with_evidence), rows are null exactly where the evidence is
    MISSING, MODEL keypoints are written with their xyz and confidence 0, and "evidence" holds
    the letters. A person without: joints with non-finite xyz or conf <= 0 are null."""
    evidence = evidence or {}
    out = []
    for pid, kp in people.items():
        kp = np.asarray(kp, dtype=np.float64)
        if kp.shape != (NUM_KEYPOINTS, 4):
            raise ValueError(f"frame {frame} person {pid}: keypoints3d must be ({NUM_KEYPOINTS}, 4), got {kp.shape}")
        ev = evidence.get(pid)
        if ev is None:
            ok = np.isfinite(kp).all(-1) & (kp[:, 3] > 0)
        else:
            kp, ev = keypoints_with_evidence(kp, ev, f"frame {frame} person {pid}")
            ok = ev != kp_evidence.MISSING
        person = {"id": int(pid), "keypoints3d": [[round(float(x), 6) for x in row] if o else None for row, o in zip(kp, ok)]}
        if ev is not None:
            person["evidence"] = kp_evidence.to_letters(ev)
        out.append(person)
    return json.dumps({"frame": int(frame), "timestamp_ns": int(timestamp_ns), "people": out}, separators=(",", ":"))


def result_to_json(result) -> str:
    """A tracker TrackedFrame (its observed people; their `keypoint_evidence` when set) or a
    KeypointsFrame -> one JSON line (no newline)."""
    if isinstance(result, KeypointsFrame):
        return frame_to_json(result.frame, result.timestamp_ns, result.people, result.evidence)
    evidence = {p.track_id: ev for p in result.observed if (ev := getattr(p, "keypoint_evidence", None)) is not None}
    return frame_to_json(result.index, result.timestamp_ns, {p.track_id: p.keypoints3d for p in result.observed}, evidence)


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
    """Write tracker TrackedFrames (their observed people) or KeypointsFrames to path -> lines written."""
    with KeypointsJsonlWriter(path) as w:
        for r in results:
            w.write(r)
    return w.lines


def read_keypoints_jsonl(path: str | Path) -> Iterator[KeypointsFrame]:
    """Parse a keypoints JSON Lines file (with or without "evidence"); errors name the file, line
    and field. Null rows read as NaN xyz, conf 0."""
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
            people, evidence = {}, {}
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
                if "evidence" in person:
                    evidence[person["id"]] = _read_evidence(person["evidence"], rows, f"{where}: people[{n}]")
                people[person["id"]] = kp
            yield KeypointsFrame(obj["frame"], obj["timestamp_ns"], people, evidence)


def _read_evidence(text, rows: list, where: str) -> np.ndarray:
    """A person's "evidence" string -> (135,) codes, checked against its rows (null exactly at '-')."""
    if not isinstance(text, str) or len(text) != NUM_KEYPOINTS:
        got = f"{len(text)} letters" if isinstance(text, str) else type(text).__name__
        raise ValueError(f"{where}.evidence must be a string of {NUM_KEYPOINTS} letters "
                         f"({kp_evidence.LETTERS!r}), got {got}")
    try:
        codes = kp_evidence.from_letters(text)
    except ValueError as e:
        raise ValueError(f"{where}.{e}") from None
    for j, (code, row) in enumerate(zip(codes, rows)):
        if (row is None) != (code == kp_evidence.MISSING):
            raise ValueError(f"{where}.evidence[{j}]: {text[j]!r} contradicts keypoints3d[{j}] = "
                             f"{'null' if row is None else 'a position'} (null exactly where the evidence is '-')")
    return codes
