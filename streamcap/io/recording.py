"""The streamcap recording format: MCAP files of protobuf messages, written and read one way.

A recording holds zstd-compressed chunks of protobuf messages whose schemas (FileDescriptorSets)
are registered in the file, so generic MCAP tools and Foxglove decode them without streamcap.
Topics and their message types are the constants below. Log times are the session clock in
int64 ns (for per-frame messages: the capture timestamp of the frame, so replay order is capture
order); publish times are the wall clock when the message was written.

Crash safety: the writer cuts a chunk every `chunk_size` bytes of messages or `flush_interval_s`
seconds, and hands each finished chunk (with its message indexes) to the OS at once, so a
process killed at any point leaves a file readable up to its last complete chunk. Such a file has
no summary or footer; `RecordingReader` then streams the complete chunks (`truncated` is True),
and `repair_recording` (CLI `streamcap repair`) copies them into a complete file (summary, chunk
and message indexes, footer) that any MCAP reader opens with its defaults.
"""

from __future__ import annotations

import importlib
import io
import os
import struct
import threading
import time
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import zstandard
from google.protobuf import descriptor_pool, message_factory
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, breakup_chunk
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import MCAP0_MAGIC, CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.schema import build_file_descriptor_set

import streamcap
from streamcap.io.schema import SCHEMA_VERSION, pb

TOPIC_SESSION = "/streamcap/session"
TOPIC_RIG = "/streamcap/rig"
TOPIC_SKELETON = "/streamcap/skeleton"
TOPIC_INPUT_FRAMES = "/streamcap/input/frames"
TOPIC_ASSOCIATIONS = "/streamcap/associations"
TOPIC_BODY = "/streamcap/body"  # every track on one topic; BodyFrame.track_id tells them apart
TOPIC_STATS = "/streamcap/stats"
TOPIC_SCENE = "/streamcap/scene"  # foxglove.SceneUpdate, so the file opens as a 3D scene
TOPIC_CAMERAS = "/streamcap/cameras"  # foxglove.SceneUpdate: the camera frusta, once per file (and live)


def camera_image_topic(camera: str) -> str:
    """The topic of one camera's images (foxglove.CompressedImage, logged at the frame's capture time)."""
    return f"/streamcap/camera/{camera}/image"


# The message type each streamcap topic carries; write() refuses anything else on these topics.
TOPIC_TYPES: dict[str, str] = {
    TOPIC_SESSION: "streamcap.v1.SessionInfo",
    TOPIC_RIG: "streamcap.v1.CameraRig",
    TOPIC_SKELETON: "streamcap.v1.SkeletonDefinition",
    TOPIC_INPUT_FRAMES: "streamcap.v1.MultiViewFrame",
    TOPIC_ASSOCIATIONS: "streamcap.v1.Associations",
    TOPIC_BODY: "streamcap.v1.BodyFrame",
    TOPIC_STATS: "streamcap.v1.PipelineStats",
    TOPIC_SCENE: "foxglove.SceneUpdate",
    TOPIC_CAMERAS: "foxglove.SceneUpdate",
}

PROFILE = ""  # no MCAP well-known profile: plain protobuf channels
METADATA_NAME = "streamcap"
DEFAULT_CHUNK_SIZE = 256 * 1024
DEFAULT_FLUSH_INTERVAL_S = 1.0
_RECORD_OVERHEAD = 31  # bytes of a Message record around its data (opcode, length, header fields)


class RecordingError(ValueError):
    """A recording that cannot be read as a streamcap MCAP file (the message names the file)."""


