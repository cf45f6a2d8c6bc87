"""`render_scene`: a seeded synthetic multi-view capture with its ground truth."""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from typing import Iterator, Mapping, Sequence

import numpy as np

from streamcap.body import load_model
from streamcap.body.model import BodyModel
from streamcap.cameras.camera import Rig
from streamcap.frames import MultiViewFrame
from streamcap.studio.detector import DetectorModel, synthesize_detections, visibility
from streamcap.studio.people import People, people_from_params, simulate_people
from streamcap.studio.rig import make_rig
from streamcap.studio.silhouette import render_silhouettes

CHUNK_FRAMES = 64  # frames simulated by the detector at once (bounds memory for big scenes)
# Frames of motion `stream_scene` simulates before its first frame; longer takes replay that motion
# forward and back with fresh detector noise, so memory and start-up stay bounded however long.
STREAM_TAKE_FRAMES = 300


@dataclass
class PersonTruth:
    """One person in one frame: keypoints3d (135, 4) world m + conf (1 = valid point, 0 = none);
    params: SMPL-X-named arrays for this frame (betas (S,), body_pose (63,), ...);
    visibility (V, 135) bool: the point is in view and unoccluded, per camera in rig order."""

    keypoints3d: np.ndarray
    params: dict[str, np.ndarray]
    visibility: np.ndarray


@dataclass
class FrameTruth:
    """people: person id -> PersonTruth for everyone in the capture area; labels: camera -> the
    person id of each detection in `frames[i].views[camera]` order (-1 = false positive)."""

    index: int
    timestamp_ns: int
    people: dict[int, PersonTruth]
    labels: dict[str, list[int]]


@dataclass
class SyntheticCapture:
    """rig; frames (MultiViewFrame per instant, detections shuffled, no identity); truth (FrameTruth
    per frame); people: whole-take arrays (see People); colors (P, 2, 3) uint8 BGR top/bottom
    clothing; signatures (P, D) appearance descriptors or None."""

    preset: str
    fps: float
    seed: int
    rig: Rig
    frames: list[MultiViewFrame]
    truth: list[FrameTruth]
    people: People
    colors: np.ndarray
    signatures: np.ndarray | None = None

    @property
    def num_people(self) -> int:
        return self.people.num_people

    def labelled_keypoints2d(self, f: int) -> dict[int, np.ndarray]:
        """Frame f's detections grouped by their true person: person id -> (V, 135, 3) in rig order
        (zeros where that view has no detection of the person); false positives are left out."""
        frame, truth = self.frames[f], self.truth[f]
        out = {}
        for pid in sorted(truth.people):
            kp2 = np.zeros((len(self.rig), 135, 3))
            for v, name in enumerate(self.rig.names):
                for det, label in zip(frame.views[name], truth.labels[name]):
                    if label == pid:
                        kp2[v] = det.keypoints
            out[pid] = kp2
        return out

    def keypoints3d(self) -> np.ndarray:
        """(F, P, 135, 4) ground truth; conf 0 where a person is absent or a point has no model counterpart."""
        kp = self.people.keypoints.transpose(1, 0, 2, 3)
        conf = (self.people.present.T[:, :, None] & self.people.keypoint_valid[None, None]).astype(np.float64)
        return np.concatenate([kp, conf[..., None]], axis=-1)


@functools.lru_cache(maxsize=4)
def _cached_model(spec: str) -> BodyModel:
    return load_model(spec)


def _resolve_model(model: BodyModel | str | os.PathLike) -> BodyModel:
    return model if isinstance(model, BodyModel) else _cached_model(str(model))


def timestamp_ns(index: int, fps: float) -> int:
    return int(round(index * 1e9 / fps))


