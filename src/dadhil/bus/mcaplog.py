"""MCAP bus logs: the ``.mcap`` log format of python-can, in channels Foxglove opens as they are.

What it is for
    :class:`McapWriter` and :class:`McapReader` are a python-can log format
    plugin (entry points ``can.io.message_writer`` / ``can.io.message_reader``,
    key ``.mcap``), so python-can's own tools record, replay and convert MCAP
    unchanged: ``python -m can.logger -i unixcan -c bench0 -f run.mcap``,
    ``python -m can.player ... run.mcap``, ``python -m can.logconvert run.mcap
    run.blf``, ``can.Logger("run.mcap")``, ``can.LogReader("run.mcap")``.
    The file is meant to be opened by any MCAP reader without dadhil's code.

Channels (topics, schemas, encodings)
    ``/can/<channel>/frames``
        Every classic frame (data, remote, error), ROS 2 ``can_msgs/msg/Frame``
        (schema encoding ``ros2msg`` with the full concatenated definition,
        message encoding ``cdr``): ``header`` (``stamp`` = the frame's
        timestamp, ``frame_id``, below), ``id``, ``is_rtr``, ``is_extended``,
        ``is_error``, ``dlc``, ``data`` (8 bytes, zero-padded).
    ``/can/<channel>/fd_frames``
        CAN FD frames, ``ros2_socketcan_msgs/msg/FdFrame``: ``header``, ``id``,
        ``is_extended``, ``is_error``, ``len``, ``data`` (``uint8[<=64]``).
    ``/can/<channel>/<MESSAGE>``
        One topic per DBC message seen (``ENC_POS``, ...), JSON with a
        ``jsonschema`` schema: ``e2e`` (``ok`` or the rejection reason: ``dlc``,
        ``crc``, ``stale``, ``counter_jump``, ``value``), ``e2e_detail`` for a
        rejected frame, the alive ``Counter`` (absent when the length is wrong),
        and every value signal by its DBC name (physical units; a rejected frame
        carries no values: its bytes are in the raw frame). Decoded with
        :mod:`dadhil.protocol.codec`, one fresh E2E receiver per bus channel, as a
        receiving node would.
    Anything else through :meth:`McapWriter.write_json` (the controller's
    internals, ``/dadhil/controller``), key-value metadata records
    (:meth:`McapWriter.write_metadata`) and attachments (:meth:`McapWriter.attach`).
    The writer itself adds a ``recorder`` metadata record (versions, options,
    the DBC's SHA-256) and attaches the DBC it decodes with.

    ``<channel>`` is python-can's channel (``bench0``, ``vcan0``, ``0``; ``none``
    for a message without one) with every character outside
    ``[A-Za-z0-9_.-]`` replaced by ``_``; the exact value is in the MCAP
    channel's metadata (``can_channel``, ``can_channel_type``). A frame's flags
    that ROS messages lack go into ``header.frame_id``: the channel name, then
    ``tx`` for a frame this host sent (python-can ``is_rx=False``) and, on FD
    frames, ``brs`` and ``esi``, separated by spaces (``"bench0"``,
    ``"bench0 tx"``, ``"vcan0 brs"``).

Time
    A python-can timestamp (float seconds) becomes an integer of nanoseconds
    (:func:`ns_from_timestamp`, exact to the nanosecond: no rounding through a
    float product), used as the MCAP ``log_time`` and ``publish_time`` and as
    the ROS ``header.stamp``. Reading it back (:func:`timestamp_from_ns`) gives
    the same float for any timestamp from ``2**23`` s (1970-04-08) on, where
    floats are more than 1 ns apart, and the nearest float to the nanosecond
    before that (a monotonic clock); :meth:`McapReader.frames` also yields the
    integer.

The engine and crash safety
    Messages are collected in memory and written as zstd (or lz4) compressed
    chunks with their message indexes, a chunk index, statistics and the
    repeated schemas and channels in the summary on :meth:`~McapWriter.stop`
    (:class:`McapFile`: the MCAP records come from the ``mcap`` package, the
    per-frame ``Message`` record is one ``struct.pack`` with its CDR payload, see
    ``tools/bench_record.py`` for why). A chunk is finished when it reaches
    ``chunk_size`` bytes, and a timer thread finishes the open chunk every
    ``flush_interval_s`` (default 50 ms) and hands it to the operating system,
    so a frame is in the file at most 50 ms after it was written (later only
    if the host stalls the process): ``kill -9`` of a recorder loses at most
    the frames of the last 100 ms, and :func:`scan` (``dadhil log recover``)
    reads every complete chunk of such a file. A crash of the host itself can
    lose what the kernel had not written yet (no ``fsync``).

Limits
    No appending to an existing file. A classic frame with more than 8 data
    bytes, a timestamp before 1970 or after 2038 (ROS ``int32`` seconds) and a
    JSON record with NaN are refused with :class:`McapLogError`. The writer
    takes frames from several threads (a :class:`can.Notifier` on several
    buses; one lock, also taken by its timer); a reader is for one thread.
    Message indexes cost 16 uncompressed bytes per message, more than a
    compressed frame (about 17 bytes), so they are off by default: the chunk
    indexes stay (with their time ranges), and readers read a chunk to find a
    topic's messages (the ``mcap`` package from 1.6, Foxglove's ``@mcap/core``
    since 2025, the Go and Rust readers). ``message_index=True`` writes them,
    for faster topic queries in long files.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import io
import json
import logging
import os
import platform
import re
import stat
import struct
import threading
import time
import zlib
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any, BinaryIO

import can
from can.io.generic import BinaryIOMessageReader, BinaryIOMessageWriter
from can.typechecking import StringPathLike
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Header,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import breakup_chunk

from dadhil.errors import DadhilError
from dadhil.files import read_text
from dadhil.protocol.codec import Codec, Receiver
from dadhil.protocol.dbc import MessageSpec, default_dbc_path
from dadhil.protocol.errors import (
    CounterJumpError,
    CrcError,
    DlcError,
    FrameError,
    SignalValueError,
    StaleCounterError,
)

__all__ = [
    "DEFAULT_CHUNK_SIZE",
    "DEFAULT_COMPRESSION_LEVEL",
    "DEFAULT_FLUSH_INTERVAL_S",
    "E2E_REASONS",
    "FD_FRAME_SCHEMA",
    "FD_FRAME_SCHEMA_NAME",
    "FRAME_SCHEMA",
    "FRAME_SCHEMA_NAME",
    "MAGIC",
    "McapFile",
    "McapLogError",
    "McapReader",
    "McapScan",
    "McapWriter",
    "decoded_topic",
    "fd_frames_topic",
    "frame_record_packer",
    "frames_topic",
    "message_json_schema",
    "ns_from_timestamp",
    "open_log",
    "scan",
    "timestamp_from_ns",
    "topic_segment",
]

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
DEFAULT_CHUNK_SIZE = 1024 * 1024
"""Uncompressed bytes after which a chunk is finished (the timer finishes it earlier)."""
DEFAULT_COMPRESSION_LEVEL = 6
"""zstd level: the speed and size measured by ``tools/bench_record.py`` (3: 5 % larger
files, 20 % faster; 9: 8 % smaller, 15 % slower)."""
DEFAULT_FLUSH_INTERVAL_S = 0.05
"""A chunk is finished at most this long after it started (half the 100 ms loss budget)."""
MAX_RECORD_BYTES = 1 << 30
"""Largest record :func:`scan` reads (a larger length is taken as corruption)."""

E2E_REASONS = ("ok", "dlc", "crc", "stale", "counter_jump", "value")
"""The ``e2e`` values of a decoded record (the codec's rejection reasons)."""

_NS = 1_000_000_000
_INT32_MAX = 2**31 - 1
_OP_MESSAGE = int(Opcode.MESSAGE)
_CDR_LE = b"\x00\x01\x00\x00"  # encapsulation: plain CDR, little-endian, no options
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start, end, uncompressed size, crc
_FOOTER_SIZE = 1 + 8 + 8 + 8 + 4
_SEPARATOR = "=" * 80


class McapLogError(DadhilError, ValueError):
    """An MCAP bus log cannot be written or read (names the file and the reason)."""


# --------------------------------------------------------------------------- time


def ns_from_timestamp(timestamp: float) -> int:
    """Integer nanoseconds of a python-can timestamp (float seconds), rounded to the nearest.

    ``timestamp - int(timestamp)`` is exact for any float >= 0, so only the
    fraction is multiplied: the product ``timestamp * 1e9`` would already have
    lost up to 128 ns at today's epoch times.
    """
    s = int(timestamp)
    return s * _NS + round((timestamp - s) * 1e9)


def timestamp_from_ns(ns: int) -> float:
    """The float seconds nearest to ``ns`` nanoseconds (integer true division rounds once)."""
    return ns / _NS


# --------------------------------------------------------------------------- schemas

FRAME_SCHEMA_NAME = "can_msgs/msg/Frame"
FD_FRAME_SCHEMA_NAME = "ros2_socketcan_msgs/msg/FdFrame"

_HEADER_MSG = "builtin_interfaces/Time stamp\nstring frame_id\n"
_TIME_MSG = "int32 sec\nuint32 nanosec\n"


def _ros2_schema(definition: str) -> bytes:
    """The ROS 2 concatenated message definition: the type, then each dependency once."""
    parts = [definition]
    for name, text in (("std_msgs/Header", _HEADER_MSG), ("builtin_interfaces/Time", _TIME_MSG)):
        parts.append(f"{_SEPARATOR}\nMSG: {name}\n{text}")
    return "\n".join(parts).encode()


FRAME_SCHEMA = _ros2_schema(
    "std_msgs/Header header\nuint32 id\nbool is_rtr\nbool is_extended\nbool is_error\n"
    "uint8 dlc\nuint8[8] data\n"
)
"""``can_msgs/msg/Frame`` (ros-industrial ``ros_canopen``), with its dependencies."""
FD_FRAME_SCHEMA = _ros2_schema(
    "std_msgs/Header header\nuint32 id\nbool is_extended\nbool is_error\nuint8 len\n"
    "uint8[<=64] data\n"
)
"""``ros2_socketcan_msgs/msg/FdFrame`` (autowarefoundation ``ros2_socketcan``)."""

_TOPIC_SAFE = re.compile(r"[^A-Za-z0-9_.-]")


def topic_segment(channel: object) -> str:
    """The topic path segment of a python-can channel (``None`` -> ``none``)."""
    if channel is None:
        return "none"
    return _TOPIC_SAFE.sub("_", str(channel)) or "_"


def frames_topic(segment: str) -> str:
    return f"/can/{segment}/frames"


def fd_frames_topic(segment: str) -> str:
    return f"/can/{segment}/fd_frames"


def decoded_topic(segment: str, message_name: str) -> str:
    return f"/can/{segment}/{message_name}"


def _channel_metadata(channel: object) -> dict[str, str]:
    kind = "none" if channel is None else "int" if isinstance(channel, int) else "str"
    return {"can_channel": "" if channel is None else str(channel), "can_channel_type": kind}


_Channel = str | int | None


def _channel_from_metadata(metadata: Mapping[str, str]) -> _Channel:
    kind = metadata.get("can_channel_type", "none")  # another writer's file: no channel
    text = metadata.get("can_channel", "")
    if kind == "none":
        return None
    if kind == "int":
        with contextlib.suppress(ValueError):
            return int(text)
    return text


def _frame_id(channel: object, tx: bool, brs: bool = False, esi: bool = False) -> bytes:
    words = ["" if channel is None else str(channel)]
    words += [w for w, on in (("tx", tx), ("brs", brs), ("esi", esi)) if on]
    return " ".join(words).strip().encode()


# --------------------------------------------------------------------------- MCAP file


def _compressor(compression: str, level: int) -> Callable[[bytes], bytes]:
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdCompressor(level=level).compress
    if compression == "lz4":
        import lz4.frame

        def lz4_compress(data: bytes) -> bytes:
            return bytes(lz4.frame.compress(data))

        return lz4_compress
    if compression == "":
        return bytes
    raise McapLogError(f"compression {compression!r}: expected zstd, lz4 or none")


_Stream = BinaryIO | io.BufferedIOBase


class McapFile:
    """A chunked, indexed MCAP writer on a binary stream, with a fast path for messages.

    The records other than ``Message`` and ``MessageIndex`` are the ``mcap``
    package's own. Schemas, channels, metadata and attachments are written to
    the data section at once (before the chunk that is being collected);
    messages are collected and written as one chunk by :meth:`flush`, when the
    chunk reaches ``chunk_size`` bytes, and by :meth:`finish`, which writes
    the summary (schemas, channels, statistics, chunk, metadata and attachment
    indexes, summary offsets) and the footer. Not thread-safe.
    """

    def __init__(
        self,
        stream: _Stream,
        *,
        compression: str = "zstd",
        compression_level: int = DEFAULT_COMPRESSION_LEVEL,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        message_index: bool = True,
        profile: str = "",
        library: str = "",
    ) -> None:
        self._stream = stream
        self._compression = "" if compression == "none" else compression
        self._compress = _compressor(self._compression, compression_level)
        self._compression_name = self._compression.encode()
        self._chunk_size = chunk_size
        self._message_index = message_index
        self._pos = 0
        self._crc = 0
        self._buf: list[bytes] = []
        self._size = 0
        self._indexes: dict[int, list[int]] = {}  # channel -> [log_time, offset, ...] this chunk
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._counts: dict[int, int] = {}
        self._message_count = 0
        self._start_time: int | None = None
        self._end_time = 0
        self._finished = False
        self._write(MAGIC)
        self._write_record(Header(profile=profile, library=library or _library()))

    # ------------------------------------------------------------ plumbing

    def _write(self, data: bytes) -> None:
        self._stream.write(data)
        self._pos += len(data)
        self._crc = zlib.crc32(data, self._crc)

    def _write_record(self, record: Any) -> int:
        builder = RecordBuilder()
        record.write(builder)
        data = builder.end()
        offset = self._pos
        self._write(data)
        return offset

    @property
    def bytes_written(self) -> int:
        """Bytes handed to the stream so far (the open chunk not included)."""
        return self._pos

    @property
    def pending(self) -> int:
        """Uncompressed bytes of the chunk being collected."""
        return self._size

    @property
    def message_count(self) -> int:
        return self._message_count + sum(len(v) for v in self._indexes.values()) // 2

    # ------------------------------------------------------------ records

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._write_record(schema)
        return schema.id

    def add_channel(
        self,
        topic: str,
        message_encoding: str,
        schema_id: int,
        metadata: Mapping[str, str] | None = None,
    ) -> int:
        if len(self._channels) >= 0xFFFF:
            raise McapLogError("more than 65535 MCAP channels")
        channel = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata or {}),
        )
        self._channels.append(channel)
        self._write_record(channel)
        self._indexes[channel.id] = []
        return channel.id

    def index(self, channel_id: int) -> list[int]:
        """The message index list of a channel, for :meth:`append` (the fast path)."""
        return self._indexes[channel_id]

    def append(self, index: list[int], log_time: int, record: bytes) -> None:
        """Add one packed ``Message`` record (opcode and length included) to the chunk.

        ``index`` is :meth:`index` of the record's channel. The caller packs the
        record, usually with one ``struct`` call for the record and its payload.
        """
        index.append(log_time)
        index.append(self._size)
        self._buf.append(record)
        self._size += len(record)
        if self._size >= self._chunk_size:
            self.flush(stream=False)

    def add_message(
        self,
        channel_id: int,
        log_time: int,
        data: bytes,
        *,
        publish_time: int | None = None,
        sequence: int = 0,
    ) -> None:
        """Add one message (the general path: any payload)."""
        head = _MESSAGE_HEAD.pack(
            _OP_MESSAGE,
            22 + len(data),
            channel_id,
            sequence,
            log_time,
            log_time if publish_time is None else publish_time,
        )
        self.append(self._indexes[channel_id], log_time, head + data)

    def add_metadata(self, name: str, metadata: Mapping[str, str]) -> None:
        record = Metadata(name=name, metadata=dict(metadata))
        start = self._pos
        self._write_record(record)
        self._metadata_indexes.append(
            MetadataIndex(offset=start, length=self._pos - start, name=name)
        )

    def add_attachment(
        self, name: str, media_type: str, data: bytes, *, log_time: int, create_time: int = 0
    ) -> None:
        record = Attachment(
            create_time=create_time, log_time=log_time, name=name, media_type=media_type, data=data
        )
        start = self._pos
        self._write_record(record)
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=start,
                length=self._pos - start,
                create_time=create_time,
                log_time=log_time,
                data_size=len(data),
                name=name,
                media_type=media_type,
            )
        )

    # ------------------------------------------------------------ chunks

    def flush(self, *, stream: bool = True) -> None:
        """Finish the chunk being collected (if any) and, with ``stream``, flush the stream."""
        if self._buf:
            self._finish_chunk()
        if stream:
            self._stream.flush()

    def _finish_chunk(self) -> None:
        data = b"".join(self._buf)
        self._buf.clear()
        self._size = 0
        active = [(cid, idx) for cid, idx in self._indexes.items() if idx]
        start = min(min(idx[0::2]) for _, idx in active)
        end = max(max(idx[0::2]) for _, idx in active)
        compressed = self._compress(data)
        name = self._compression_name
        length = 8 + 8 + 8 + 4 + 4 + len(name) + 8 + len(compressed)
        chunk_start = self._pos
        head = _CHUNK_HEAD.pack(Opcode.CHUNK, length, start, end, len(data), zlib.crc32(data))
        self._write(head + struct.pack("<I", len(name)) + name + struct.pack("<Q", len(compressed)))
        self._write(compressed)
        chunk_length = self._pos - chunk_start
        offsets: dict[int, int] = {}
        index_start = self._pos
        for cid, idx in active:
            n = len(idx)
            if self._message_index:
                offsets[cid] = self._pos
                self._write(
                    struct.pack(f"<BQHI{n}Q", Opcode.MESSAGE_INDEX, 6 + 8 * n, cid, 8 * n, *idx)
                )
            self._counts[cid] = self._counts.get(cid, 0) + n // 2
            self._message_count += n // 2
            idx.clear()
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=start,
                message_end_time=end,
                chunk_start_offset=chunk_start,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=self._pos - index_start,
                compression=self._compression,
                compressed_size=len(compressed),
                uncompressed_size=len(data),
            )
        )
        self._start_time = start if self._start_time is None else min(self._start_time, start)
        self._end_time = max(self._end_time, end)

    # ------------------------------------------------------------ end

    def finish(self) -> None:
        """Write the last chunk, the summary and the footer, and flush (the stream stays open)."""
        if self._finished:
            return
        self._finished = True
        self.flush(stream=False)
        self._write_record(DataEnd(data_section_crc=self._crc))
        summary_start = self._pos
        builder = RecordBuilder()
        offsets: list[SummaryOffset] = []
        stats = Statistics(
            message_count=self._message_count,
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=len(self._attachment_indexes),
            metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._start_time or 0,
            message_end_time=self._end_time,
            channel_message_counts=dict(self._counts),
        )
        groups: list[tuple[Opcode, list[Any]]] = [
            (Opcode.SCHEMA, list(self._schemas)),
            (Opcode.CHANNEL, list(self._channels)),
            (Opcode.STATISTICS, [stats]),
            (Opcode.CHUNK_INDEX, list(self._chunk_indexes)),
            (Opcode.ATTACHMENT_INDEX, list(self._attachment_indexes)),
            (Opcode.METADATA_INDEX, list(self._metadata_indexes)),
        ]
        for opcode, records in groups:
            if not records:
                continue
            group_start = builder.count
            for record in records:
                record.write(builder)
            offsets.append(
                SummaryOffset(
                    group_opcode=opcode,
                    group_start=summary_start + group_start,
                    group_length=builder.count - group_start,
                )
            )
        summary_offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        footer_head = struct.pack(
            "<BQQQ", Opcode.FOOTER, _FOOTER_SIZE - 9, summary_start, summary_offset_start
        )
        summary_crc = zlib.crc32(footer_head, zlib.crc32(summary))
        self._write(summary + footer_head + struct.pack("<I", summary_crc) + MAGIC)
        self._stream.flush()


