"""Foxglove `SceneUpdate` messages, so a recording (and the live Foxglove server) opens as a 3D scene.

One `SceneEntity` per person ("person/<track_id>"): a LINE_LIST of the wholebody135 bones whose
two ends are both present; colours are fixed per track id. Entities carry a lifetime of `lifetime_s` so a person that disappears fades out of the view.
Cameras ("camera/<name>"): a frustum (LINE_LIST) and the camera's name, without lifetime.
Meshes ("mesh/<track_id>"): a TRIANGLE_LIST of the fitted body's vertices.
"""

from __future__ import annotations

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive
from google.protobuf.duration_pb2 import Duration
from google.protobuf.timestamp_pb2 import Timestamp

from streamcap.keypoints.evidence import MISSING
from streamcap.keypoints.wholebody135 import FACE, LEFT_HAND, RIGHT_HAND

# OpenPose BODY_25 limbs (pairs of keypoint indices).
BODY_BONES = (
    (1, 8), (1, 2), (2, 3), (3, 4), (1, 5), (5, 6), (6, 7), (8, 9), (9, 10), (10, 11), (8, 12),
    (12, 13), (13, 14), (1, 0), (0, 15), (15, 17), (0, 16), (16, 18), (14, 19), (19, 20), (14, 21),
    (11, 22), (22, 23), (11, 24),
)
# 21-point hand: wrist -> each finger's four joints.
_HAND = tuple((0 if k % 4 == 0 else k, k + 1) for k in range(20))


def _hand_bones(part: slice, wrist: int) -> tuple[tuple[int, int], ...]:
    # the hand's own wrist point hangs off the body wrist so the hand attaches to the arm
    return ((wrist, part.start),) + tuple((part.start + a, part.start + b) for a, b in _HAND)


# face: the jaw contour (0-16) as a polyline
_FACE_BONES = tuple((FACE.start + i, FACE.start + i + 1) for i in range(16))

BONES: np.ndarray = np.array(
    BODY_BONES + _hand_bones(LEFT_HAND, 7) + _hand_bones(RIGHT_HAND, 4) + _FACE_BONES, dtype=np.int64
)

_PALETTE = (
    (0.90, 0.30, 0.24), (0.20, 0.60, 0.86), (0.18, 0.80, 0.44), (0.95, 0.77, 0.06),
    (0.61, 0.35, 0.71), (0.90, 0.49, 0.13), (0.10, 0.74, 0.61), (0.93, 0.44, 0.65),
)


def track_color(track_id: int) -> Color:
    r, g, b = _PALETTE[track_id % len(_PALETTE)]
    return Color(r=r, g=g, b=b, a=1.0)


def _timestamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def skeleton_entity(track_id: int, keypoints3d: np.ndarray, timestamp_ns: int, frame_id: str = "world",
                    lifetime_s: float = 0.5, evidence: np.ndarray | None = None) -> SceneEntity:
    """(135, 4) keypoints (x, y, z, conf) metres -> SceneEntity "person/<track_id>": one LINE_LIST
    over the present keypoints (`indices` pick the bones) — one primitive per person keeps the
    message cheap to build every frame. evidence (135,) codes: present = not MISSING (a body-model
    keypoint has confidence 0 but a position); without it, present = confidence > 0."""
    kp = np.asarray(keypoints3d, dtype=np.float64)
    known = (kp[:, 3] > 0) if evidence is None else (np.asarray(evidence) != MISSING)
    present = known & np.all(np.isfinite(kp[:, :3]), axis=1)
    bones = BONES[present[BONES[:, 0]] & present[BONES[:, 1]]]
    used = np.unique(bones)
    slot = np.full(len(kp), -1, dtype=np.int64)
    slot[used] = np.arange(used.size)
    entity = SceneEntity(timestamp=_timestamp(timestamp_ns), frame_id=frame_id, id=f"person/{track_id}",
                         lifetime=Duration(seconds=int(lifetime_s), nanos=int((lifetime_s % 1) * 1e9)), frame_locked=False)
    line = entity.lines.add(type=LinePrimitive.LINE_LIST, thickness=0.015, scale_invariant=False, color=track_color(track_id))
    line.pose.orientation.w = 1.0
    add = line.points.add
    for x, y, z in kp[used, :3].tolist():
        add(x=x, y=y, z=z)
    line.indices.extend(slot[bones.ravel()].tolist())
    return entity


