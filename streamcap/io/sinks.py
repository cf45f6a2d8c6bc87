"""Engine sinks: where the engine's output goes. All of them are fed the same messages.

`Fanout` is the one sink the pipeline drives: it encodes each `ProcessedFrame` once
(`encode_result`: BodyFrame per person; Associations, the input frame and a Foxglove SceneUpdate
when a sink first asks) and hands that `EncodedFrame` to every `EncodedSink`, the live streams
before the files (`streamcap.session`):

- `McapSink`: the recording (inputs, associations, body frames, stats, skeletons, scene);
- `ZenohSink`: body streams, stats, skeleton/session/history queryables, liveliness;
- `JsonlSink`: 3D keypoints as JSON Lines (the association issue's format);
- `NpzSink`: one .npz per track of SMPL-X parameters (and keypoints) over time;
- `streamcap.io.foxglove_live.FoxgloveLiveSink`: the scene, bodies and stats to live Foxglove clients;
- `streamcap.io.vmc.VmcSink`: VMC (OSC over UDP) bundles for game engines and VTuber tools.

Every sink writes a person's keypoints and keypoint evidence made to agree the same way
(`streamcap.io.convert.keypoints_with_evidence`: MODEL/MISSING keypoints confidence 0, no finite
position = MISSING), so the recording, the stream, JSON Lines and npz say the same thing.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Protocol

import numpy as np

from streamcap.engine.metrics import SessionMetrics
from streamcap.io.camera_images import CameraImageRecorder, ImageFrame, ImageOptions
from streamcap.io.convert import (
    associations_to_proto,
    body_frame_to_proto,
    frame_to_proto,
    keypoints_with_evidence,
    pipeline_stats_to_proto,
    rig_from_proto,
    skeleton_to_proto,
)
from streamcap.io.foxglove_scene import camera_frusta_scene_update, skeleton_scene_update
from streamcap.io.schema import pb
from streamcap.keypoints.wholebody135 import NUM_KEYPOINTS
from streamcap.results import PersonFit, ProcessedFrame, now_ns, track_status_name

# SMPL-X parameter names an npz per track carries (when the fitter produced them).
SMPLX_PARAMS = (
    "global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "jaw_pose", "leye_pose",
    "reye_pose", "betas", "expression", "transl",
)
# npz keypoint_evidence rows of frames whose producer gave no evidence (not a streamcap.keypoints.evidence code)
NPZ_EVIDENCE_UNKNOWN = 255


class EncodedFrame:
    """The wire messages of one frame, built once and shared by every sink. The body frames and
    skeletons are built with it; the input frame, the associations and the Foxglove scene only when
    a sink first asks for them (the live streams go first and need none of them, so a client does
    not wait for what only the recording and Foxglove use, and a sink set without them never
    builds them)."""

    def __init__(self, result: ProcessedFrame, cameras: list[str], bodies: list[pb.BodyFrame],
                 skeletons: list[pb.SkeletonDefinition]) -> None:
        self.frame_index = result.frame.index
        self.timestamp_ns = result.frame.timestamp_ns
        self.bodies = bodies
        self.body_bytes = [(b.track_id, b.SerializeToString()) for b in bodies]  # (track_id, serialized BodyFrame)
        self.skeletons = skeletons  # per-track shapes that changed
        self._result, self._cameras = result, cameras

    @cached_property
    def input(self) -> pb.MultiViewFrame:
        return frame_to_proto(self._result.frame)

    @cached_property
    def associations(self) -> pb.Associations:
        result = self._result
        owned = {int(t.track_id): {c: int(i) for c, i in (getattr(t, "detections", None) or {}).items()} for t in result.tracked}
        used = {(c, i) for dets in owned.values() for c, i in dets.items()}
        unassigned: dict[str, list[int]] = {}
        for c, dets in result.frame.views.items():
            free = [i for i in range(len(dets)) if (c, i) not in used]
            if free:
                unassigned[c] = free
        return associations_to_proto(self.frame_index, self.timestamp_ns, self._cameras, owned, unassigned)

    @cached_property
    def scene(self):
        """foxglove SceneUpdate: each person's skeleton."""
        return skeleton_scene_update([(p.track_id, p.keypoints3d, p.keypoint_evidence) for p in self._result.people],
                                     self.timestamp_ns)


