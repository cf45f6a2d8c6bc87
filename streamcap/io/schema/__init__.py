"""The streamcap wire schema (protobuf package `streamcap.v1`), generated from streamcap.proto.

Regenerate with `tools/gen_proto.py` after editing the .proto; docs/SCHEMA.md documents it.
"""

from pathlib import Path

from streamcap.io.schema import streamcap_pb2 as pb
from streamcap.io.schema.streamcap_pb2 import (
    Associations,
    BodyFrame,
    BoundingBox,
    Camera,
    CameraRig,
    Detection2D,
    FitQuality,
    FitStatus,
    KeypointEvidence,
    MultiViewFrame,
    PersonAssociation,
    PipelineStats,
    QueueDepth,
    ReasonCount,
    SessionInfo,
    SkeletonDefinition,
    StageLatency,
    StageLatencyStats,
    TrackState,
    UnassignedDetections,
    View,
)

PROTO_PATH = Path(__file__).with_name("streamcap.proto")
PACKAGE = "streamcap.v1"
# Revision of the schema this code writes (SessionInfo/CameraRig/SkeletonDefinition.schema_version).
SCHEMA_VERSION: int = pb.SCHEMA_VERSION_CURRENT

__all__ = [
    "PACKAGE", "PROTO_PATH", "SCHEMA_VERSION", "pb",
    "Associations", "BodyFrame", "BoundingBox", "Camera", "CameraRig", "Detection2D", "FitQuality",
    "FitStatus", "KeypointEvidence", "MultiViewFrame", "PersonAssociation", "PipelineStats", "QueueDepth", "ReasonCount",
    "SessionInfo", "SkeletonDefinition", "StageLatency", "StageLatencyStats", "TrackState",
    "UnassignedDetections", "View",
]