class RecordingWriter:
    """Write a streamcap recording: `with RecordingWriter(path, session_info) as rec: rec.write(...)`.

    session_info (streamcap.v1.SessionInfo) is written first on TOPIC_SESSION and its rig on
    TOPIC_RIG, both at log time session_info.start_time_ns, and flushed at once. chunk_size: bytes
    of message data per zstd chunk; flush_interval_s: a chunk is also cut when this much wall time
    has passed since the last one (checked on write), so a slow live session still reaches disk.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        session_info: pb.SessionInfo,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        compression: str = "zstd",
    ):
        if not isinstance(session_info, pb.SessionInfo):
            raise TypeError(f"RecordingWriter({path}): session_info must be a streamcap.v1.SessionInfo, got {type(session_info).__name__}")
        if chunk_size <= 0:
            raise ValueError(f"RecordingWriter({path}): chunk_size must be positive, got {chunk_size}")
        compressions = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in compressions:
            raise ValueError(f"RecordingWriter({path}): compression must be one of {list(compressions)}, got {compression!r}")
        self.path = Path(path)
        self.chunk_size = int(chunk_size)
        self.flush_interval_s = float(flush_interval_s)
        self._file = open(self.path, "wb")
        # Chunks are cut in write(), never by the mcap writer on its own, so that
        # every chunk boundary is also a point where the file is complete on disk.
        self._mcap = McapWriter(self._file, chunk_size=2**62, compression=compressions[compression])
        self._mcap.start(profile=PROFILE, library=f"streamcap {streamcap.__version__}")
        self._mcap.add_metadata(METADATA_NAME, {
            "session_id": session_info.session_id,
            "schema_version": str(SCHEMA_VERSION),
            "streamcap_version": streamcap.__version__,
        })
        self._lock = threading.Lock()
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._sequence: Counter[int] = Counter()
        self._pending_bytes = 0
        self._pending_messages = 0
        self._last_flush = time.monotonic()
        self.messages_written = 0
        self.messages_flushed = 0  # messages in chunks that are complete in the file
        self.chunks_flushed = 0
        self._closed = False
        self.session_info = session_info
        self.write(TOPIC_SESSION, session_info, session_info.start_time_ns)
        self.write(TOPIC_RIG, session_info.rig, session_info.start_time_ns)
        self.flush()

    def write(self, topic: str, message: Any, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Append one protobuf message on `topic` (a TOPIC_* constant or any other topic name)."""
        type_name = type(message).DESCRIPTOR.full_name
        expected = TOPIC_TYPES.get(topic)
        if expected is not None and type_name != expected:
            raise TypeError(f"RecordingWriter({self.path}): topic {topic} carries {expected}, got {type_name}")
        if not 0 <= int(log_time_ns) < 2**63:
            raise ValueError(f"RecordingWriter({self.path}): topic {topic}: log time {log_time_ns} ns: expected 0 <= t < 2**63")
        data = message.SerializeToString()
        with self._lock:
            if self._closed:
                raise ValueError(f"RecordingWriter({self.path}): write after close")
            channel_id = self._channel(topic, type(message))
            self._sequence[channel_id] += 1
            self._mcap.add_message(
                channel_id=channel_id,
                log_time=int(log_time_ns),
                data=data,
                publish_time=time.time_ns() if publish_time_ns is None else int(publish_time_ns),
                sequence=self._sequence[channel_id],
            )
            self.messages_written += 1
            self._pending_messages += 1
            self._pending_bytes += len(data) + _RECORD_OVERHEAD
            if self._pending_bytes >= self.chunk_size or time.monotonic() - self._last_flush >= self.flush_interval_s:
                self._flush_locked()

    @property
    def bytes_written(self) -> int:
        """The file's size so far plus the message bytes in the chunk in progress (uncompressed)."""
        with self._lock:
            return self._file.tell() + self._pending_bytes

    def _channel(self, topic: str, message_class: type) -> int:
        type_name = message_class.DESCRIPTOR.full_name
        known = self._channels.get(topic)
        if known is not None:
            if known[1] != type_name:
                raise TypeError(f"RecordingWriter({self.path}): topic {topic} already carries {known[1]}, got {type_name}")
            return known[0]
        schema_id = self._schema_ids.get(type_name)
        if schema_id is None:
            fds = build_file_descriptor_set(message_class)
            schema_id = self._mcap.register_schema(name=type_name, encoding=SchemaEncoding.Protobuf, data=fds.SerializeToString())
            self._schema_ids[type_name] = schema_id
        channel_id = self._mcap.register_channel(topic=topic, message_encoding=MessageEncoding.Protobuf, schema_id=schema_id)
        self._channels[topic] = (channel_id, type_name)
        return channel_id

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS (no fsync)."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def _flush_locked(self) -> None:
        if self._pending_messages:
            self.chunks_flushed += 1
        self._mcap.flush()
        self.messages_flushed = self.messages_written
        self._pending_bytes = self._pending_messages = 0
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write the last chunk, the indexes and the summary; close the file. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._mcap.finish()
                self.messages_flushed = self.messages_written
            finally:
                self._file.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RecordedMessage(NamedTuple):
    topic: str
    log_time_ns: int
    publish_time_ns: int
    message: Any  # the decoded protobuf message