def _library() -> str:
    return f"dadhil.bus.mcaplog {_version('dadhil')}"


def _version(package: str) -> str:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


# --------------------------------------------------------------------------- decoded records

_REASON = {
    DlcError: "dlc",
    CrcError: "crc",
    StaleCounterError: "stale",
    CounterJumpError: "counter_jump",
    SignalValueError: "value",
}


def _signal_schema(spec: MessageSpec, name: str) -> dict[str, Any]:
    sig = spec.signals[name]
    words = [sig.unit] if sig.unit else []
    if sig.choices:
        words.append(", ".join(f"{k}={v}" for k, v in sorted(sig.choices.items())))
    if sig.comment:
        words.append(sig.comment)
    out: dict[str, Any] = {
        "type": "integer" if sig.is_identity else "number",
        "minimum": sig.minimum,
        "maximum": sig.maximum,
    }
    if words:
        out["description"] = "; ".join(words)
    return out


def message_json_schema(spec: MessageSpec) -> dict[str, Any]:
    """The JSON schema of the decoded records of one DBC message."""
    props: dict[str, Any] = {
        "e2e": {
            "type": "string",
            "enum": list(E2E_REASONS),
            "description": "end-to-end check: ok, or why the frame was rejected",
        },
        "e2e_detail": {"type": "string", "description": "the rejection, in words"},
        "Counter": {"type": "integer", "minimum": 0, "maximum": (1 << spec.counter.length) - 1},
    }
    for name in spec.fields:
        props[name] = _signal_schema(spec, name)
    schema: dict[str, Any] = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"{spec.name} (ID 0x{spec.frame_id:03X})",
        "type": "object",
        "properties": props,
        "required": ["e2e"],
    }
    if spec.comment:
        schema["description"] = spec.comment
    return schema