def _latency_ns(result: ProcessedFrame) -> dict[str, int]:
    """Per-stage durations known when the frame is encoded (queue waits folded into "queue")."""
    t = result.timing
    out = {name: int(ms * 1e6) for name, ms in t.stage_ms.items()}
    out["queue"] = int(sum(t.queue_ms.values()) * 1e6)
    out["total"] = now_ns() - t.received_ns
    return out


_QUALITY_TYPES = {f.name: f.cpp_type for f in pb.FitQuality.DESCRIPTOR.fields}


def _quality_fields(quality: dict) -> dict:
    """A fitter's quality numbers -> FitQuality fields of the right types (others are left out)."""
    F = pb.FitQuality.DESCRIPTOR.fields[0]
    out = {}
    for k, v in quality.items():
        t = _QUALITY_TYPES.get(k)
        if t is None or k == "status":
            continue
        if t == F.CPPTYPE_BOOL:
            out[k] = bool(v)
        elif t in (F.CPPTYPE_UINT32, F.CPPTYPE_INT32, F.CPPTYPE_UINT64, F.CPPTYPE_INT64):
            out[k] = int(v)
        else:
            out[k] = float(v)
    return out


def body_frame_message(person: PersonFit, result: ProcessedFrame, session_id: str, latency_ns: dict[str, int],
                       skeleton_revision: int = 0) -> pb.BodyFrame:
    arrays = {name: person.params[name] for name in SMPLX_PARAMS if name in person.params}
    kp, evidence = keypoints_with_evidence(person.keypoints3d, person.keypoint_evidence, f"track {person.track_id}")
    arrays["keypoints3d"] = np.nan_to_num(kp, nan=0.0)
    if person.local_rotations is not None:
        arrays["local_rotations"] = person.local_rotations
    if person.joints3d is not None:
        arrays["root_translation"] = np.asarray(person.joints3d)[0]
    quality = _quality_fields(person.quality)
    quality["status"] = person.status.value
    return body_frame_to_proto(
        track_id=person.track_id,
        frame_index=result.frame.index,
        timestamp_ns=result.frame.timestamp_ns,
        session_id=session_id,
        quality=quality,
        latency_ns=latency_ns,
        skeleton_revision=skeleton_revision,
        track_state="confirmed",
        keypoint_evidence=evidence,
        **arrays,
    )


def encode_result(result: ProcessedFrame, session_id: str, cameras: list[str],
                  revisions: dict[int, int] | None = None, skeleton_info: tuple[str, int, int] = ("", 0, 0)) -> EncodedFrame:
    """ProcessedFrame -> EncodedFrame (the same bytes go to every sink).

    revisions: track id -> current skeleton revision, updated here when a person carries new
    rest_joints; skeleton_info: (model name, num_betas, num_expression) for those definitions.
    """
    latency = _latency_ns(result)
    revisions = {} if revisions is None else revisions
    skeletons = []
    for p in result.people:
        if p.rest_joints is not None:
            revisions[p.track_id] = revisions.get(p.track_id, 0) + 1
            name, num_betas, num_expression = skeleton_info
            skeletons.append(skeleton_to_proto(name, p.rest_joints, betas=p.params.get("betas"), num_betas=num_betas or None,
                                               num_expression=num_expression, track_id=p.track_id, revision=revisions[p.track_id]))
    bodies = [body_frame_message(p, result, session_id, latency, revisions.get(p.track_id, 0)) for p in result.people]
    return EncodedFrame(result, cameras, bodies, skeletons)


def stats_message(metrics: SessionMetrics, queues: dict[str, tuple[int, int]], session_id: str,
                  tracked_people: int, extra_dropped: dict[str, int] | None = None) -> pb.PipelineStats:
    samples = {name: [int(v * 1e6) for v in p.samples()] for name, p in metrics.stage.items()}
    samples["total"] = [int(v * 1e6) for v in metrics.end_to_end.samples()]
    dropped = dict(metrics.dropped)
    dropped.update(extra_dropped or {})
    return pipeline_stats_to_proto(
        timestamp_ns=now_ns(),
        frames_in=metrics.frames_in,
        frames_processed=metrics.frames_out,
        dropped_by_reason=dropped,
        rejected_by_reason=dict(metrics.rejected),
        queues=queues,
        latency_samples_ns=samples,
        window_ns=0,
        tracked_people=tracked_people,
        frames_per_second=metrics.fps,
        session_id=session_id,
    )