@dataclass(frozen=True)
class RecordingSummary:
    """What a recording holds. topics: {topic: message type}; message_counts: {topic: count};
    start_ns/end_ns: log time range (0, 0 when empty); truncated: no summary/footer (recovered by
    streaming complete chunks); recovery_note: where and why streaming stopped."""

    path: Path
    topics: dict[str, str]
    message_counts: dict[str, int]
    start_ns: int
    end_ns: int
    chunk_count: int
    truncated: bool
    recovery_note: str = ""

    @property
    def message_count(self) -> int:
        return sum(self.message_counts.values())


class _Decoders:
    """Schema -> decode function: streamcap's and foxglove's generated classes where known (so
    messages are the usual Python types), else a class built from the file's descriptor set."""

    def __init__(self) -> None:
        self._generic = DecoderFactory()
        self._by_schema: dict[int, Any] = {}

    def decoder(self, schema: Schema | None, channel: Channel):
        if schema is None or channel.message_encoding != MessageEncoding.Protobuf or schema.encoding != SchemaEncoding.Protobuf:
            return None
        found = self._by_schema.get(schema.id)
        if found is None:
            cls = _generated_class(schema.name)
            if cls is not None:
                found = cls.FromString
            else:
                found = self._generic.decoder_for(channel.message_encoding, schema)
            self._by_schema[schema.id] = found
        return found


def _generated_class(type_name: str):
    if type_name.startswith("foxglove."):  # foxglove_schemas_protobuf registers on import
        try:
            importlib.import_module(f"foxglove_schemas_protobuf.{type_name.split('.', 1)[1]}_pb2")
        except ImportError:
            return None
    try:
        return message_factory.GetMessageClass(descriptor_pool.Default().FindMessageTypeByName(type_name))
    except KeyError:
        return None