class _Decoded:
    """One decoded topic: its channel, its message index and its record template."""

    def __init__(self, cid: int, index: list[int], spec: MessageSpec, counter: Any) -> None:
        self.cid = cid
        self.index = index
        self.counter = counter
        self.length = spec.length
        # Only DBC names reach the template; the values are ints and finite floats,
        # whose str() is valid JSON.
        keys = ["Counter", *spec.fields]
        body = ",".join(json.dumps(k).replace("%", "%%") + ":%s" for k in keys)
        self.template = '{"e2e":"ok",' + body + "}"


class _Bus:
    """What the writer keeps per python-can channel."""

    def __init__(self, channel: object, segment: str) -> None:
        self.channel = channel
        self.segment = segment
        self.frames_cid = 0
        self.frames_index: list[int] = []
        self.rx_pack: Callable[..., bytes] | None = None
        self.tx_pack: Callable[..., bytes] | None = None
        self.fd_cid = 0
        self.fd_index: list[int] = []
        self.fd_structs: dict[tuple[bytes, int], struct.Struct] = {}
        self.receiver: Receiver | None = None
        self.decoded: dict[str, _Decoded] = {}


def _frame_cdr_format(n: int) -> str:
    """``struct`` format of a ``can_msgs/msg/Frame`` CDR payload whose frame_id has ``n`` bytes
    with its NUL: encapsulation, stamp, frame_id, then the body 4-aligned (CDR strings
    count their NUL; the body starts after the string length at offset 8)."""
    return f"4siII{n}s{-n % 4}xI???B8s"