class EncodedSink(Protocol):
    def write(self, result: ProcessedFrame, encoded: EncodedFrame) -> None: ...

    def write_stats(self, stats: pb.PipelineStats) -> None: ...

    def close(self) -> None: ...


class Fanout:
    """The pipeline's sink: encodes each frame once, feeds every EncodedSink the same messages.

    extra_dropped: optional callable returning a source's own drop counters (the live
    synchroniser's), merged into every statistics message.
    """

    def __init__(self, sinks: list[EncodedSink], session_id: str, cameras: list[str], extra_dropped=None,
                 template: pb.SkeletonDefinition | None = None) -> None:
        self.sinks = sinks
        self.session_id = session_id
        self.cameras = list(cameras)
        self.extra_dropped = extra_dropped
        self.last_stats: pb.PipelineStats | None = None
        self._tracked = 0
        self._revisions: dict[int, int] = {}
        self._skeleton_info = (template.model_name, template.num_betas, template.num_expression) if template else ("", 0, 0)

    def write(self, result: ProcessedFrame) -> None:
        """Every sink gets the frame, in order, even when one before it fails (a failing stream must
        not cost the recording a frame); the first failure is raised after all were tried."""
        encoded = encode_result(result, self.session_id, self.cameras, self._revisions, self._skeleton_info)
        self._tracked = tracked_people_count(result)
        errors = []
        for s in self.sinks:
            try:
                s.write(result, encoded)
            except Exception as e:
                errors.append(e)
        if errors:
            raise errors[0]

    def write_stats(self, metrics: SessionMetrics, queues: dict[str, tuple[int, int]]) -> None:
        extra = dict(self.extra_dropped()) if self.extra_dropped is not None else {}
        for s in self.sinks:  # sinks that drop rather than wait (VMC, live Foxglove) count it in `dropped`
            extra.update(getattr(s, "dropped", {}))
        stats = stats_message(metrics, queues, self.session_id, self._tracked, extra)
        self.last_stats = stats
        for s in self.sinks:
            s.write_stats(stats)

    def close(self) -> None:
        errors = []
        for s in self.sinks:
            try:
                s.close()
            except Exception as e:  # close the others anyway: their files must stay valid
                errors.append(e)
        if errors:
            raise errors[0]