class RecordingReader:
    """Read a streamcap recording: decoded messages in log-time order, by topic, from a time.

    A complete file is read through its index (seeking is cheap). A truncated file (writer killed:
    no summary/footer) is streamed once: every complete, CRC-valid chunk is recovered (its messages
    are then held in memory) and reading stops at the first incomplete record
    (`summary().recovery_note` says where).
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"recording not found: {self.path}")
        self._file = open(self.path, "rb")
        self._decoders = _Decoders()
        self._seeking: SeekingReader | None = None
        self._scan: _StreamScan | None = None
        try:
            reader = SeekingReader(self._file, validate_crcs=True)
        except (McapError, struct.error) as e:
            self._file.close()
            raise RecordingError(f"{self.path}: not an MCAP file ({e})") from e
        try:
            self._file.seek(-len(MCAP0_MAGIC), os.SEEK_END)
            if self._file.read() == MCAP0_MAGIC and reader.get_summary() is not None:
                self._seeking = reader
        except (McapError, struct.error, ValueError, OSError):
            pass  # no readable footer/summary: the writer did not finish
        self.truncated = self._seeking is None

    def messages(
        self,
        topics: str | Iterable[str] | None = None,
        starting_at: int | None = None,
        ending_before: int | None = None,
    ) -> Iterator[RecordedMessage]:
        """Decoded messages with starting_at <= log_time_ns < ending_before, in log-time order."""
        if isinstance(topics, str):
            topics = [topics]
        topics = None if topics is None else set(topics)
        if self._seeking is not None:
            records = self._seeking.iter_messages(topics=topics, starting_at=starting_at, ending_before=ending_before, log_time_order=True)
        else:
            records = self._stream_scan().messages(topics, starting_at, ending_before)
        for schema, channel, message in records:
            decode = self._decoders.decoder(schema, channel)
            if decode is None:
                raise RecordingError(f"{self.path}: topic {channel.topic} is not protobuf-encoded ({channel.message_encoding!r})")
            try:
                decoded = decode(message.data)
            except DecodeError as e:
                raise RecordingError(f"{self.path}: topic {channel.topic} message at {message.log_time} ns does not decode as {schema.name}: {e}") from e
            yield RecordedMessage(channel.topic, message.log_time, message.publish_time, decoded)

    __iter__ = messages

    def summary(self) -> RecordingSummary:
        """Topics, per-topic counts, log time range, chunk count, and whether the file was truncated."""
        if self._seeking is None:
            return self._stream_scan().summary(self.path)
        s = self._seeking.get_summary()
        schema_names = {sid: sch.name for sid, sch in s.schemas.items()}
        topics = {ch.topic: schema_names.get(ch.schema_id, "") for ch in s.channels.values()}
        stats = s.statistics
        counts = {ch.topic: stats.channel_message_counts.get(cid, 0) for cid, ch in s.channels.items()} if stats else {}
        return RecordingSummary(
            path=self.path,
            topics=topics,
            message_counts=counts,
            start_ns=stats.message_start_time if stats else 0,
            end_ns=stats.message_end_time if stats else 0,
            chunk_count=len(s.chunk_indexes),
            truncated=False,
        )

    def session_info(self) -> pb.SessionInfo:
        """The recording's SessionInfo (the first message on TOPIC_SESSION)."""
        for m in self.messages(TOPIC_SESSION):
            return m.message
        raise RecordingError(f"{self.path}: no {TOPIC_SESSION} message (not a streamcap recording?)")

    def _stream_scan(self) -> _StreamScan:
        if self._scan is None:
            self._scan = _StreamScan(self.path)
        return self._scan

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> RecordingReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _StreamScan:
    """One streaming pass over a file without a usable summary: the complete chunks' messages.

    Records are length-prefixed, so a record is taken only when all its bytes are in the file;
    a chunk is taken only when its CRC matches. Reading stops at the first record that fails.
    """

    def __init__(self, path: Path):
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.records: list[Message] = []
        self.metadata: list[Metadata] = []
        self.chunk_count = 0
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            if f.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
                raise RecordingError(f"{path}: not an MCAP file (bad magic)")
            self.note = f"file ends after a complete record at byte {size} (no footer)"
            while True:
                offset = f.tell()
                head = f.read(9)
                if not head:
                    break
                body = f.read(struct.unpack("<Q", head[1:])[0]) if len(head) == 9 else b""
                if len(head) < 9 or len(body) < struct.unpack("<Q", head[1:])[0]:
                    self.note = f"record at byte {offset} is cut off by the end of the file ({size} bytes): recovered up to it"
                    break
                try:
                    if self._take_record(head[0], body):
                        self.note = "complete file (footer present) without a summary"
                        break
                except (McapError, CRCValidationError, struct.error, ValueError, UnicodeDecodeError, zstandard.ZstdError) as e:
                    self.note = f"record at byte {offset} is corrupt ({type(e).__name__}: {e}): recovered up to it"
                    break
        self.records.sort(key=lambda m: m.log_time)  # stable: file order among equal times

    def _take_record(self, opcode: int, body: bytes) -> bool:
        """Parse one top-level record; True at the footer."""
        stream = ReadDataStream(io.BytesIO(body))
        if opcode == Opcode.CHUNK:
            # breakup_chunk checks the uncompressed CRC: a torn chunk is dropped whole
            self._take(breakup_chunk(Chunk.read(stream), validate_crc=True))
            self.chunk_count += 1
        elif opcode == Opcode.SCHEMA:
            self._take([Schema.read(stream)])
        elif opcode == Opcode.CHANNEL:
            self._take([Channel.read(stream)])
        elif opcode == Opcode.MESSAGE:
            self._take([Message.read(stream, len(body))])
        elif opcode == Opcode.METADATA:
            self.metadata.append(Metadata.read(stream))
        return opcode == Opcode.FOOTER

    def _take(self, records: Iterable[Any]) -> None:
        for r in records:
            if isinstance(r, Schema):
                self.schemas[r.id] = r
            elif isinstance(r, Channel):
                self.channels[r.id] = r
            elif isinstance(r, Message) and r.channel_id in self.channels:
                self.records.append(r)

    def messages(self, topics: set[str] | None, starting_at: int | None, ending_before: int | None):
        for m in self.records:
            channel = self.channels[m.channel_id]
            if topics is not None and channel.topic not in topics:
                continue
            if (starting_at is not None and m.log_time < starting_at) or (ending_before is not None and m.log_time >= ending_before):
                continue
            yield self.schemas.get(channel.schema_id), channel, m

    def summary(self, path: Path) -> RecordingSummary:
        counts = Counter(self.channels[m.channel_id].topic for m in self.records)
        return RecordingSummary(
            path=path,
            topics={ch.topic: self.schemas[ch.schema_id].name if ch.schema_id in self.schemas else "" for ch in self.channels.values()},
            message_counts={ch.topic: counts.get(ch.topic, 0) for ch in self.channels.values()},
            start_ns=self.records[0].log_time if self.records else 0,
            end_ns=self.records[-1].log_time if self.records else 0,
            chunk_count=self.chunk_count,
            truncated=True,
            recovery_note=self.note,
        )