def frame_record_packer(cid: int, frame_id: bytes) -> Callable[..., bytes]:
    """``pack(ns, sec, nsec, msg)``: the whole ``Message`` record of a classic frame.

    The MCAP record (opcode, length, channel ``cid``, sequence 0, log and
    publish time ``ns``) and its ``can_msgs/msg/Frame`` CDR payload (stamp
    ``sec``/``nsec``, ``frame_id``) in one ``struct`` call: what
    :meth:`McapWriter.on_message_received` appends with :meth:`McapFile.append`.
    """
    n = len(frame_id) + 1
    s = struct.Struct(f"<BQHIQQ{_frame_cdr_format(n)}")
    length = s.size - 9
    pack = s.pack

    def pack_frame(ns: int, sec: int, nsec: int, msg: can.Message) -> bytes:
        return pack(
            _OP_MESSAGE,
            length,
            cid,
            0,
            ns,
            ns,
            _CDR_LE,
            sec,
            nsec,
            n,
            frame_id,
            msg.arbitration_id,
            msg.is_remote_frame,
            msg.is_extended_id,
            msg.is_error_frame,
            msg.dlc,
            msg.data,
        )

    return pack_frame


def _fd_struct(frame_id: bytes, size: int) -> struct.Struct:
    n = len(frame_id) + 1
    pad = -n % 4
    # id at a 4-aligned offset, 3 one-byte fields, 1 byte to align the sequence length
    return struct.Struct(f"<BQHIQQ4siII{n}s{pad}xI??BxI{size}s")


# --------------------------------------------------------------------------- writer