class McapSink:
    """The recording, through streamcap.io.recording.RecordingWriter (zstd chunks, schemas
    registered, complete chunks on disk as it goes). Per-frame messages are logged at the frame's
    capture timestamp; statistics at the timestamp of the last frame written.

    split: "" (one file) or a rotation limit (`recording.parse_split`: "1GB", "10min"): the
    recording is then `<stem>-000.mcap`, `<stem>-001.mcap`, ... (`paths`), a new file starting at
    the first frame past the limit; each file is complete on its own (session info, rig, the
    template, every per-track skeleton so far, with the scene the camera frusta on
    /streamcap/cameras, and, with images, the cameras' calibrations).
    images: keep the frames' camera images with overlays (streamcap.io.camera_images, its own
    thread, writing through `_CurrentPart`), None = not. image_feed: where a frame without images
    gets them (a live source's camera nodes: streamcap.io.zenoh_images.ZenohImageFeed, closed
    with the sink)."""

    def __init__(self, path: str | Path, session_info: pb.SessionInfo, skeleton: pb.SkeletonDefinition,
                 scene: bool = True, images: ImageOptions | None = None, split: str = "", image_feed=None) -> None:
        from streamcap.io import recording  # lazy: a sink loads only its own format (mcap, zenoh)

        self._topics = recording
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._split_bytes, self._split_ns = recording.parse_split(split)
        self._splitting = bool(split)
        self._info = session_info
        self._skeletons: dict[int | None, pb.SkeletonDefinition] = {None: skeleton}
        self._scene = scene
        self._last_ts = session_info.start_time_ns
        self.paths: list[Path] = []
        self._part_start_ts: int | None = None
        self._part_lock = threading.Lock()  # rotation swaps the file the image thread writes to
        self.images = None
        self._image_feed = image_feed
        # the frusta need the rig when it has cameras; images need it (an empty rig is then an error)
        self._rig = rig_from_proto(session_info.rig, str(self.path)) if session_info.rig.cameras or images is not None else None
        self._writer = self._open_part()
        if images is not None:
            self.images = CameraImageRecorder(_CurrentPart(self), self._rig, images, session_info.start_time_ns)

    def _open_part(self):
        t = self._topics
        path = self.path.with_name(f"{self.path.stem}-{len(self.paths):03d}{self.path.suffix}") if self._splitting else self.path
        writer = t.RecordingWriter(path, self._info)
        for track_id, skeleton in self._skeletons.items():
            writer.write(t.TOPIC_SKELETON, skeleton, self._info.start_time_ns if track_id is None else self._last_ts)
        if self._scene and self._rig is not None:
            writer.write(t.TOPIC_CAMERAS, camera_frusta_scene_update(self._rig, self._last_ts), self._last_ts)
        if self.images is not None:
            self.images.write_calibrations(writer, self._last_ts)
        self.paths.append(path)
        self._part_start_ts = None
        return writer

    def _rotate_if_due(self, ts: int) -> None:
        if self._part_start_ts is None:
            self._part_start_ts = ts
            return
        if ((self._split_bytes is not None and self._writer.bytes_written >= self._split_bytes)
                or (self._split_ns is not None and ts - self._part_start_ts >= self._split_ns)):
            with self._part_lock:
                self._writer.close()
                self._writer = self._open_part()
            self._part_start_ts = ts

    def write(self, result: ProcessedFrame, encoded: EncodedFrame) -> None:
        t, ts = self._topics, encoded.timestamp_ns
        if self._splitting:
            self._rotate_if_due(ts)
        w = self._writer
        for skeleton in encoded.skeletons:
            w.write(t.TOPIC_SKELETON, skeleton, ts)
            self._skeletons[skeleton.track_id] = skeleton
        w.write(t.TOPIC_INPUT_FRAMES, encoded.input, ts)
        w.write(t.TOPIC_ASSOCIATIONS, encoded.associations, ts)
        for body in encoded.bodies:
            w.write(t.TOPIC_BODY, body, ts)
        if self._scene:
            w.write(t.TOPIC_SCENE, encoded.scene, ts)
        if self.images is not None and self.images.due(ts):
            images = result.frame.images or (self._image_feed.take(result.frame) if self._image_feed else None)
            if images:
                self.images.submit(image_frame(result, images))
        self._last_ts = ts

    def write_stats(self, stats: pb.PipelineStats) -> None:
        self._writer.write(self._topics.TOPIC_STATS, stats, self._last_ts)

    def close(self) -> None:
        try:
            if self._image_feed is not None:
                self._image_feed.close()
            if self.images is not None:
                self.images.close()
        finally:
            self._writer.close()


class _CurrentPart:
    """The file an McapSink writes now, for the image thread (rotation swaps it under the sink's lock)."""

    def __init__(self, sink: McapSink) -> None:
        self._sink = sink

    def write(self, topic: str, message, log_time_ns: int) -> None:
        with self._sink._part_lock:
            self._sink._writer.write(topic, message, log_time_ns)


def image_frame(result: ProcessedFrame, images: dict) -> ImageFrame:
    """What the image worker draws of a frame with these images (references to them, copies of the small arrays)."""
    frame = result.frame
    owner: dict[str, dict[int, int]] = {}
    for t in result.tracked:
        for cam, i in (getattr(t, "detections", None) or {}).items():
            owner.setdefault(cam, {})[int(i)] = int(t.track_id)
    people = []
    for p in result.people:
        kp, _ = keypoints_with_evidence(p.keypoints3d, p.keypoint_evidence, f"track {p.track_id}")
        if p.keypoint_evidence is None:  # no evidence: conf 0 means missing
            kp[~(kp[:, 3] > 0), :3] = np.nan
        people.append((p.track_id, kp[:, :3]))
    return ImageFrame(timestamp_ns=frame.timestamp_ns, images=dict(images),
                      detections={c: [d.keypoints for d in dets] for c, dets in frame.views.items()}, owner=owner, people=people)


class ZenohSink:
    """Body streams on an open Zenoh session through `BodyStreamPublisher` (the session belongs
    to the caller, who may share it with a live Zenoh source)."""

    def __init__(self, session, session_id: str, session_info: pb.SessionInfo, skeleton: pb.SkeletonDefinition, *,
                 history_size: int = 4096, congestion: str = "block", alive_grace_s: float = 2.0) -> None:
        from streamcap.io.zenoh_transport import BodyStreamPublisher  # lazy: a sink loads only its own format (mcap, zenoh)

        self._publisher = BodyStreamPublisher(session, session_id, session_info, skeleton, history_size=history_size,
                                              congestion=congestion, alive_grace_s=alive_grace_s)
        self.keys = self._publisher.keys

    def write(self, result: ProcessedFrame, encoded: EncodedFrame) -> None:
        for skeleton in encoded.skeletons:
            self._publisher.set_skeleton(skeleton)
        self._publisher.publish_frame(encoded.frame_index, encoded.body_bytes)

    def write_stats(self, stats: pb.PipelineStats) -> None:
        self._publisher.publish_stats(stats)

    def close(self) -> None:
        self._publisher.close()