_SIZE_UNITS = {"B": 1, "KB": 10**3, "MB": 10**6, "GB": 10**9, "KIB": 2**10, "MIB": 2**20, "GIB": 2**30}
_DURATION_UNITS = {"S": 1, "MIN": 60, "H": 3600}


def parse_split(text: str) -> tuple[int | None, int | None]:
    """A recording rotation limit, "1GB" / "500MB" (bytes) or "10min" / "30s" / "1h" (capture time)
    -> (max bytes, max duration ns), one of them None; ("", None) -> (None, None)."""
    spec = str(text or "").strip().upper().replace(" ", "")
    if not spec:
        return None, None
    number = spec.rstrip("ABCDEFGHIJKLMNOPQRSTUVWXYZ")
    unit = spec[len(number):]
    try:
        value = float(number)
    except ValueError:
        value = -1.0
    if value > 0 and unit in _SIZE_UNITS:
        return int(value * _SIZE_UNITS[unit]), None
    if value > 0 and unit in _DURATION_UNITS:
        return None, int(value * _DURATION_UNITS[unit] * 1e9)
    raise ValueError(f"recording split {text!r}: expected a size (e.g. 1GB, 500MB) or a duration of capture time "
                     f"(e.g. 10min, 30s, 1h)")


def repair_recording(path: str | os.PathLike, out: str | os.PathLike, compression: str = "zstd") -> RecordingSummary:
    """Copy every message that `RecordingReader` recovers from `path` (a recording whose writer was
    killed: complete chunks, no summary) into `out`, a complete MCAP file with summary, indexes and
    footer; the messages' bytes, log/publish times and sequence numbers are kept. Returns the
    summary of `out`. `path` itself is not changed; `out` must be another file."""
    path, out = Path(path), Path(out)
    if out.resolve() == path.resolve():
        raise ValueError(f"repair {path}: the output must be another file than the input")
    scan = _StreamScan(path)
    compressions = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
    tmp = out.with_name(out.name + ".partial")
    with open(tmp, "wb") as f:
        writer = McapWriter(f, chunk_size=DEFAULT_CHUNK_SIZE, compression=compressions[compression])
        writer.start(profile=PROFILE, library=f"streamcap {streamcap.__version__} (repair)")
        for m in scan.metadata:
            writer.add_metadata(m.name, dict(m.metadata))
        schema_ids = {sid: writer.register_schema(name=sch.name, encoding=sch.encoding, data=sch.data)
                      for sid, sch in scan.schemas.items()}
        channel_ids = {cid: writer.register_channel(topic=ch.topic, message_encoding=ch.message_encoding,
                                                    schema_id=schema_ids.get(ch.schema_id, 0), metadata=dict(ch.metadata))
                       for cid, ch in scan.channels.items()}
        for m in scan.records:
            writer.add_message(channel_id=channel_ids[m.channel_id], log_time=m.log_time, data=m.data,
                               publish_time=m.publish_time, sequence=m.sequence)
        writer.finish()
    os.replace(tmp, out)
    with RecordingReader(out) as reader:
        return reader.summary()


__all__ = [
    "DEFAULT_CHUNK_SIZE", "DEFAULT_FLUSH_INTERVAL_S", "RecordedMessage", "RecordingError", "RecordingReader",
    "RecordingSummary", "RecordingWriter", "TOPIC_ASSOCIATIONS", "TOPIC_BODY", "TOPIC_INPUT_FRAMES", "TOPIC_RIG",
    "TOPIC_CAMERAS", "TOPIC_SCENE", "TOPIC_SESSION", "TOPIC_SKELETON", "TOPIC_STATS", "TOPIC_TYPES", "camera_image_topic", "parse_split", "repair_recording",
]
