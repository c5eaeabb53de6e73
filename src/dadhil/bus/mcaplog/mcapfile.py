"""The MCAP file itself: the magic, the record heads, the chunked writer and the error.

:class:`McapFile` writes an MCAP file on a binary stream: messages are collected
in memory and written as zstd (or lz4) compressed chunks with their message
indexes, and :meth:`~McapFile.finish` writes a chunk index, statistics and the
repeated schemas and channels in the summary. The records other than
``Message`` and ``MessageIndex`` come from the ``mcap`` package; a ``Message``
record is packed by its caller in one ``struct`` call with its payload
(:data:`MESSAGE_HEAD`, :func:`~dadhil.bus.mcaplog.cdr.frame_record_packer`;
``tools/bench_record.py`` says why).

Limits: no appending to an existing file, at most 65535 channels, and no
locking: :class:`~dadhil.bus.mcaplog.writer.McapWriter` holds the lock around
it. It knows nothing of CAN or python-can. The recording it serves:
docs/design.md §7.
"""

from __future__ import annotations

import importlib.metadata
import io
import struct
import zlib
from collections.abc import Callable, Mapping
from typing import Any, BinaryIO

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from dadhil.errors import DadhilError

MAGIC = b"\x89MCAP0\r\n"
DEFAULT_CHUNK_SIZE = 1024 * 1024
"""Uncompressed bytes after which a chunk is finished (the timer finishes it earlier)."""
DEFAULT_COMPRESSION_LEVEL = 6
"""zstd level: the speed and size measured by ``tools/bench_record.py`` (3: 5 % larger
files, 20 % faster; 9: 8 % smaller, 15 % slower)."""

OP_MESSAGE = int(Opcode.MESSAGE)
MESSAGE_HEAD = struct.Struct("<BQHIQQ")
"""The head of a ``Message`` record: opcode, length, channel, sequence, log and publish time."""
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start, end, uncompressed size, crc
_FOOTER_SIZE = 1 + 8 + 8 + 8 + 4

Stream = BinaryIO | io.BufferedIOBase
"""A binary stream an MCAP file is written to or read from."""


class McapLogError(DadhilError, ValueError):
    """An MCAP bus log cannot be written or read (names the file and the reason)."""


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
        stream: Stream,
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
        self._write_record(Header(profile=profile, library=library or library_name()))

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
        head = MESSAGE_HEAD.pack(
            OP_MESSAGE,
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


def library_name() -> str:
    """The ``library`` of the MCAP header and of the ``recorder`` metadata."""
    return f"dadhil.bus.mcaplog {package_version('dadhil')}"


def package_version(package: str) -> str:
    """The installed version of ``package``, or ``unknown``."""
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"