class McapWriter(BinaryIOMessageWriter):
    """python-can writer of ``.mcap`` bus logs (module docstring: channels, time, crash safety).

    Args:
        file: a path, or a binary file opened for writing.
        append: must be False (python-can passes it; MCAP files are not appended to).
        dbc: the DBC to decode with (default: the packaged ``dadhil.dbc``).
        decode: write the decoded signal topics (default True).
        compression: ``zstd`` (default), ``lz4`` or ``none``.
        compression_level: zstd level, 1..22 (default :data:`DEFAULT_COMPRESSION_LEVEL`).
        chunk_size: uncompressed bytes after which a chunk is finished.
        flush_interval_s: period of the timer that finishes the open chunk: a frame is
            in the file at most this long after it was written (default 50 ms; 0: no
            timer, chunks end at ``chunk_size`` and :meth:`flush` only).
        message_index: write message indexes (default False: 16 uncompressed bytes per
            frame, more than the compressed frame itself; readers find a topic's
            messages by reading the chunks instead).

    Every option can be given to ``python -m can.logger`` as ``--name=value``.
    Raises :class:`McapLogError` for an unknown or invalid option and
    :class:`~dadhil.errors.ConfigError` for a DBC that cannot be read.
    """

    def __init__(
        self,
        file: StringPathLike | BinaryIO,
        append: bool = False,
        *,
        dbc: StringPathLike | None = None,
        decode: bool = True,
        compression: str = "zstd",
        compression_level: int = DEFAULT_COMPRESSION_LEVEL,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        message_index: bool = False,
        **kwargs: Any,
    ) -> None:
        if kwargs:
            allowed = "dbc, decode, compression, compression_level, chunk_size, "
            allowed += "flush_interval_s, message_index"
            raise McapLogError(
                f".mcap writer: unknown option(s) {', '.join(sorted(kwargs))} (allowed: {allowed})"
            )
        if append:
            raise McapLogError(".mcap writer: cannot append to an MCAP file; write a new one")
        _check_options(decode, compression, compression_level, chunk_size, flush_interval_s)
        codec, dbc_path, dbc_bytes = None, None, b""
        if decode or dbc is not None:
            dbc_path = Path(dbc) if dbc is not None else default_dbc_path()
            text = read_text(dbc_path, "CAN database", encoding="cp1252")
            codec = Codec.from_string(text, source=str(dbc_path))
            dbc_bytes = text.encode("cp1252")
        super().__init__(file, mode="wb")
        self._mcap = McapFile(
            self.file,
            compression=compression,
            compression_level=compression_level,
            chunk_size=chunk_size,
            message_index=message_index,
        )
        self._append = self._mcap.append
        self._codec = codec if decode else None
        self._lock = threading.Lock()
        self._buses: dict[object, _Bus] = {}
        self._segments: set[str] = set()
        self._schema_ids: dict[str, int] = {}
        self._json_topics: dict[str, tuple[str, int, list[int]]] = {}
        self._closed = ""  # why frames are refused, once stopped or broken
        self._error: BaseException | None = None
        recorder = {
            "library": _library(),
            "python": platform.python_version(),
            "python-can": can.__version__,
            "mcap": _version("mcap"),
            "compression": compression,
            "decode": str(bool(decode)).lower(),
            "message_index": str(bool(message_index)).lower(),
        }
        if codec is not None and dbc_path is not None:
            recorder["dbc"] = str(dbc_path)
            recorder["dbc_sha256"] = hashlib.sha256(dbc_bytes).hexdigest()
        self._mcap.add_metadata("recorder", recorder)
        if codec is not None and dbc_path is not None:
            self._mcap.add_attachment(
                dbc_path.name, "text/x-dbc", dbc_bytes, log_time=time.time_ns()
            )
        self.file.flush()  # a valid start of an MCAP file from the first moment
        self._stop_timer = threading.Event()
        self._timer: threading.Thread | None = None
        if flush_interval_s > 0:
            self._timer = threading.Thread(
                target=self._flush_loop, args=(flush_interval_s,), name="mcap-flush", daemon=True
            )
            self._timer.start()

    # ------------------------------------------------------------ frames

    def on_message_received(self, msg: can.Message) -> None:
        t = msg.timestamp
        try:
            sec = int(t)
            nsec = round((t - sec) * 1e9)  # t - int(t) is exact (module docstring)
        except (ValueError, OverflowError):  # NaN, infinity
            sec = nsec = -1
        if nsec >= _NS:  # the fraction rounded up to the next second
            sec, nsec = sec + 1, nsec - _NS
        if sec < 0 or nsec < 0 or sec > _INT32_MAX:
            raise McapLogError(f"timestamp {t!r}: outside 1970..2038 (ROS int32 seconds)")
        ns = sec * _NS + nsec
        bus = self._buses.get(msg.channel) or self._add_bus(msg.channel)
        with self._lock:
            if self._closed:
                raise McapLogError(self._closed)
            if msg.is_fd:
                self._fd_frame(bus, ns, msg)
                return
            if len(msg.data) > 8:
                raise McapLogError(f"classic CAN frame with {len(msg.data)} data bytes")
            pack = bus.rx_pack if msg.is_rx else bus.tx_pack
            if pack is None:
                pack = self._classic(bus, msg.is_rx)
            self._append(bus.frames_index, ns, pack(ns, sec, nsec, msg))
            receiver = bus.receiver
            if (
                receiver is not None
                and receiver.accepts(msg.arbitration_id)
                and not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame)
            ):
                self._decode(bus, receiver, ns, msg)

    def _add_bus(self, channel: object) -> _Bus:
        with self._lock:
            if channel in self._buses:  # another thread was first
                return self._buses[channel]
            segment = base = topic_segment(channel)
            k = 2
            while segment in self._segments:  # "can 0" and "can_0" get two topics
                segment = f"{base}_{k}"
                k += 1
            self._segments.add(segment)
            bus = _Bus(channel, segment)
            if self._codec is not None:
                bus.receiver = self._codec.receiver(None)
            self._buses[channel] = bus
            return bus

    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = self._schema_ids.get(name)
        if sid is None:
            sid = self._schema_ids[name] = self._mcap.add_schema(name, encoding, data)
        return sid

    def _classic(self, bus: _Bus, rx: bool) -> Callable[..., bytes]:
        if not bus.frames_cid:
            sid = self._schema(FRAME_SCHEMA_NAME, "ros2msg", FRAME_SCHEMA)
            bus.frames_cid = self._mcap.add_channel(
                frames_topic(bus.segment), "cdr", sid, _channel_metadata(bus.channel)
            )
            bus.frames_index = self._mcap.index(bus.frames_cid)
        pack = frame_record_packer(bus.frames_cid, _frame_id(bus.channel, tx=not rx))
        if rx:
            bus.rx_pack = pack
        else:
            bus.tx_pack = pack
        return pack

    def _fd_frame(self, bus: _Bus, ns: int, msg: can.Message) -> None:
        if not bus.fd_cid:
            sid = self._schema(FD_FRAME_SCHEMA_NAME, "ros2msg", FD_FRAME_SCHEMA)
            bus.fd_cid = self._mcap.add_channel(
                fd_frames_topic(bus.segment), "cdr", sid, _channel_metadata(bus.channel)
            )
            bus.fd_index = self._mcap.index(bus.fd_cid)
        data = bytes(msg.data)
        if len(data) > 64:
            raise McapLogError(f"CAN FD frame with {len(data)} data bytes")
        fid = _frame_id(bus.channel, not msg.is_rx, msg.bitrate_switch, msg.error_state_indicator)
        key = (fid, len(data))
        s = bus.fd_structs.get(key)
        if s is None:
            s = bus.fd_structs[key] = _fd_struct(fid, len(data))
        sec, nsec = divmod(ns, _NS)
        record = s.pack(
            _OP_MESSAGE,
            s.size - 9,
            bus.fd_cid,
            0,
            ns,
            ns,
            _CDR_LE,
            sec,
            nsec,
            len(fid) + 1,
            fid,
            msg.arbitration_id,
            msg.is_extended_id,
            msg.is_error_frame,
            msg.dlc,
            len(data),
            data,
        )
        self._append(bus.fd_index, ns, record)

    def _decode(self, bus: _Bus, receiver: Receiver, ns: int, msg: can.Message) -> None:
        try:
            name, values = receiver.unpack(msg.arbitration_id, msg.data)
        except FrameError as exc:
            name = exc.message_name or ""
            topic = bus.decoded.get(name) or self._decoded(bus, name)
            record: dict[str, Any] = {
                "e2e": _REASON.get(type(exc), "value"),
                "e2e_detail": exc.detail,
            }
            if len(msg.data) == topic.length:
                record["Counter"] = topic.counter(msg.data)
            payload = json.dumps(record, separators=(",", ":")).encode()
        else:
            topic = bus.decoded.get(name) or self._decoded(bus, name)
            payload = (topic.template % (topic.counter(msg.data), *values)).encode()
        head = _MESSAGE_HEAD.pack(_OP_MESSAGE, 22 + len(payload), topic.cid, 0, ns, ns)
        self._append(topic.index, ns, head + payload)

    def _decoded(self, bus: _Bus, name: str) -> _Decoded:
        assert self._codec is not None
        spec = self._codec.message(name)
        schema = json.dumps(message_json_schema(spec), separators=(",", ":")).encode()
        sid = self._schema(name, "jsonschema", schema)
        topic = decoded_topic(bus.segment, name)
        cid = self._mcap.add_channel(topic, "json", sid, _channel_metadata(bus.channel))
        entry = _Decoded(cid, self._mcap.index(cid), spec, self._codec.counter_reader(name))
        bus.decoded[name] = entry
        return entry

    # ------------------------------------------------------------ other records

    def write_json(
        self,
        topic: str,
        schema_name: str,
        schema: Mapping[str, Any],
        record: Mapping[str, Any],
        log_time_ns: int,
    ) -> None:
        """Write one JSON ``record`` on ``topic`` (registered with ``schema`` on first use).

        Raises:
            McapLogError: the topic was registered with another schema name, the
                record has NaN or infinity, or is not JSON.
        """
        try:
            payload = json.dumps(record, separators=(",", ":"), allow_nan=False).encode()
        except (TypeError, ValueError) as exc:
            raise McapLogError(f"{topic}: record is not JSON: {exc}") from None
        with self._lock:
            self._check_open()
            entry = self._json_topics.get(topic)
            if entry is None:
                data = json.dumps(schema, separators=(",", ":")).encode()
                sid = self._schema(schema_name, "jsonschema", data)
                cid = self._mcap.add_channel(topic, "json", sid)
                entry = self._json_topics[topic] = (schema_name, cid, self._mcap.index(cid))
            elif entry[0] != schema_name:
                raise McapLogError(
                    f"{topic}: registered with schema {entry[0]!r}, not {schema_name!r}"
                )
            head = _MESSAGE_HEAD.pack(
                _OP_MESSAGE, 22 + len(payload), entry[1], 0, log_time_ns, log_time_ns
            )
            self._append(entry[2], log_time_ns, head + payload)

    def write_metadata(self, name: str, metadata: Mapping[str, str]) -> None:
        """Write one metadata record (scenario, configuration, versions, git revision, ...)."""
        bad = [k for k, v in metadata.items() if not (isinstance(k, str) and isinstance(v, str))]
        if bad:
            raise McapLogError(f"metadata {name!r}: keys and values must be str ({bad[0]!r})")
        with self._lock:
            self._check_open()
            self._mcap.add_metadata(name, metadata)

    def attach(self, name: str, media_type: str, data: bytes) -> None:
        """Attach a file's bytes (a scenario TOML, a DBC), stamped with the wall clock."""
        with self._lock:
            self._check_open()
            self._mcap.add_attachment(name, media_type, bytes(data), log_time=time.time_ns())

    def _check_open(self) -> None:
        if self._closed:
            raise McapLogError(self._closed)

    # ------------------------------------------------------------ time and end

    def _flush_loop(self, interval: float) -> None:
        while not self._stop_timer.wait(interval):
            with self._lock:
                if self._closed:
                    return
                if self._mcap.pending:
                    try:
                        self._mcap.flush()
                    except Exception as exc:  # disk full: told by the next call
                        self._fail(exc)
                        return

    def _fail(self, exc: BaseException) -> None:
        self._error = exc
        self._closed = f"writing the MCAP file failed: {exc}"

    def flush(self) -> None:
        """Finish the open chunk and hand it to the operating system now."""
        with self._lock:
            self._check_open()
            self._mcap.flush()

    def file_size(self) -> int:
        return self._mcap.bytes_written

    def stop(self) -> None:
        """Write the summary and close the file (idempotent).

        Raises:
            McapLogError: writing failed earlier (the file then has no summary;
                ``dadhil log recover`` reads what it has).
        """
        self._stop_timer.set()
        if self._timer is not None and self._timer is not threading.current_thread():
            self._timer.join()
        with self._lock:
            if self.file.closed:
                return
            try:
                if self._error is None:
                    self._closed = "the .mcap writer is stopped"
                    self._mcap.finish()
            finally:
                self.file.close()
        if self._error is not None:
            raise McapLogError(self._closed)