def skeleton_scene_update(people: list[tuple[int, np.ndarray, np.ndarray | None]], timestamp_ns: int,
                          frame_id: str = "world") -> SceneUpdate:
    """[(track_id, (135, 4) keypoints, (135,) evidence or None)] of one frame -> SceneUpdate with one
    entity per person."""
    return SceneUpdate(entities=[skeleton_entity(t, kp, timestamp_ns, frame_id, evidence=e) for t, kp, e in people])


# frustum lines: apex (0) to each image corner (1..4), then the image rectangle
_FRUSTUM_LINES = (0, 1, 0, 2, 0, 3, 0, 4, 1, 2, 2, 3, 3, 4, 4, 1)


def camera_frusta_scene_update(rig, timestamp_ns: int, depth_m: float = 0.4, frame_id: str = "world") -> SceneUpdate:
    """A Rig (streamcap.cameras.camera.Rig) -> SceneUpdate with one entity "camera/<name>" per
    camera: its centre joined to the image corners seen at depth_m metres (distortion ignored) and
    its name at the centre. No lifetime: a viewer keeps them until the next update replaces them."""
    entities = []
    for cam in rig:
        w, h = cam.size
        corners = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], dtype=np.float64)
        rays = corners @ np.linalg.inv(cam.K).T * depth_m  # camera frame, z = depth_m
        points = np.vstack([cam.center, rays @ cam.R + cam.center])  # x_world = R^T (x_cam - t)
        entity = SceneEntity(timestamp=_timestamp(timestamp_ns), frame_id=frame_id, id=f"camera/{cam.name}", frame_locked=True)
        line = entity.lines.add(type=LinePrimitive.LINE_LIST, thickness=2.0, scale_invariant=True,
                                color=Color(r=0.8, g=0.8, b=0.8, a=1.0))
        line.pose.orientation.w = 1.0
        for x, y, z in points.tolist():
            line.points.add(x=x, y=y, z=z)
        line.indices.extend(_FRUSTUM_LINES)
        text = entity.texts.add(text=cam.name, billboard=True, font_size=12.0, scale_invariant=True,
                                color=Color(r=1.0, g=1.0, b=1.0, a=1.0))
        text.pose.position.x, text.pose.position.y, text.pose.position.z = cam.center.tolist()
        text.pose.orientation.w = 1.0
        entities.append(entity)
    return SceneUpdate(entities=entities)


def _point3_bytes(points: np.ndarray) -> bytes:
    """(N, 3) -> the wire bytes of N `repeated Point3 points = 2` entries (tag, length 27, then
    fields x = 1, y = 2, z = 3 as doubles): a mesh's ten thousand points in one vectorised step,
    where adding them one by one costs ~10 ms."""
    record = np.dtype([("tag", "u1"), ("len", "u1"), ("tx", "u1"), ("x", "<f8"), ("ty", "u1"), ("y", "<f8"),
                       ("tz", "u1"), ("z", "<f8")])
    out = np.empty(len(points), dtype=record)
    out["tag"], out["len"], out["tx"], out["ty"], out["tz"] = 0x12, 27, 0x09, 0x11, 0x19
    out["x"], out["y"], out["z"] = points[:, 0], points[:, 1], points[:, 2]
    return out.tobytes()


class MeshEntities:
    """SceneEntity "mesh/<track_id>" of a body mesh: TRIANGLE_LIST over the model's faces (the
    indices are serialised once; the points per frame)."""

    def __init__(self, faces: np.ndarray) -> None:
        static = TriangleListPrimitive(indices=np.asarray(faces, dtype=np.int64).ravel().tolist())
        static.pose.orientation.w = 1.0
        self._static = static.SerializeToString()

    def entity(self, track_id: int, vertices: np.ndarray, timestamp_ns: int, frame_id: str = "world",
               lifetime_s: float = 0.5) -> SceneEntity:
        entity = SceneEntity(timestamp=_timestamp(timestamp_ns), frame_id=frame_id, id=f"mesh/{track_id}",
                             lifetime=Duration(seconds=int(lifetime_s), nanos=int((lifetime_s % 1) * 1e9)))
        c = track_color(track_id)
        triangles = entity.triangles.add()
        triangles.MergeFromString(self._static + _point3_bytes(np.asarray(vertices, dtype=np.float64)))
        triangles.color.CopyFrom(Color(r=c.r, g=c.g, b=c.b, a=0.6))
        return entity