def render_scene(preset: str = "walk", num_people: int = 2, num_views: int = 8, num_frames: int = 120,
                 fps: float = 30.0, seed: int = 0, detector: DetectorModel | str = "realistic",
                 rig: Rig | None = None, model: BodyModel | str | os.PathLike = "default",
                 occlusion: bool = True, bboxes: bool = False, descriptor_dim: int = 0,
                 images: bool = False, with_vertices: bool = False,
                 motion: Sequence[Mapping[str, np.ndarray]] | None = None) -> SyntheticCapture:
    """Simulate a take: people move per `preset` (streamcap.studio.PRESETS), a rig films them (rig
    given, else make_rig(num_views, seed=seed)) and a simulated detector reports shuffled 2D
    detections. detector: a DetectorModel, "realistic" (DetectorModel()) or "clean" (exact
    projections of visible points, nothing spurious). model: BodyModel, "default" or an SMPL-X
    file. bboxes / descriptor_dim / images: attach boxes, appearance descriptors (D floats), or
    per-view silhouette images (BGR, person colours; memory grows with frames x views).
    motion: instead of the preset's scripted motion, per person a dict of per-frame SMPL-X
    parameters of `model` (see streamcap.studio.people.people_from_params: world z up, lowest
    vertex put on the floor each frame); num_people and num_frames then come from it and `preset`
    only names the take. Same arguments -> identical output."""
    if isinstance(detector, str):
        if detector not in ("realistic", "clean"):
            raise ValueError(f"render_scene: detector must be a DetectorModel, 'realistic' or 'clean', got {detector!r}")
        detector = DetectorModel.clean() if detector == "clean" else DetectorModel()
    if rig is None:
        rig = make_rig(num_views, seed=seed)
    body = _resolve_model(model)
    root = np.random.default_rng(seed)
    people_rng, det_rng, look_rng = root.spawn(3)
    if motion is not None:
        people = people_from_params(body, motion, with_vertices=with_vertices)
        num_people, num_frames = people.present.shape
        if fps <= 0:
            raise ValueError(f"render_scene: fps must be > 0, got {fps}")
    else:
        people = simulate_people(preset, num_people, num_frames, fps, people_rng, body,
                                 with_vertices=with_vertices)
    colors = look_rng.integers(30, 226, (num_people, 2, 3)).astype(np.uint8)
    signatures = look_rng.standard_normal((num_people, descriptor_dim)) if descriptor_dim > 0 else None

    frames: list[MultiViewFrame] = []
    truth: list[FrameTruth] = []
    starts = range(0, num_frames, CHUNK_FRAMES)
    for start, rng in zip(starts, det_rng.spawn(len(starts))):
        sl = slice(start, min(start + CHUNK_FRAMES, num_frames))
        geo = visibility(rig, people.keypoints[:, sl], people.joints[:, sl], people.present[:, sl],
                         people.keypoint_valid, occlusion=occlusion)
        views, labels = synthesize_detections(rig, geo, detector, rng, bboxes=bboxes, signatures=signatures)
        visible = geo.visible
        for i, (v, lab) in enumerate(zip(views, labels)):
            f = start + i
            ts = timestamp_ns(f, fps)
            imgs = render_silhouettes(rig, people, f, colors) if images else None
            frames.append(MultiViewFrame(index=f, timestamp_ns=ts, views=v, images=imgs))
            people_f = {}
            for p in range(num_people):
                if not people.present[p, f]:
                    continue
                kp = np.concatenate([people.keypoints[p, f], people.keypoint_valid[:, None].astype(np.float64)], axis=1)
                params = {k: a[f] for k, a in people.params[p].items()}
                people_f[p] = PersonTruth(kp, params, visible[:, p, i])
            truth.append(FrameTruth(f, ts, people_f, lab))
    return SyntheticCapture(preset, fps, seed, rig, frames, truth, people, colors, signatures)


def stream_scene(preset: str = "walk", num_people: int = 2, num_views: int = 8, num_frames: int = 120,
                 fps: float = 30.0, seed: int = 0, detector: DetectorModel | str = "realistic",
                 take_frames: int = STREAM_TAKE_FRAMES) -> tuple[Rig, Iterator[MultiViewFrame]]:
    """The rig and a lazy stream of `num_frames` frames, for live-like sources (`streamcap demo`).

    The first min(num_frames, take_frames) frames are `render_scene`'s with the same arguments;
    after them the same motion plays backward, then forward again, and so on (positions stay
    continuous), each pass with new detector noise (seeded by (seed, pass)), simulated
    CHUNK_FRAMES at a time while the stream is read. Frame indices and timestamps keep counting."""
    if take_frames < 2:
        raise ValueError(f"stream_scene: take_frames must be >= 2 (motion to play back and forth), got {take_frames}")
    take = render_scene(preset, num_people=num_people, num_views=num_views, num_frames=min(num_frames, take_frames),
                        fps=fps, seed=seed, detector=detector)
    take_detector = detector  # render_scene has checked it
    if isinstance(detector, str):
        take_detector = DetectorModel.clean() if detector == "clean" else DetectorModel()

    def frames() -> Iterator[MultiViewFrame]:
        yield from take.frames
        n = len(take.frames)
        f, passes = n, 1
        people = take.people
        while f < num_frames:
            order = np.arange(n - 2, -1, -1) if passes % 2 else np.arange(1, n)  # turn without repeating a frame
            rng = np.random.default_rng([seed, passes])
            for start in range(0, len(order), CHUNK_FRAMES):
                idx = order[start:start + CHUNK_FRAMES][: num_frames - f]
                if not len(idx):
                    return
                geo = visibility(take.rig, people.keypoints[:, idx], people.joints[:, idx], people.present[:, idx],
                                 people.keypoint_valid)
                views, _ = synthesize_detections(take.rig, geo, take_detector, rng)
                for v in views:
                    yield MultiViewFrame(index=f, timestamp_ns=timestamp_ns(f, fps), views=v)
                    f += 1
            passes += 1

    return take.rig, frames()