def _check_options(
    decode: object,
    compression: object,
    level: object,
    chunk_size: object,
    interval: object,
) -> None:
    def bad(name: str, value: object, allowed: str) -> McapLogError:
        return McapLogError(f".mcap writer: {name}={value!r}: expected {allowed}")

    if not isinstance(decode, bool):
        raise bad("decode", decode, "True or False")
    if compression not in ("zstd", "lz4", "none"):
        raise bad("compression", compression, "zstd, lz4 or none")
    if not (isinstance(level, int) and not isinstance(level, bool) and 1 <= level <= 22):
        raise bad("compression_level", level, "an integer in 1..22")
    if not (isinstance(chunk_size, int) and not isinstance(chunk_size, bool)):
        raise bad("chunk_size", chunk_size, "an integer of bytes")
    if not 1024 <= chunk_size <= 1 << 30:
        raise bad("chunk_size", chunk_size, "1024..2**30 bytes")
    if not (isinstance(interval, int | float) and not isinstance(interval, bool)):
        raise bad("flush_interval_s", interval, "a number of seconds")
    if not 0 <= interval <= 10:
        raise bad("flush_interval_s", interval, "0..10 s (0: no timer)")


# --------------------------------------------------------------------------- reading


def open_log(path: str | os.PathLike[str]) -> BinaryIO:
    """Open a log file for reading: only a regular file (a FIFO or a device is refused)."""
    name = os.fspath(path)
    try:
        fd = os.open(name, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise McapLogError(f"{name}: cannot read ({exc.strerror or exc})") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise McapLogError(f"{name}: cannot read: not a regular file")
        os.set_blocking(fd, True)
        f = os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise
    return f


class McapScan:
    """Reads an MCAP file from its start, record by record, and keeps what is complete.

    Iterating yields, in file order, the ``Schema``, ``Channel``, ``Message``,
    ``Metadata`` and ``Attachment`` records (``mcap.records`` types); a chunk's
    records only once the whole chunk has been read, decompressed and its CRC
    checked. Reading stops at the footer (:attr:`complete`), at the end of the
    data, or at the first record that is cut short or does not parse
    (:attr:`problem` says which; :attr:`end_offset` is where the good part
    ends): a file whose recorder was killed ends in the middle of a record, and
    everything before it is kept.

    Raises:
        McapLogError: the file is empty, does not start like an MCAP file, or
            ends before the end of its header.
    """

    def __init__(self, stream: _Stream, name: str) -> None:
        self._stream = stream
        self.name = name
        self.size: int | None = None  # known for a plain file: a cut record is seen unread
        if isinstance(stream, io.BufferedReader | io.FileIO):
            with contextlib.suppress(OSError):
                self.size = os.fstat(stream.fileno()).st_size
        self.complete = False
        self.chunks = 0
        self.problem: str | None = None
        self._started = False
        magic = stream.read(len(MAGIC))
        if not magic:
            raise McapLogError(f"{name}: empty file, not an MCAP file")
        if magic != MAGIC:
            if magic == MAGIC[: len(magic)]:
                raise McapLogError(f"{name}: truncated after {len(magic)} bytes")
            raise McapLogError(
                f"{name}: not an MCAP file (it starts with {magic!r}, not {MAGIC!r})"
            )
        self.end_offset = self._pos = len(MAGIC)
        first = self._next()
        if first is None:
            raise McapLogError(f"{name}: truncated before the end of its header")
        opcode, body, _ = first
        if opcode != Opcode.HEADER:
            raise McapLogError(f"{name}: not an MCAP file (no Header record after the magic)")
        try:
            self.header: Header = Header.read(ReadDataStream(io.BytesIO(body)))
        except Exception as exc:  # untrusted bytes
            raise McapLogError(f"{name}: corrupt MCAP header ({exc})") from None
        self.end_offset = self._pos

    def _next(self) -> tuple[int, bytes, int] | None:
        """The next whole record ``(opcode, body, offset)``, or None with :attr:`problem` set."""
        start = self._pos
        head = self._stream.read(9)
        if len(head) < 9:
            self.problem = (
                "the file ends without a footer" if not head else f"a record is cut at byte {start}"
            )
            return None
        opcode, length = struct.unpack("<BQ", head)
        remaining = None if self.size is None else self.size - start - 9
        if length > MAX_RECORD_BYTES or (remaining is not None and length > remaining):
            self.problem = f"a record is cut at byte {start} (length {length})"
            return None
        body = self._stream.read(length)
        if len(body) < length:
            self.problem = f"a record is cut at byte {start}"
            return None
        self._pos = start + 9 + length
        return opcode, body, start

    def __iter__(self) -> Iterator[Schema | Channel | Message | Metadata | Attachment]:
        if self._started:
            raise RuntimeError("an McapScan can be iterated once")
        self._started = True
        while (item := self._next()) is not None:
            opcode, body, start = item
            try:
                records = self._parse(opcode, body)
            except Exception as exc:  # untrusted bytes: any parse failure ends the good part
                self.problem = f"the record at byte {start} does not parse ({exc})"
                return
            if records is None:  # the footer
                if self._stream.read(len(MAGIC)) != MAGIC:
                    self.problem = f"the footer at byte {start} is not followed by the magic"
                    return
                self.complete = True
                self.end_offset = self._pos + len(MAGIC)
                return
            self.end_offset = self._pos
            yield from records

    def _parse(self, opcode: int, body: bytes) -> list[Any] | None:
        stream = ReadDataStream(io.BytesIO(body))
        if opcode == Opcode.FOOTER:
            return None
        if opcode == Opcode.CHUNK:
            records = breakup_chunk(Chunk.read(stream), validate_crc=True)
            self.chunks += 1
            return records
        if opcode == Opcode.MESSAGE:
            return [Message.read(stream, len(body))]
        reader: Any = _KEPT.get(opcode)
        if reader is None:  # indexes, statistics, data end, unknown: nothing to keep
            return []
        return [reader.read(stream)]


_KEPT: dict[int, Any] = {
    Opcode.SCHEMA: Schema,
    Opcode.CHANNEL: Channel,
    Opcode.METADATA: Metadata,
    Opcode.ATTACHMENT: Attachment,
}


def scan(stream: _Stream, name: str) -> McapScan:
    """:class:`McapScan` of an open binary stream; ``name`` names it in errors."""
    return McapScan(stream, name)


_FRAME_TAIL = struct.Struct("<I???B8s")
_FD_TAIL = struct.Struct("<I??B")


def _cdr_header(data: bytes) -> tuple[int, str, int]:
    """``(stamp_ns, frame_id, offset after the header)`` of a CDR message with a Header."""
    if data[:2] != b"\x00\x01":
        raise McapLogError(f"not little-endian plain CDR (encapsulation {data[:4].hex()})")
    sec, nsec, n = struct.unpack_from("<iII", data, 4)
    frame_id = data[16 : 16 + n - 1].decode()
    p = 16 + n
    p += -(p - 4) % 4
    return sec * _NS + nsec, frame_id, p


def _flags(frame_id: str, channel: _Channel) -> set[str]:
    name = "" if channel is None else str(channel)
    rest = frame_id[len(name) :] if frame_id.startswith(name) else frame_id
    return set(rest.split())


def _frame_message(data: bytes, channel: _Channel, log_time: int) -> can.Message:
    _, frame_id, p = _cdr_header(data)
    arbitration_id, rtr, ext, err, dlc, payload = _FRAME_TAIL.unpack_from(data, p)
    return can.Message(
        timestamp=timestamp_from_ns(log_time),
        arbitration_id=arbitration_id,
        is_extended_id=ext,
        is_remote_frame=rtr,
        is_error_frame=err,
        dlc=dlc,
        data=b"" if rtr else payload[: min(dlc, 8)],
        channel=channel,
        is_rx="tx" not in _flags(frame_id, channel),
    )


def _fd_message(data: bytes, channel: _Channel, log_time: int) -> can.Message:
    _, frame_id, p = _cdr_header(data)
    arbitration_id, ext, err, length = _FD_TAIL.unpack_from(data, p)
    q = p + _FD_TAIL.size
    q += -(q - 4) % 4
    (n,) = struct.unpack_from("<I", data, q)
    flags = _flags(frame_id, channel)
    return can.Message(
        timestamp=timestamp_from_ns(log_time),
        arbitration_id=arbitration_id,
        is_extended_id=ext,
        is_error_frame=err,
        is_fd=True,
        bitrate_switch="brs" in flags,
        error_state_indicator="esi" in flags,
        dlc=length,
        data=data[q + 4 : q + 4 + n],
        channel=channel,
        is_rx="tx" not in flags,
    )


class McapReader(BinaryIOMessageReader):
    """python-can reader of ``.mcap`` bus logs: the raw frames, in the order they were logged.

    Reads the frame topics (``can_msgs/msg/Frame`` and
    ``ros2_socketcan_msgs/msg/FdFrame``) of any MCAP file and ignores the
    others. A file without its summary (a recorder that was killed) is read
    up to its last complete chunk, with a warning.
    """

    def __init__(self, file: StringPathLike | BinaryIO, **kwargs: Any) -> None:
        if kwargs:
            raise McapLogError(f".mcap reader: unknown option(s) {', '.join(sorted(kwargs))}")
        self._name = os.fspath(file) if isinstance(file, str | os.PathLike) else "<stream>"
        if isinstance(file, str | os.PathLike):
            file = open_log(file)
        super().__init__(file, mode="rb")

    def frames(self) -> Iterator[tuple[int, can.Message]]:
        """``(log_time_ns, message)`` of every frame, in file order (the exact nanoseconds)."""
        kinds: dict[int, tuple[Callable[[bytes, _Channel, int], can.Message], _Channel]] = {}
        schemas: dict[int, str] = {}
        result = scan(self.file, self._name)
        for record in result:
            if isinstance(record, Message):
                kind = kinds.get(record.channel_id)
                if kind is not None:
                    yield record.log_time, kind[0](record.data, kind[1], record.log_time)
            elif isinstance(record, Schema):
                schemas[record.id] = record.name
            elif isinstance(record, Channel):
                parse = {
                    FRAME_SCHEMA_NAME: _frame_message,
                    FD_FRAME_SCHEMA_NAME: _fd_message,
                }.get(schemas.get(record.schema_id, ""))
                if parse is not None and record.message_encoding == "cdr":
                    kinds[record.id] = (parse, _channel_from_metadata(record.metadata))
        if not result.complete:
            log.warning(
                "%s: %s; read the %d complete chunks before it", self._name, result.problem,
                result.chunks,
            )  # fmt: skip

    def __iter__(self) -> Iterator[can.Message]:
        for _, msg in self.frames():
            yield msg


def frame_cdr_packer(channel: object, tx: bool) -> Callable[[int, can.Message], bytes]:
    """``pack(ns, msg)``: the ``can_msgs/msg/Frame`` CDR payload of a classic frame, alone.

    The bytes :func:`frame_record_packer` puts after the MCAP record head, for a
    frame on ``channel`` (``tx``: this host sent it), stamped ``ns``: for a live
    sink (:mod:`dadhil.node.live`) that sends the payload without the record.
    Like that packer it checks nothing: ``ns`` must be in 1970..2038 (ROS
    ``int32`` seconds, else :class:`struct.error`) and ``msg`` a classic frame
    (more than 8 data bytes are cut to 8 by ``8s``): the caller checks.
    """
    frame_id = _frame_id(channel, tx)
    n = len(frame_id) + 1
    s = struct.Struct("<" + _frame_cdr_format(n))
    pack = s.pack

    def pack_cdr(ns: int, msg: can.Message) -> bytes:
        sec, nsec = divmod(ns, _NS)
        return pack(
            _CDR_LE,
            sec,
            nsec,
            n,
            frame_id,
            msg.arbitration_id,
            msg.is_remote_frame,
            msg.is_extended_id,
            msg.is_error_frame,
            msg.dlc,
            msg.data,
        )

    return pack_cdr
