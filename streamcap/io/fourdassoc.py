"""4D Association (Shelf) files: bottom-up OpenPose detections, skeleton files, and PAF assembly.

Grammar (4DA src/openpose.cpp ParseDetections; ../shared/data/shelf-4dassoc/README.txt):
`skelType frameCount`, then per frame 25 joint blocks `n, x[n], y[n], score[n]` (x, y normalised:
pixel = x * (W - 1), y * (H - 1)) and 26 PAF matrices (n_A x n_B, row-major) in PAF_PAIRS order.
Skeleton files (gt.txt, 4DA output): `jointCount frameCount`, per frame `personCount`, per person
`personId` and a 4 x J matrix (rows x, y, z, flag/value).

Assembly follows OpenPose's connectBodyPartsCpu: per limb in PAF_PAIRS order, candidate pairs
sorted by PAF score, greedily accepted while both ends are unused in that limb; accepted limbs grow
the person already holding one end (or start a new one). Because 4DA's PAF order is not a tree
traversal ((9,10) comes before (8,9)), a limb joining two partial people merges them when their
parts do not overlap (the original CMU Python demo's rule). People with fewer than `min_parts`
non-foot parts or mean score below `min_mean_score` are dropped (OpenPose defaults 3 and 0.4).
Shoulder-ear limbs only complete existing people, uncounted (OpenPose's ear rule). The file's PAF
values are used as written (4DA itself raises them to the power 0.2 for its own association).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from streamcap.cameras.calibration import load_calibration
from streamcap.cameras.camera import Rig
from streamcap.frames import Detection2D, KeypointCandidates, MultiViewFrame
from streamcap.io.sources import select_cameras
from streamcap.keypoints.maps import to_wholebody135

NUM_JOINTS = 25
BODY25_SKEL_TYPE = 4  # 4DA's SkelType enum value for BODY25
# 4DA's BODY25 PAF order (OpenPose BODY_25 network order): PAF_PAIRS[p] = (joint A, joint B).
PAF_PAIRS: tuple[tuple[int, int], ...] = tuple(zip(
    (1, 9, 10, 8, 8, 12, 13, 1, 2, 3, 2, 1, 5, 6, 5, 1, 0, 0, 15, 16, 14, 19, 14, 11, 22, 11),
    (8, 10, 11, 9, 12, 13, 14, 2, 3, 4, 17, 5, 6, 7, 18, 0, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24),
))
FOOT_JOINTS = range(19, 25)  # not counted towards min_parts (OpenPose: too many false positives)
# Shoulder-ear limbs only complete people that exist and add no count or score (OpenPose's rule for
# "person looking away from the camera").
EAR_PAIRS = ((2, 17), (5, 18))


class FourDAssocFormatError(ValueError):
    """A 4D Association file does not follow its grammar; the message names file, field, position."""


@dataclass(frozen=True, eq=False)
class BottomUpDetections:
    """One view, one frame of bottom-up output.

    joints: 25 arrays (n_j, 3) `(x_px, y_px, score)`, BODY_25 joint order.
    pafs: 26 arrays (n_A, n_B) PAF scores between candidates of PAF_PAIRS[p] (raw file values).
    """

    joints: tuple[np.ndarray, ...]
    pafs: tuple[np.ndarray, ...]


@dataclass(frozen=True, eq=False)
class AssembledPeople:
    """People assembled from one BottomUpDetections.

    keypoints: (P, 25, 3) BODY_25 `(x_px, y_px, score)`, zeros where missing.
    candidates: (P, 25) int index into `joints[j]`, -1 where missing. score: (P,) OpenPose's
    person score: sum of part and limb scores / number of counted non-foot parts.
    """

    keypoints: np.ndarray
    candidates: np.ndarray
    score: np.ndarray


class _Tokens:
    """Whitespace-separated numbers of one file, read front to back with positions in errors."""

    def __init__(self, path: Path):
        self.path = path
        text = path.read_text()
        try:
            self.values = np.array(text.split(), dtype=np.float64)
        except ValueError as e:
            raise FourDAssocFormatError(f"{path}: non-numeric token ({e})") from None
        bad = np.flatnonzero(~np.isfinite(self.values))
        if bad.size:
            raise FourDAssocFormatError(f"{path}: token {bad[0]}: expected a finite number, got {self.values[bad[0]]}")
        self.as_list = self.values.tolist()  # counts are read one at a time: Python floats are faster
        self.pos = 0

    # `field % args` names the grammar element; it is formatted only for an error message.
    def _need(self, n: int, field: str, args: tuple) -> None:
        if self.pos + n > self.values.size:
            raise FourDAssocFormatError(
                f"{self.path}: {field % args}: expected {n} more value(s) at token {self.pos}, "
                f"file has {self.values.size}"
            )

    def count(self, field: str, *args) -> int:
        self._need(1, field, args)
        v = self.as_list[self.pos]
        if v < 0 or v != int(v):
            raise FourDAssocFormatError(
                f"{self.path}: {field % args}: expected a non-negative integer at token {self.pos}, got {v}"
            )
        self.pos += 1
        return int(v)

    def take(self, n: int, field: str, *args) -> np.ndarray:
        return self.values[self.skip(n, field, *args) : self.pos]

    def skip(self, n: int, field: str, *args) -> int:
        """Step over n values; -> the position of the first."""
        self._need(n, field, args)
        self.pos += n
        return self.pos - n

    def finish(self) -> None:
        if self.pos != self.values.size:
            raise FourDAssocFormatError(
                f"{self.path}: {self.values.size - self.pos} trailing value(s) after token {self.pos} "
                "(the grammar is complete there)"
            )


def read_detections(path: str | Path, image_size: tuple[int, int]) -> list[BottomUpDetections]:
    """Parse one view's detection file -> per-frame BottomUpDetections in pixels.

    image_size: (width, height) of that view; pixel = normalised * (size - 1) (4DA's convention).
    Strict: every token is consumed exactly; any deviation raises FourDAssocFormatError.
    """
    path = Path(path)
    tok = _Tokens(path)
    skel_type = tok.count("header skelType")
    if skel_type != BODY25_SKEL_TYPE:
        raise FourDAssocFormatError(f"{path}: header skelType: expected {BODY25_SKEL_TYPE} (BODY25), got {skel_type}")
    num_frames = tok.count("header frameCount")
    # one pass over the grammar (validating it) that notes where each joint block starts, then every
    # candidate of the file gathered in one step (per-block numpy calls were most of a Shelf start-up)
    counts, starts, pafs = [], [], []
    for f in range(num_frames):
        n_frame = []
        for j in range(NUM_JOINTS):
            n = tok.count("frame %d joint %d candidate count", f, j)
            starts.append(tok.skip(3 * n, "frame %d joint %d candidates", f, j))
            n_frame.append(n)
        counts += n_frame
        for p, (a, b) in enumerate(PAF_PAIRS):
            na, nb = n_frame[a], n_frame[b]
            pafs.append(tok.take(na * nb, "frame %d PAF %d (%d-%d) %dx%d matrix", f, p, a, b, na, nb).reshape(na, nb))
    tok.finish()
    n = np.array(counts, dtype=np.int64)
    block = np.repeat(np.arange(len(n)), n)  # candidate -> its block
    first = np.repeat(np.cumsum(n) - n, n)  # the block's first candidate
    start = np.array(starts, dtype=np.int64)[block] + np.arange(len(block)) - first
    # block layout: x[n], y[n], score[n] -> rows (x, y, score)
    candidates = tok.values[start[:, None] + n[block][:, None] * np.arange(3)]
    candidates[:, :2] *= np.array([image_size[0] - 1, image_size[1] - 1], dtype=np.float64)
    ends = np.cumsum(n).tolist()
    joints = [candidates[e - k:e] for e, k in zip(ends, counts)]
    return [BottomUpDetections(tuple(joints[f * NUM_JOINTS:(f + 1) * NUM_JOINTS]), tuple(pafs[f * len(PAF_PAIRS):(f + 1) * len(PAF_PAIRS)]))
            for f in range(num_frames)]


def read_skeleton_file(path: str | Path) -> list[dict[int, np.ndarray]]:
    """Parse a 4DA skeleton file (gt.txt, skel output) -> per frame {person id: (J, 4) x, y, z, value}."""
    path = Path(path)
    tok = _Tokens(path)
    num_joints = tok.count("header jointCount")
    num_frames = tok.count("header frameCount")
    frames = []
    for f in range(num_frames):
        people: dict[int, np.ndarray] = {}
        for _ in range(tok.count("frame %d personCount", f)):
            pid = tok.count("frame %d personId", f)
            if pid in people:
                raise FourDAssocFormatError(f"{path}: frame {f} personId: duplicate id {pid}")
            matrix = tok.take(4 * num_joints, "frame %d person %d 4x%d matrix", f, pid, num_joints)
            people[pid] = matrix.reshape(4, num_joints).T.copy()
        frames.append(people)
    tok.finish()
    return frames


def assemble_people(
    det: BottomUpDetections, min_paf_score: float = 1e-6, min_parts: int = 3, min_mean_score: float = 0.4
) -> AssembledPeople:
    """Greedy PAF assembly of one view's peaks into BODY_25 skeletons (module docstring)."""
    people: list[np.ndarray] = []  # each (25,) candidate index, -1 missing
    scores: list[float] = []  # sum of part and limb scores
    counts: list[int] = []  # parts counted (ears attached by EAR_PAIRS are not)
    joint_scores = [j[:, 2] for j in det.joints]
    for p, (a, b) in enumerate(PAF_PAIRS):
        paf = det.pafs[p]
        if paf.size == 0:
            continue
        ia, ib = np.nonzero(paf > min_paf_score)
        s = paf[ia, ib]
        order = np.lexsort((-ib, -ia, -s))  # score descending (ties: higher index first, like std::greater)
        used_a, used_b = set(), set()
        for k in order:
            ca, cb, sc = int(ia[k]), int(ib[k]), float(s[k])
            if ca in used_a or cb in used_b:
                continue
            used_a.add(ca)
            used_b.add(cb)
            if (a, b) in EAR_PAIRS:
                for q in people:
                    if q[a] == ca and q[b] < 0:
                        q[b] = cb
                    elif q[b] == cb and q[a] < 0:
                        q[a] = ca
                continue
            owner_a = next((i for i, q in enumerate(people) if q[a] == ca), None)
            owner_b = next((i for i, q in enumerate(people) if q[b] == cb), None)
            if owner_a is None and owner_b is None:
                q = np.full(NUM_JOINTS, -1)
                q[a], q[b] = ca, cb
                people.append(q)
                scores.append(joint_scores[a][ca] + joint_scores[b][cb] + sc)
                counts.append(2)
            elif owner_b is None:
                if people[owner_a][b] < 0:
                    people[owner_a][b] = cb
                    scores[owner_a] += joint_scores[b][cb] + sc
                    counts[owner_a] += 1
            elif owner_a is None:
                if people[owner_b][a] < 0:
                    people[owner_b][a] = ca
                    scores[owner_b] += joint_scores[a][ca] + sc
                    counts[owner_b] += 1
            elif owner_a != owner_b:
                qa, qb = people[owner_a], people[owner_b]
                if not np.any((qa >= 0) & (qb >= 0)):
                    people[owner_a] = np.maximum(qa, qb)
                    scores[owner_a] += scores[owner_b] + sc
                    counts[owner_a] += counts[owner_b]
                    del people[owner_b], scores[owner_b], counts[owner_b]
    feet = [sum(q[j] >= 0 for j in FOOT_JOINTS) for q in people]
    kept = [
        i for i in range(len(people))
        if counts[i] - feet[i] >= min_parts and scores[i] / max(counts[i] - feet[i], 1) >= min_mean_score
    ]
    cand = np.array([people[i] for i in kept], dtype=np.int64).reshape(-1, NUM_JOINTS)
    kp = np.zeros(cand.shape + (3,))
    for j in range(NUM_JOINTS):
        has = cand[:, j] >= 0
        kp[has, j] = det.joints[j][cand[has, j]]
    score = np.array([scores[i] / max(counts[i] - feet[i], 1) for i in kept])
    return AssembledPeople(kp, cand, score)


def keypoint_candidates(det: BottomUpDetections, people: AssembledPeople) -> KeypointCandidates:
    """One view's peaks as KeypointCandidates (BODY_25 joint j is wholebody135 keypoint j), each with the
    assembled person that uses it (-1 none)."""
    keypoint = np.repeat(np.arange(NUM_JOINTS), [len(c) for c in det.joints])
    detection = np.full(len(keypoint), -1, dtype=np.int64)
    start = np.concatenate([[0], np.cumsum([len(c) for c in det.joints])])
    person, joint = np.nonzero(people.candidates >= 0)
    detection[start[joint] + people.candidates[person, joint]] = person
    return KeypointCandidates(keypoint, np.concatenate(det.joints).reshape(-1, 3), detection)


class FourDAssocFrames(Sequence[MultiViewFrame]):
    """The frames of a 4DA dataset as MultiViewFrame (assembled people in wholebody135, and every
    view's peaks as `candidates`).

    detections[camera][frame]: the raw BottomUpDetections; people[camera][frame]: AssembledPeople
    (Detection2D.source_index is the person's index there).
    """

    def __init__(
        self, camera_names: list[str], detections: dict[str, list[BottomUpDetections]], fps: float, **assembly
    ):
        self.camera_names = camera_names
        self.detections = detections
        self.fps = fps
        self._assembly = assembly
        self._people: dict[tuple[str, int], AssembledPeople] = {}
        self.num_frames = len(detections[camera_names[0]])

    def people(self, camera: str, frame: int) -> AssembledPeople:
        key = (camera, frame)
        if key not in self._people:
            self._people[key] = assemble_people(self.detections[camera][frame], **self._assembly)
        return self._people[key]

    def __len__(self) -> int:
        return self.num_frames

    def __getitem__(self, i: int) -> MultiViewFrame:  # type: ignore[override]
        if not -self.num_frames <= i < self.num_frames:
            raise IndexError(f"frame {i} out of range 0..{self.num_frames - 1}")
        i %= self.num_frames
        views, candidates = {}, {}
        for cam in self.camera_names:
            ppl = self.people(cam, i)
            wb = to_wholebody135(ppl.keypoints, "body25")
            views[cam] = [Detection2D(wb[k], source_index=k) for k in range(len(wb))]
            candidates[cam] = keypoint_candidates(self.detections[cam][i], ppl)
        return MultiViewFrame(index=i, timestamp_ns=round(i * 1e9 / self.fps), views=views, candidates=candidates)

    def __iter__(self) -> Iterator[MultiViewFrame]:
        for i in range(self.num_frames):
            yield self[i]


def load_fourdassoc_dataset(root: str | Path, fps: float = 25.0, cameras: Sequence[str] | None = None,
                            **assembly) -> tuple[Rig, FourDAssocFrames]:
    """A 4DA dataset folder (calibration.json, detection/<camera>.txt) -> (Rig, FourDAssocFrames).

    fps sets timestamps (frame i at i / fps s); 4DA does not state the Shelf rate, 25 is assumed.
    cameras: only these calibration cameras (rig and frames; the other detection files are not
    read); the rig keeps the calibration order; an unknown name raises ValueError listing the cameras.
    assembly: keyword arguments of assemble_people. Every view must have the same frame count.
    """
    root = Path(root)
    rig = select_cameras(load_calibration(root / "calibration.json", format="fourdassoc"), cameras,
                         f"4da:{root}: source.cameras")
    detections = {}
    for cam in rig.cameras:
        path = root / "detection" / f"{cam.name}.txt"
        if not path.exists():
            raise FileNotFoundError(f"{root}: no detection file {path.name} for calibration camera {cam.name!r}")
        detections[cam.name] = read_detections(path, cam.size)
    counts = {name: len(d) for name, d in detections.items()}
    if len(set(counts.values())) != 1:
        raise FourDAssocFormatError(f"{root}: views have different frame counts {counts}")
    return rig, FourDAssocFrames(rig.names, detections, fps, **assembly)
