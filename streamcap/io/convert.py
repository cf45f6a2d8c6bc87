"""Pure conversions between streamcap's in-memory types / numpy arrays and the wire schema.

Every `*_from_proto` validates array lengths and fails with a ValueError naming the message, the
field and what was expected (`where` prefixes the message, e.g. a file name and topic). Arrays on
the wire are float32 (keypoints, body parameters) or float64 (calibration); shapes are those of
streamcap/io/schema/streamcap.proto.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

import streamcap
from streamcap.body.skeleton import JOINT_NAMES, PARENTS
from streamcap.cameras.camera import Camera, Rig
from streamcap.frames import Detection2D, MultiViewFrame
from streamcap.io.schema import SCHEMA_VERSION, pb
from streamcap.keypoints import evidence as kp_evidence
from streamcap.keypoints.wholebody135 import NAMES as KEYPOINT_NAMES
from streamcap.keypoints.wholebody135 import NUM_KEYPOINTS
from streamcap.results import FitStatus, PersonFit

KEYPOINT_LAYOUT = "wholebody135"
# The SMPL-X joint count of streamcap.body.skeleton, which is imported only where joint names or
# parents are needed: importing streamcap.body loads torch, which a client or a replay must not need.
NUM_JOINTS = 55

# BodyFrame array fields: name -> shape of the array returned by body_frame_arrays (None = any
# length). SMPL-X parameters keep the flat shapes of SMPL-X files (body_pose (63,), ...).
BODY_FRAME_ARRAYS: dict[str, tuple[int, ...] | None] = {
    "global_orient": (3,),
    "body_pose": (63,),
    "left_hand_pose": (45,),
    "right_hand_pose": (45,),
    "jaw_pose": (3,),
    "leye_pose": (3,),
    "reye_pose": (3,),
    "betas": None,
    "expression": None,
    "transl": (3,),
    "keypoints3d": (NUM_KEYPOINTS, 4),
    "local_rotations": (NUM_JOINTS, 4),
    "root_translation": (3,),
}

FIT_STATUS = {
    "fitted": pb.FIT_STATUS_FITTED,
    "predicted": pb.FIT_STATUS_PREDICTED,
    "rolled_back": pb.FIT_STATUS_ROLLED_BACK,
    "triangulated": pb.FIT_STATUS_TRIANGULATED,
    "inconsistent": pb.FIT_STATUS_INCONSISTENT,
    "single_view": pb.FIT_STATUS_SINGLE_VIEW,
}
TRACK_STATE = {
    "tentative": pb.TRACK_STATE_TENTATIVE,
    "confirmed": pb.TRACK_STATE_CONFIRMED,
    "lost": pb.TRACK_STATE_LOST,
}


def _prefix(where: str) -> str:
    return f"{where}: " if where else ""


def _array(values: Iterable[float], shape: tuple[int, ...] | None, field: str, where: str, dtype=np.float32) -> np.ndarray:
    """Packed repeated field -> numpy array of `shape` (None: 1-D of any length), or ValueError."""
    a = np.asarray(values, dtype=dtype)
    if shape is None:
        return a
    expected = math.prod(shape)  # np.prod costs more than the conversion (called per detection)
    if a.size != expected:
        dims = "×".join(map(str, shape))
        raise ValueError(f"{_prefix(where)}{field}: expected {expected} values ({dims}), got {a.size}")
    return a.reshape(shape)


def _flat(value: Any, shape: tuple[int, ...] | None, field: str) -> np.ndarray:
    """Array-like (numpy, torch CPU tensor, list) -> flat float array, checking its size."""
    a = np.asarray(value, dtype=np.float64).ravel()
    if shape is not None and a.size != math.prod(shape):  # math.prod: np.prod costs more than the check (per field)
        dims = "×".join(map(str, shape))
        raise ValueError(f"{field}: expected {math.prod(shape)} values ({dims}), got shape {np.shape(value)}")
    return a


# ---------------------------------------------------------------------------------------------
# Cameras


def camera_to_proto(camera: Camera) -> pb.Camera:
    """Camera -> streamcap.v1.Camera (float64, row-major)."""
    return pb.Camera(
        name=camera.name,
        k=camera.K.ravel().tolist(),
        dist=camera.dist.ravel().tolist(),
        r=camera.R.ravel().tolist(),
        t=camera.t.ravel().tolist(),
        width=camera.size[0],
        height=camera.size[1],
    )


def camera_from_proto(msg: pb.Camera, where: str = "") -> Camera:
    """streamcap.v1.Camera -> Camera."""
    here = f"{_prefix(where)}Camera {msg.name!r}"
    if not msg.name:
        raise ValueError(f"{here}.name: expected a non-empty camera name")
    dist = _array(msg.dist, None, "dist", here, np.float64)
    if dist.size > 5:
        raise ValueError(f"{here}.dist: expected at most 5 values (k1, k2, p1, p2, k3), got {dist.size}")
    if msg.width <= 0 or msg.height <= 0:
        raise ValueError(f"{here}.width/height: expected a positive image size, got {msg.width}×{msg.height}")
    return Camera(
        name=msg.name,
        K=_array(msg.k, (3, 3), "k", here, np.float64),
        dist=dist,
        R=_array(msg.r, (3, 3), "r", here, np.float64),
        t=_array(msg.t, (3,), "t", here, np.float64),
        size=(msg.width, msg.height),
    )


def rig_to_proto(rig: Rig) -> pb.CameraRig:
    """Rig -> streamcap.v1.CameraRig (rig order kept)."""
    return pb.CameraRig(schema_version=SCHEMA_VERSION, cameras=[camera_to_proto(c) for c in rig])


def rig_from_proto(msg: pb.CameraRig, where: str = "") -> Rig:
    """streamcap.v1.CameraRig -> Rig."""
    if not msg.cameras:
        raise ValueError(f"{_prefix(where)}CameraRig.cameras: expected at least one camera, got none")
    return Rig(tuple(camera_from_proto(c, where) for c in msg.cameras))


# ---------------------------------------------------------------------------------------------
# 2D detections


def detection_to_proto(det: Detection2D) -> pb.Detection2D:
    """Detection2D -> streamcap.v1.Detection2D (keypoints as float32)."""
    msg = pb.Detection2D(keypoints=det.keypoints.ravel().tolist(), source_index=det.source_index)
    if det.bbox is not None:
        x0, y0, x1, y1 = np.asarray(det.bbox, dtype=np.float64).ravel()[:4]
        msg.bbox.CopyFrom(pb.BoundingBox(x0=x0, y0=y0, x1=x1, y1=y1))
    if det.descriptor is not None:
        msg.descriptor.extend(np.asarray(det.descriptor, dtype=np.float32).ravel().tolist())
    return msg


def detection_from_proto(msg: pb.Detection2D, where: str = "") -> Detection2D:
    """streamcap.v1.Detection2D -> Detection2D (keypoints float64, descriptor float32)."""
    kp = _array(msg.keypoints, (NUM_KEYPOINTS, 3), "Detection2D.keypoints", where).astype(np.float64)
    bbox = None
    if msg.HasField("bbox"):
        bbox = np.array([msg.bbox.x0, msg.bbox.y0, msg.bbox.x1, msg.bbox.y1], dtype=np.float64)
    descriptor = np.asarray(msg.descriptor, dtype=np.float32) if len(msg.descriptor) else None
    try:
        return Detection2D(keypoints=kp, bbox=bbox, descriptor=descriptor, source_index=msg.source_index)
    except ValueError as e:  # Detection2D checks values; say where the message came from
        raise ValueError(f"{_prefix(where)}{e}") from None


def frame_to_proto(frame: MultiViewFrame) -> pb.MultiViewFrame:
    """MultiViewFrame -> streamcap.v1.MultiViewFrame (views in the frame's order; images are not carried)."""
    if frame.index < 0:
        raise ValueError(f"MultiViewFrame.index: expected a non-negative frame index, got {frame.index}")
    return pb.MultiViewFrame(
        frame_index=frame.index,
        timestamp_ns=int(frame.timestamp_ns),
        views=[pb.View(camera=name, detections=[detection_to_proto(d) for d in dets]) for name, dets in frame.views.items()],
        rejected=list(frame.rejected),
    )


def frame_from_proto(msg: pb.MultiViewFrame, where: str = "") -> MultiViewFrame:
    """streamcap.v1.MultiViewFrame -> MultiViewFrame (images None)."""
    views: dict[str, list[Detection2D]] = {}
    for v, view in enumerate(msg.views):
        here = f"{_prefix(where)}MultiViewFrame {msg.frame_index} views[{v}] ({view.camera!r})"
        if view.camera in views:
            raise ValueError(f"{here}.camera: camera appears twice in one frame")
        views[view.camera] = [detection_from_proto(d, f"{here}.detections[{i}]") for i, d in enumerate(view.detections)]
    return MultiViewFrame(index=msg.frame_index, timestamp_ns=msg.timestamp_ns, views=views, rejected=list(msg.rejected))


# ---------------------------------------------------------------------------------------------
# Skeleton


def rest_offsets_from_joints(joints: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """(J, 3) rest joint positions, (J,) parents (-1 root) -> (J, 3) offsets from each joint's parent (root: its position)."""
    joints = np.asarray(joints, dtype=np.float64)
    parents = np.asarray(parents)
    offsets = joints.copy()
    child = parents >= 0
    offsets[child] = joints[child] - joints[parents[child]]
    return offsets


def skeleton_to_proto(
    model_name: str,
    rest_joints: np.ndarray,
    *,
    betas: np.ndarray | None = None,
    num_betas: int | None = None,
    num_expression: int = 0,
    keypoint_valid: np.ndarray | None = None,
    track_id: int | None = None,
    revision: int = 0,
) -> pb.SkeletonDefinition:
    """Model name + (55, 3) rest joint positions (model frame, metres, for `betas`) -> SkeletonDefinition.

    Joint names/parents come from streamcap.body.skeleton, keypoint names from wholebody135.
    track_id None: the model template (betas zero). num_betas defaults to len(betas).
    """
    rest_joints = np.asarray(rest_joints, dtype=np.float64)
    if rest_joints.shape != (NUM_JOINTS, 3):
        raise ValueError(f"SkeletonDefinition rest_joints: expected shape ({NUM_JOINTS}, 3), got {rest_joints.shape}")
    betas_flat = np.zeros(0) if betas is None else _flat(betas, None, "SkeletonDefinition betas")
    valid = np.ones(NUM_KEYPOINTS, dtype=bool) if keypoint_valid is None else np.asarray(keypoint_valid, dtype=bool).ravel()
    if valid.size != NUM_KEYPOINTS:
        raise ValueError(f"SkeletonDefinition keypoint_valid: expected {NUM_KEYPOINTS} values, got {valid.size}")
    msg = pb.SkeletonDefinition(
        schema_version=SCHEMA_VERSION,
        model_name=model_name,
        joint_names=list(JOINT_NAMES),
        parents=PARENTS.tolist(),
        rest_offsets=rest_offsets_from_joints(rest_joints, PARENTS).ravel().tolist(),
        keypoint_names=list(KEYPOINT_NAMES),
        keypoint_layout=KEYPOINT_LAYOUT,
        revision=revision,
        betas=betas_flat.tolist(),
        num_betas=betas_flat.size if num_betas is None else num_betas,
        num_expression=num_expression,
        keypoint_valid=valid.tolist(),
    )
    if track_id is not None:
        msg.track_id = track_id
    return msg


def skeleton_arrays(msg: pb.SkeletonDefinition, where: str = "") -> dict[str, Any]:
    """SkeletonDefinition -> dict: joint_names (tuple), parents (J,) int64, rest_offsets (J, 3),
    rest_joints (J, 3) (offsets accumulated down the tree), keypoint_names, keypoint_valid (135,) bool,
    betas (S,), track_id (int or None), revision, model_name, num_betas, num_expression."""
    here = f"{_prefix(where)}SkeletonDefinition"
    joint_names = tuple(msg.joint_names)
    J = len(joint_names)
    parents = np.asarray(msg.parents, dtype=np.int64)
    if J == 0 or parents.size != J:
        raise ValueError(f"{here}.parents: expected one parent per joint name ({J}), got {parents.size}")
    if np.any(parents >= np.arange(J)) or parents[0] != -1:
        raise ValueError(f"{here}.parents: expected -1 for the root and each parent listed before its child, got {parents.tolist()}")
    offsets = _array(msg.rest_offsets, (J, 3), "SkeletonDefinition.rest_offsets", where, np.float64)
    rest_joints = offsets.copy()
    for j in range(1, J):  # parents precede children, so one pass accumulates the chain
        rest_joints[j] += rest_joints[parents[j]]
    valid = np.asarray(msg.keypoint_valid, dtype=bool)
    if valid.size not in (0, len(msg.keypoint_names)):
        raise ValueError(f"{here}.keypoint_valid: expected {len(msg.keypoint_names)} values, got {valid.size}")
    return {
        "model_name": msg.model_name,
        "joint_names": joint_names,
        "parents": parents,
        "rest_offsets": offsets,
        "rest_joints": rest_joints,
        "keypoint_names": tuple(msg.keypoint_names),
        "keypoint_valid": valid if valid.size else np.ones(len(msg.keypoint_names), dtype=bool),
        "betas": np.asarray(msg.betas, dtype=np.float32),
        "track_id": msg.track_id if msg.HasField("track_id") else None,
        "revision": msg.revision,
        "num_betas": msg.num_betas,
        "num_expression": msg.num_expression,
    }


# ---------------------------------------------------------------------------------------------
# Keypoint evidence (streamcap.keypoints.evidence; docs/CONVENTIONS.md "Keypoint evidence and confidence")


def evidence_array(value: Any, field: str = "keypoint_evidence", where: str = "") -> np.ndarray | None:
    """None -> None; 135 evidence codes (array-like or bytes) -> (135,) uint8; ValueError naming
    `field` on a wrong length or a code other than MISSING 0, MODEL 1, PREDICTED 2, MEASURED 3, SINGLE_VIEW 4."""
    if value is None:
        return None
    if isinstance(value, (bytes, bytearray, memoryview)):
        a = np.frombuffer(bytes(value), dtype=np.uint8)
    else:
        raw = np.asarray(value)
        if raw.dtype.kind not in "biu" or (raw.size and (raw.min() < 0 or raw.max() > 255)):
            raise ValueError(f"{_prefix(where)}{field}: expected integer evidence codes 0..{len(kp_evidence.NAMES) - 1}, got {raw.dtype} values")
        a = raw.astype(np.uint8).ravel()
    if a.size != NUM_KEYPOINTS:
        raise ValueError(f"{_prefix(where)}{field}: expected {NUM_KEYPOINTS} evidence codes (one per keypoint), got {a.size}")
    bad = np.flatnonzero(a >= len(kp_evidence.NAMES))
    if bad.size:
        raise ValueError(f"{_prefix(where)}{field}[{bad[0]}]: expected an evidence code 0..{len(kp_evidence.NAMES) - 1} "
                         f"({', '.join(kp_evidence.NAMES)}), got {a[bad[0]]}")
    return a.copy()


def keypoints_with_evidence(keypoints3d: Any, evidence: Any, where: str = "") -> tuple[np.ndarray, np.ndarray | None]:
    """(135, 4) keypoints + evidence (or None) -> (keypoints float64 copy, (135,) uint8 or None),
    made to agree the way every output writes them: a keypoint without a finite position is
    MISSING (xyz NaN); MISSING and MODEL keypoints have confidence 0; a non-finite confidence is 0.
    Evidence None (the producer does not say): the keypoints are returned as they are."""
    kp = np.array(keypoints3d, dtype=np.float64)
    if kp.shape != (NUM_KEYPOINTS, 4):
        raise ValueError(f"{_prefix(where)}keypoints3d: expected shape ({NUM_KEYPOINTS}, 4), got {kp.shape}")
    ev = evidence_array(evidence, "keypoint_evidence", where)
    if ev is None:
        return kp, None
    ev[~np.isfinite(kp[:, :3]).all(axis=1)] = kp_evidence.MISSING
    kp[ev == kp_evidence.MISSING, :3] = np.nan
    kp[(ev <= kp_evidence.MODEL) | ~np.isfinite(kp[:, 3]), 3] = 0.0
    return kp, ev


# ---------------------------------------------------------------------------------------------
# Body frames


def body_frame_to_proto(
    *,
    track_id: int,
    frame_index: int,
    timestamp_ns: int,
    session_id: str = "",
    quality: pb.FitQuality | Mapping[str, Any] | None = None,
    latency_ns: Mapping[str, int] | None = None,
    skeleton_revision: int = 0,
    track_state: str | int | None = None,
    keypoint_evidence: Any = None,
    **arrays: Any,
) -> pb.BodyFrame:
    """Keyword arrays (names of BODY_FRAME_ARRAYS; numpy, CPU torch or lists; any shape with the
    right number of values, e.g. body_pose (63,) or (21, 3)) -> BodyFrame. Omitted arrays stay empty.

    quality: a FitQuality or a dict of its fields (`status` may be "fitted", "predicted",
    "rolled_back", "triangulated", "inconsistent"); latency_ns: {stage: duration_ns} in pipeline
    order; track_state: "tentative" | "confirmed" | "lost" or the enum value; keypoint_evidence:
    (135,) codes of streamcap.keypoints.evidence (None: left empty, "unknown"). Values are written
    as given (`keypoints_with_evidence` makes keypoints and evidence agree; the engine's sinks call it).
    """
    unknown = set(arrays) - set(BODY_FRAME_ARRAYS)
    if unknown:
        raise ValueError(f"BodyFrame: unknown array field(s) {sorted(unknown)}; expected some of {list(BODY_FRAME_ARRAYS)}")
    msg = pb.BodyFrame(
        session_id=session_id,
        track_id=track_id,
        frame_index=frame_index,
        timestamp_ns=int(timestamp_ns),
        skeleton_revision=skeleton_revision,
    )
    for name, value in arrays.items():
        if value is not None:
            getattr(msg, name).extend(_flat(value, BODY_FRAME_ARRAYS[name], f"BodyFrame.{name}").tolist())
    if quality is not None:
        if isinstance(quality, pb.FitQuality):
            msg.quality.CopyFrom(quality)
        else:
            q = dict(quality)
            if isinstance(q.get("status"), str):
                q["status"] = _enum(FIT_STATUS, q["status"], "FitQuality.status")
            msg.quality.CopyFrom(pb.FitQuality(**q))
    if latency_ns:
        msg.latency.extend(pb.StageLatency(stage=s, duration_ns=int(d)) for s, d in latency_ns.items())
    if track_state is not None:
        msg.track_state = _enum(TRACK_STATE, track_state, "BodyFrame.track_state") if isinstance(track_state, str) else track_state
    ev = evidence_array(keypoint_evidence, "BodyFrame.keypoint_evidence")
    if ev is not None:
        msg.keypoint_evidence = ev.tobytes()
    return msg


def _enum(table: Mapping[str, int], name: str, field: str) -> int:
    try:
        return table[name]
    except KeyError:
        raise ValueError(f"{field}: expected one of {list(table)}, got {name!r}") from None


def body_frame_arrays(msg: pb.BodyFrame, where: str = "") -> dict[str, Any]:
    """BodyFrame -> dict of the present array fields as float32 arrays shaped as BODY_FRAME_ARRAYS
    (keypoints3d (135, 4), local_rotations (55, 4), body_pose (63,), ...), plus track_id,
    frame_index, timestamp_ns, session_id, skeleton_revision, status (lower-case name),
    latency_ns ({stage: ns}); keypoint_evidence (135,) uint8 codes when the frame carries them.
    Empty (absent) array fields and an empty keypoint_evidence are left out."""
    here = f"{_prefix(where)}BodyFrame track {msg.track_id} frame {msg.frame_index}"
    out: dict[str, Any] = {
        "session_id": msg.session_id,
        "track_id": msg.track_id,
        "frame_index": msg.frame_index,
        "timestamp_ns": msg.timestamp_ns,
        "skeleton_revision": msg.skeleton_revision,
        "status": pb.FitStatus.Name(msg.quality.status).removeprefix("FIT_STATUS_").lower(),
        "latency_ns": {s.stage: s.duration_ns for s in msg.latency},
    }
    for name, shape in BODY_FRAME_ARRAYS.items():
        values = getattr(msg, name)
        if len(values):
            out[name] = _array(values, shape, name, here)
    if msg.keypoint_evidence:
        out["keypoint_evidence"] = evidence_array(msg.keypoint_evidence, "keypoint_evidence", here)
    return out


def person_fit_from_body_frame(msg: pb.BodyFrame, where: str = ""):
    """BodyFrame -> streamcap.results.PersonFit (replay, tests): keypoints3d (135, 4) float64
    with NaN xyz where the keypoint is missing (evidence MISSING; without evidence, confidence
    <= 0, the pre-evidence convention), status, SMPL-X params, local_rotations, joints3d (only the
    root, from root_translation; (55, 3) with NaN elsewhere), quality fields and keypoint_evidence.
    detections and rest_joints are not carried by a BodyFrame and stay empty."""

    a = body_frame_arrays(msg, where)
    here = f"{_prefix(where)}BodyFrame track {msg.track_id} frame {msg.frame_index}"
    kp = a.get("keypoints3d")
    kp = np.full((NUM_KEYPOINTS, 4), np.nan) if kp is None else kp.astype(np.float64)
    ev = a.get("keypoint_evidence")
    if ev is None:
        kp[~(kp[:, 3] > 0), :3] = np.nan
        kp[~(kp[:, 3] > 0), 3] = 0.0
    else:
        kp, ev = keypoints_with_evidence(kp, ev, here)
    try:
        status = FitStatus(a["status"])
    except ValueError:
        raise ValueError(f"{here}: quality.status: expected one of {[s.value for s in FitStatus]}, got {a['status']!r}") from None
    joints3d = None
    if "root_translation" in a:
        joints3d = np.full((NUM_JOINTS, 3), np.nan)
        joints3d[0] = a["root_translation"]
    q = msg.quality
    quality = {"reprojection_body_px": q.reprojection_body_px, "reprojection_hands_px": q.reprojection_hands_px,
               "reprojection_face_px": q.reprojection_face_px, "views_used": q.views_used,
               "iterations": q.iterations, "converged": q.converged}
    params = {k: a[k] for k in BODY_FRAME_ARRAYS if k in a and k not in ("keypoints3d", "local_rotations", "root_translation")}
    return PersonFit(track_id=msg.track_id, keypoints3d=kp, status=status, params=params,
                     local_rotations=a.get("local_rotations"), joints3d=joints3d, quality=quality, keypoint_evidence=ev)


# ---------------------------------------------------------------------------------------------
# Associations, statistics, session


def associations_to_proto(
    frame_index: int,
    timestamp_ns: int,
    cameras: Sequence[str],
    people: Mapping[int, Mapping[str, int]],
    unassigned: Mapping[str, Iterable[int]] | None = None,
) -> pb.Associations:
    """{track_id: {camera: detection index}} (+ {camera: [unassigned indices]}) -> Associations."""
    cameras = list(cameras)
    col = {c: i for i, c in enumerate(cameras)}
    msg = pb.Associations(frame_index=frame_index, timestamp_ns=int(timestamp_ns), cameras=cameras)
    for track_id, owned in people.items():
        idx = [-1] * len(cameras)
        for cam, det in owned.items():
            if cam not in col:
                raise ValueError(f"Associations frame {frame_index}: track {track_id} owns a detection in unknown camera {cam!r}; cameras are {cameras}")
            idx[col[cam]] = int(det)
        msg.people.add(track_id=track_id, detection_index=idx)
    for cam, dets in (unassigned or {}).items():
        msg.unassigned.add(camera=cam, detection_index=[int(d) for d in dets])
    return msg


def associations_from_proto(msg: pb.Associations, where: str = "") -> tuple[dict[int, dict[str, int]], dict[str, list[int]]]:
    """Associations -> ({track_id: {camera: detection index}}, {camera: [unassigned indices]})."""
    cameras = list(msg.cameras)
    people: dict[int, dict[str, int]] = {}
    for person in msg.people:
        if len(person.detection_index) != len(cameras):
            raise ValueError(
                f"{_prefix(where)}Associations frame {msg.frame_index} track {person.track_id}.detection_index: "
                f"expected {len(cameras)} values (one per camera), got {len(person.detection_index)}"
            )
        people[person.track_id] = {c: i for c, i in zip(cameras, person.detection_index) if i >= 0}
    return people, {u.camera: list(u.detection_index) for u in msg.unassigned}


def pipeline_stats_to_proto(
    *,
    timestamp_ns: int,
    frames_in: int,
    frames_processed: int,
    dropped_by_reason: Mapping[str, int] | None = None,
    rejected_by_reason: Mapping[str, int] | None = None,
    queues: Mapping[str, tuple[int, int]] | None = None,
    latency_samples_ns: Mapping[str, Sequence[int]] | None = None,
    window_ns: int = 0,
    tracked_people: int = 0,
    frames_per_second: float = 0.0,
    session_id: str = "",
) -> pb.PipelineStats:
    """Counters, {queue: (depth, capacity)} and {stage: latency samples ns} -> PipelineStats
    (frames_dropped = sum of dropped_by_reason; p50/p99/max from the samples)."""
    dropped = dict(dropped_by_reason or {})
    msg = pb.PipelineStats(
        session_id=session_id,
        timestamp_ns=int(timestamp_ns),
        frames_in=frames_in,
        frames_processed=frames_processed,
        frames_dropped=sum(dropped.values()),
        dropped_by_reason=[pb.ReasonCount(reason=r, count=n) for r, n in dropped.items()],
        rejected_by_reason=[pb.ReasonCount(reason=r, count=n) for r, n in (rejected_by_reason or {}).items()],
        queues=[pb.QueueDepth(queue=q, depth=d, capacity=c) for q, (d, c) in (queues or {}).items()],
        window_ns=int(window_ns),
        tracked_people=tracked_people,
        frames_per_second=frames_per_second,
    )
    for stage, samples in (latency_samples_ns or {}).items():
        s = np.asarray(samples, dtype=np.float64)
        if s.size == 0:
            continue
        p50, p99 = np.percentile(s, [50, 99])
        msg.latency.add(stage=stage, p50_ns=round(p50), p99_ns=round(p99), max_ns=int(s.max()), samples=s.size)
    return msg


def session_info_to_proto(
    session_id: str,
    start_time_ns: int,
    rig: Rig,
    *,
    body_model: str = "default",
    config: Mapping[str, Any] | None = None,
    source: str = "",
    world_up: Sequence[float] | None = None,
) -> pb.SessionInfo:
    """Session description -> SessionInfo (schema and streamcap versions filled in; config as JSON)."""
    return pb.SessionInfo(
        schema_version=SCHEMA_VERSION,
        session_id=session_id,
        start_time_ns=int(start_time_ns),
        streamcap_version=streamcap.__version__,
        rig=rig_to_proto(rig),
        body_model=body_model,
        config_json=json.dumps(config or {}, sort_keys=True, default=str),
        source=source,
        world_up=[] if world_up is None else _flat(world_up, (3,), "SessionInfo.world_up").tolist(),
        keypoint_layout=KEYPOINT_LAYOUT,
    )
