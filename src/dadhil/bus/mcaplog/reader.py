"""Reading ``.mcap`` bus logs: the python-can reader, and a file read as far as it is whole.

:class:`McapReader` is the python-can reader plugin (``can.LogReader``,
``can.player``, ``can.logconvert``): the raw frames of any MCAP file's frame
topics, in file order, with their exact nanoseconds (:meth:`McapReader.frames`).
:func:`scan` (:class:`McapScan`) reads a file from its start record by record
and keeps every complete chunk: a file whose recorder was killed has no summary
and ends in the middle of a record, and ``dadhil log recover`` / ``info``
(:mod:`dadhil.app.logtool`), re-run, replay and report read it this way.
:func:`open_log` opens only a regular file (a FIFO or a device is refused).

Limits: the summary and the indexes are never used (a scan reads every chunk;
a whole file is read to find a topic), the decoded topics are not read back
(the frames are the record), and a reader is for one thread. The recording
and what reads it: docs/design.md §7.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import stat
import struct
from collections.abc import Callable, Iterator
from typing import Any, BinaryIO

import can
from can.io.generic import BinaryIOMessageReader
from can.typechecking import StringPathLike
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk

from dadhil.bus.mcaplog.cdr import CanChannel, fd_message, frame_message
from dadhil.bus.mcaplog.mcapfile import MAGIC, McapLogError, Stream
from dadhil.bus.mcaplog.schemas import (
    FD_FRAME_SCHEMA_NAME,
    FRAME_SCHEMA_NAME,
    channel_from_metadata,
)

log = logging.getLogger(__name__)

MAX_RECORD_BYTES = 1 << 30
"""Largest record :func:`scan` reads (a larger length is taken as corruption)."""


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

    def __init__(self, stream: Stream, name: str) -> None:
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


def scan(stream: Stream, name: str) -> McapScan:
    """:class:`McapScan` of an open binary stream; ``name`` names it in errors."""
    return McapScan(stream, name)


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
        kinds: dict[int, tuple[Callable[[bytes, CanChannel, int], can.Message], CanChannel]] = {}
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
                    FRAME_SCHEMA_NAME: frame_message,
                    FD_FRAME_SCHEMA_NAME: fd_message,
                }.get(schemas.get(record.schema_id, ""))
                if parse is not None and record.message_encoding == "cdr":
                    kinds[record.id] = (parse, channel_from_metadata(record.metadata))
        if not result.complete:
            log.warning(
                "%s: %s; read the %d complete chunks before it", self._name, result.problem,
                result.chunks,
            )  # fmt: skip

    def __iter__(self) -> Iterator[can.Message]:
        for _, msg in self.frames():
            yield msg