class JsonlSink:
    """3D keypoints per frame as JSON Lines (streamcap.io.jsonl's line format), one line per frame,
    flushed per line so a killed session leaves every finished frame."""

    def __init__(self, path: str | Path) -> None:
        from streamcap.io.jsonl import frame_to_json  # lazy: a sink loads only its own format (mcap, zenoh)

        self._to_json = frame_to_json
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self._file = open(path, "w", encoding="utf-8")

    def write(self, result: ProcessedFrame, encoded: EncodedFrame) -> None:
        people = {p.track_id: p.keypoints3d for p in result.people}
        evidence = {p.track_id: p.keypoint_evidence for p in result.people if p.keypoint_evidence is not None}
        self._file.write(self._to_json(result.frame.index, result.frame.timestamp_ns, people, evidence) + "\n")
        self._file.flush()

    def write_stats(self, stats: pb.PipelineStats) -> None:
        pass

    def close(self) -> None:
        self._file.close()


@dataclass
class _TrackSeries:
    frame_index: list[int] = field(default_factory=list)
    timestamp_ns: list[int] = field(default_factory=list)
    status: list[str] = field(default_factory=list)
    keypoints3d: list[np.ndarray] = field(default_factory=list)
    evidence: list[np.ndarray | None] = field(default_factory=list)
    params: dict[str, list[np.ndarray]] = field(default_factory=dict)


class NpzSink:
    """One `track_<id>.npz` per track in `directory`, written at close: frame_index (T,),
    timestamp_ns (T,), status (T,) str, keypoints3d (T, 135, 4), keypoint_evidence (T, 135) uint8
    (streamcap.keypoints.evidence codes; only when some frame of the track had evidence; frames
    without it hold NPZ_EVIDENCE_UNKNOWN = 255) and each SMPL-X parameter present (T, D) under its
    SMPL-X name (frames without it hold NaN)."""

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self._tracks: dict[int, _TrackSeries] = {}

    def write(self, result: ProcessedFrame, encoded: EncodedFrame) -> None:
        for p in result.people:
            s = self._tracks.setdefault(p.track_id, _TrackSeries())
            s.frame_index.append(result.frame.index)
            s.timestamp_ns.append(result.frame.timestamp_ns)
            s.status.append(p.status.value)
            kp, evidence = keypoints_with_evidence(p.keypoints3d, p.keypoint_evidence, f"track {p.track_id}")
            s.keypoints3d.append(kp.astype(np.float32))
            s.evidence.append(evidence)
            n = len(s.frame_index)
            for name in SMPLX_PARAMS:
                if name in p.params:
                    s.params.setdefault(name, [None] * (n - 1)).append(np.asarray(p.params[name], np.float32).ravel())
            for values in s.params.values():
                if len(values) < n:
                    values.append(None)

    def write_stats(self, stats: pb.PipelineStats) -> None:
        pass

    def close(self) -> None:
        for track_id, s in self._tracks.items():
            arrays = {
                "frame_index": np.asarray(s.frame_index, dtype=np.int64),
                "timestamp_ns": np.asarray(s.timestamp_ns, dtype=np.int64),
                "status": np.asarray(s.status),
                "keypoints3d": np.stack(s.keypoints3d),
            }
            if any(e is not None for e in s.evidence):
                arrays["keypoint_evidence"] = np.stack([e if e is not None else np.full(NUM_KEYPOINTS, NPZ_EVIDENCE_UNKNOWN, np.uint8)
                                                        for e in s.evidence])
            for name, values in s.params.items():
                dim = next(v.size for v in values if v is not None)
                arrays[name] = np.stack([v if v is not None else np.full(dim, np.nan, np.float32) for v in values])
            np.savez(self.directory / f"track_{track_id}.npz", **arrays)


def tracked_people_count(result: ProcessedFrame) -> int:
    return sum(1 for t in result.tracked if track_status_name(t) == "confirmed")
