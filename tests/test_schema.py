"""The wire schema: generated code is fresh, importable, versioned and self-describing."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest
from google.protobuf import descriptor_pb2

from streamcap.io.schema import PACKAGE, PROTO_PATH, SCHEMA_VERSION, pb

REPO = Path(__file__).resolve().parents[1]


def _gen_proto():
    spec = importlib.util.spec_from_file_location("gen_proto", REPO / "tools" / "gen_proto.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_committed_generated_code_is_not_stale(tmp_path):
    pytest.importorskip("grpc_tools", reason="grpcio-tools (test extra) regenerates the schema")
    for fresh in _gen_proto().generate(tmp_path):
        committed = PROTO_PATH.parent / fresh.name
        assert committed.read_bytes() == fresh.read_bytes(), (
            f"{committed} differs from what tools/gen_proto.py generates from {PROTO_PATH.name}: "
            "run `.venv/bin/python tools/gen_proto.py` and commit the result"
        )


def test_committed_descriptor_matches_proto_source(tmp_path):
    # Independent of the protoc version's formatting: the compiled schema itself must match.
    pytest.importorskip("grpc_tools", reason="grpcio-tools (test extra) compiles the schema")
    from grpc_tools import protoc

    out = tmp_path / "schema.pb"
    assert protoc.main(["protoc", f"-I{PROTO_PATH.parent}", f"--descriptor_set_out={out}", str(PROTO_PATH)]) == 0
    compiled = descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes()).file[0]
    for message in compiled.message_type:  # gencode omits the default JSON names
        for field in message.field:
            field.ClearField("json_name")
    committed = descriptor_pb2.FileDescriptorProto.FromString(pb.DESCRIPTOR.serialized_pb)
    assert committed == compiled, "streamcap_pb2.py is stale: run `.venv/bin/python tools/gen_proto.py`"


def test_generated_code_was_made_by_a_protoc_the_runtime_accepts():
    import google.protobuf

    header = (PROTO_PATH.parent / "streamcap_pb2.py").read_text()
    gencode = tuple(int(x) for x in re.search(r"Protobuf Python Version: (\d+)\.(\d+)\.(\d+)", header).groups())
    runtime = tuple(int(x) for x in google.protobuf.__version__.split(".")[:3])
    # protobuf's rule: same major, runtime not older than the gencode.
    assert runtime[0] == gencode[0] and runtime >= gencode, (runtime, gencode)


def test_schema_is_versioned_and_in_its_package():
    assert SCHEMA_VERSION >= 1
    assert pb.DESCRIPTOR.package == PACKAGE == "streamcap.v1"
    assert descriptor_pb2.FileDescriptorProto.FromString(pb.DESCRIPTOR.serialized_pb).syntax == "proto3"
    for name in ("SessionInfo", "CameraRig", "SkeletonDefinition"):
        assert "schema_version" in pb.DESCRIPTOR.message_types_by_name[name].fields_by_name


def test_every_message_a_session_needs_exists():
    expected = {"CameraRig", "MultiViewFrame", "SkeletonDefinition", "BodyFrame", "Associations", "PipelineStats", "SessionInfo"}
    assert expected <= set(pb.DESCRIPTOR.message_types_by_name)


def test_numeric_arrays_are_packed():
    # proto3 packs repeated scalars by default; a stray [packed = false] would bloat every frame.
    from google.protobuf.descriptor import FieldDescriptor

    checked = 0
    for msg in pb.DESCRIPTOR.message_types_by_name.values():
        for f in msg.fields:
            if f.is_repeated and f.type in (FieldDescriptor.TYPE_FLOAT, FieldDescriptor.TYPE_DOUBLE):
                assert f.is_packed, f"{msg.name}.{f.name} is not packed"
                checked += 1
    assert checked >= 20
