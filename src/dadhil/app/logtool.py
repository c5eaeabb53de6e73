"""``dadhil log``: what an MCAP bus log holds (``info``); a cut recording made whole (``recover``).

``dadhil log info FILE`` prints the channels (topic, schema, encodings,
message count), the number of messages, the time range and duration, the
metadata records and the attachments of a complete MCAP file, from its
summary. ``dadhil log recover IN OUT`` reads ``IN`` from the start, keeps every
complete chunk (and the schemas, channels, metadata and attachments before the
cut), and writes ``OUT`` as a complete, indexed file
(:class:`~dadhil.bus.mcaplog.McapFile`); it says how many messages it kept and
where the input was cut. A truncated, garbage, empty or non-MCAP file is one
line ``dadhil: error: ...`` and exit status 2, as every user error of ``dadhil``.

Wiring: :func:`add_log_commands` adds ``log`` to the ``dadhil`` sub-commands
(the command line's error handling makes every user error one line).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Message, Metadata, Schema

from dadhil.bus.mcaplog import MAGIC, McapFile, McapLogError, McapScan, open_log, scan
from dadhil.options import OneLineParser

_FOOTER_AND_MAGIC = 1 + 8 + 8 + 8 + 4 + len(MAGIC)
_FOOTER_OPCODE = 0x02


@dataclass(frozen=True)
class ChannelInfo:
    topic: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    messages: int


@dataclass(frozen=True)
class LogInfo:
    """What ``dadhil log info`` tells about one file."""

    path: str
    size: int
    library: str
    profile: str
    chunks: int
    compression: tuple[str, ...]
    channels: tuple[ChannelInfo, ...]
    messages: int
    start_ns: int
    end_ns: int
    metadata: tuple[tuple[str, dict[str, str]], ...]
    attachments: tuple[tuple[str, str, int], ...]

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9 if self.messages else 0.0


@dataclass
class RecoverReport:
    """What ``dadhil log recover`` did."""

    source: str
    target: str
    complete: bool
    messages: int = 0
    chunks: int = 0
    channels: int = 0
    dropped_messages: int = 0
    end_offset: int = 0
    size: int | None = None
    problem: str | None = None
    notes: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------- info


def _has_footer(f: BinaryIO, size: int) -> bool:
    """True when the file ends with a footer record and the magic (a closed MCAP file)."""
    if size < 2 * len(MAGIC) + _FOOTER_AND_MAGIC:
        return False
    f.seek(size - _FOOTER_AND_MAGIC)
    tail = f.read(_FOOTER_AND_MAGIC)
    f.seek(0)
    return bool(tail[0] == _FOOTER_OPCODE and tail.endswith(MAGIC))


def _truncated(path: str) -> McapLogError:
    """The error for a file without its footer, with what ``recover`` could keep."""
    with open_log(path) as f:
        result = scan(f, path)
        messages = sum(1 for record in result if isinstance(record, Message))
    where = result.problem or "it ends without a footer"
    return McapLogError(
        f"{path}: incomplete MCAP file, not closed by its writer ({where}); "
        f"{messages} messages in {result.chunks} complete chunks can be kept with "
        f"`dadhil log recover {path} OUT`"
    )


def log_info(path: str | os.PathLike[str]) -> LogInfo:
    """Read the summary of a complete MCAP file.

    Raises:
        McapLogError: the file is not a regular file, empty, not MCAP, truncated
            (no footer) or its summary does not parse.
    """
    name = os.fspath(path)
    with open_log(name) as f:
        size = os.fstat(f.fileno()).st_size
        result = scan(f, name)  # checks the magic and the header
        header = result.header
        if not _has_footer(f, size):
            raise _truncated(name)
        try:
            reader = SeekingReader(f)
            summary = reader.get_summary()
            metadata = tuple((m.name, dict(m.metadata)) for m in reader.iter_metadata())
        except Exception as exc:  # untrusted bytes
            raise McapLogError(f"{name}: corrupt MCAP summary ({exc})") from None
    if summary is None or summary.statistics is None:
        return _info_by_scan(name, size)
    stats = summary.statistics
    channels = []
    for channel in summary.channels.values():
        schema = summary.schemas.get(channel.schema_id)
        channels.append(
            ChannelInfo(
                topic=channel.topic,
                schema_name=schema.name if schema else "",
                schema_encoding=schema.encoding if schema else "",
                message_encoding=channel.message_encoding,
                messages=stats.channel_message_counts.get(channel.id, 0),
            )
        )
    return LogInfo(
        path=name,
        size=size,
        library=header.library,
        profile=header.profile,
        chunks=stats.chunk_count,
        compression=tuple(sorted({c.compression or "none" for c in summary.chunk_indexes})),
        channels=tuple(channels),
        messages=stats.message_count,
        start_ns=stats.message_start_time,
        end_ns=stats.message_end_time,
        metadata=metadata,
        attachments=tuple((a.name, a.media_type, a.data_size) for a in summary.attachment_indexes),
    )


def _info_by_scan(name: str, size: int) -> LogInfo:
    """The same figures for a closed file whose writer left out the statistics."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    counts: dict[int, int] = {}
    metadata: list[tuple[str, dict[str, str]]] = []
    attachments: list[tuple[str, str, int]] = []
    start, end, n = 0, 0, 0
    with open_log(name) as f:
        result = scan(f, name)
        for record in result:
            if isinstance(record, Message):
                counts[record.channel_id] = counts.get(record.channel_id, 0) + 1
                start = record.log_time if n == 0 else min(start, record.log_time)
                end = max(end, record.log_time)
                n += 1
            elif isinstance(record, Channel):
                channels.setdefault(record.id, record)
            elif isinstance(record, Schema):
                schemas.setdefault(record.id, record)
            elif isinstance(record, Metadata):
                metadata.append((record.name, dict(record.metadata)))
            elif isinstance(record, Attachment):
                attachments.append((record.name, record.media_type, len(record.data)))
    if not result.complete:
        raise McapLogError(f"{name}: corrupt MCAP file ({result.problem})")
    return LogInfo(
        path=name,
        size=size,
        library=result.header.library,
        profile=result.header.profile,
        chunks=result.chunks,
        compression=(),
        channels=tuple(
            ChannelInfo(
                c.topic,
                schemas[c.schema_id].name if c.schema_id in schemas else "",
                schemas[c.schema_id].encoding if c.schema_id in schemas else "",
                c.message_encoding,
                counts.get(c.id, 0),
            )
            for c in channels.values()
        ),
        messages=n,
        start_ns=start,
        end_ns=end,
        metadata=tuple(metadata),
        attachments=tuple(attachments),
    )


def _n(count: int, word: str) -> str:
    return f"{count:,} {word}{'' if count == 1 else 's'}"


def _time(ns: int) -> str:
    seconds, rest = divmod(ns, 1_000_000_000)
    when = datetime.datetime.fromtimestamp(seconds, tz=datetime.UTC)
    return f"{when:%Y-%m-%dT%H:%M:%S}.{rest:09d}Z"


def format_info(info: LogInfo) -> str:
    """The text ``dadhil log info`` prints."""
    compression = f" ({', '.join(info.compression)})" if info.compression else ""
    lines = [
        f"{info.path}: MCAP, {info.size:,} bytes, {_n(info.chunks, 'chunk')}{compression}, "
        f"written by {info.library or 'an unnamed library'}"
        + (f", profile {info.profile}" if info.profile else ""),
        f"messages: {info.messages:,} on {len(info.channels)} channels, "
        f"duration {info.duration_s:.3f} s",
    ]
    if info.messages:
        lines.append(f"  from {_time(info.start_ns)} ({info.start_ns} ns)")
        lines.append(f"  to   {_time(info.end_ns)} ({info.end_ns} ns)")
    lines.append("channels:")
    width = max((len(c.topic) for c in info.channels), default=0)
    for c in sorted(info.channels, key=lambda c: c.topic):
        schema = f"{c.schema_name} ({c.schema_encoding}, {c.message_encoding})"
        lines.append(f"  {c.topic:<{width}}  {c.messages:>10,}  {schema}")
    if not info.channels:
        lines.append("  (none)")
    lines.append("metadata:")
    for name, values in info.metadata:
        pairs = ", ".join(f"{k}={v}" for k, v in values.items())
        lines.append(f"  {name}: {pairs}")
    if not info.metadata:
        lines.append("  (none)")
    lines.append("attachments:")
    for name, media_type, size in info.attachments:
        lines.append(f"  {name}  {media_type}  {size:,} bytes")
    if not info.attachments:
        lines.append("  (none)")
    return "\n".join(lines)


# --------------------------------------------------------------------------- recover


def recover(source: str | os.PathLike[str], target: str | os.PathLike[str]) -> RecoverReport:
    """Write every complete chunk of ``source`` (and what came before the cut) to ``target``.

    ``target`` is written whole or not at all (a temporary file beside it,
    renamed at the end); its parent directory must exist.

    Raises:
        McapLogError: ``source`` is not a readable MCAP file (empty, not MCAP,
            cut inside its header), ``target`` is ``source`` or its directory
            does not exist.
    """
    src, dst = os.fspath(source), os.fspath(target)
    parent = Path(dst).parent
    if not parent.is_dir():
        raise McapLogError(f"{dst}: directory {parent} does not exist")
    if Path(dst).is_dir():
        raise McapLogError(f"{dst}: is a directory")
    with contextlib.suppress(OSError):
        if os.path.samefile(src, dst):
            raise McapLogError(f"{dst}: is the input file; write the recovered file elsewhere")
    report = RecoverReport(source=src, target=dst, complete=False)
    with open_log(src) as f:
        report.size = os.fstat(f.fileno()).st_size
        result = scan(f, src)
        fd, tmp = tempfile.mkstemp(dir=parent, prefix=f".{Path(dst).name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as out:
                library = result.header.library or "unnamed"
                writer = McapFile(
                    out,
                    profile=result.header.profile,
                    library=f"{library}; recovered by dadhil log recover",
                )
                _copy(result, writer, report)
                writer.finish()
            os.replace(tmp, dst)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
    report.complete = result.complete
    report.chunks = result.chunks
    report.end_offset = result.end_offset
    report.problem = None if result.complete else result.problem
    return report


def _copy(records: McapScan, writer: McapFile, report: RecoverReport) -> None:
    schema_ids: dict[int, int] = {0: 0}
    channel_ids: dict[int, int] = {}
    for record in records:
        if isinstance(record, Message):
            cid = channel_ids.get(record.channel_id)
            if cid is None:  # its channel record was lost: nothing says how to read it
                report.dropped_messages += 1
                continue
            writer.add_message(
                cid,
                record.log_time,
                record.data,
                publish_time=record.publish_time,
                sequence=record.sequence,
            )
            report.messages += 1
        elif isinstance(record, Schema):
            if record.id not in schema_ids:
                schema_ids[record.id] = writer.add_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Channel):
            if record.id not in channel_ids and record.schema_id in schema_ids:
                channel_ids[record.id] = writer.add_channel(
                    record.topic,
                    record.message_encoding,
                    schema_ids[record.schema_id],
                    record.metadata,
                )
        elif isinstance(record, Metadata):
            writer.add_metadata(record.name, record.metadata)
        elif isinstance(record, Attachment):
            writer.add_attachment(
                record.name,
                record.media_type,
                record.data,
                log_time=record.log_time,
                create_time=record.create_time,
            )
    report.channels = len(channel_ids)
    if report.dropped_messages:
        report.notes.append(
            f"{report.dropped_messages} messages dropped: their channel record is missing"
        )


def format_recover(report: RecoverReport) -> str:
    kept = (
        f"kept {report.messages:,} messages on {report.channels} channels "
        f"from {report.chunks} complete chunks"
    )
    if report.complete:
        text = f"{report.target}: {kept}; {report.source} was complete (it has its footer)"
    else:
        size = f" of {report.size:,}" if report.size is not None else ""
        text = (
            f"{report.target}: {kept}; {report.source} stops being readable at byte "
            f"{report.end_offset:,}{size} ({report.problem}), the rest is dropped"
        )
    return "; ".join([text, *report.notes])


# --------------------------------------------------------------------------- command line


def cmd_info(args: argparse.Namespace) -> int:
    print(format_info(log_info(args.file)))
    return 0


def cmd_recover(args: argparse.Namespace) -> int:
    print(format_recover(recover(args.input, args.output)))
    return 0


def _add_sub_commands(sub: argparse._SubParsersAction) -> None:
    info = sub.add_parser(
        "info",
        help="channels, message counts, time range, metadata of an MCAP file",
        description="What an MCAP bus log holds: channels with their schema and message "
        "count, the time range and duration, the metadata records and the attachments.",
    )
    info.add_argument("file", metavar="FILE", help="an MCAP file")
    info.set_defaults(func=cmd_info)
    rec = sub.add_parser(
        "recover",
        help="write the complete chunks of a truncated MCAP file as a complete file",
        description="Read IN from the start, keep every complete chunk (a recorder killed "
        "with kill -9 leaves a cut one at the end) and write OUT as a complete, indexed "
        "MCAP file; tells how many messages it kept.",
    )
    rec.add_argument("input", metavar="IN", help="the MCAP file to read")
    rec.add_argument("output", metavar="OUT", help="the MCAP file to write (replaced)")
    rec.set_defaults(func=cmd_recover)


def add_log_commands(subparsers: argparse._SubParsersAction) -> None:
    """Add ``log`` (with ``info`` and ``recover``) to the ``dadhil`` sub-commands."""
    log = subparsers.add_parser(
        "log",
        help="MCAP bus logs: info, recover",
        description="MCAP bus logs (python -m can.logger -f run.mcap): look into one, "
        "or make a cut one whole.",
    )
    _add_sub_commands(
        log.add_subparsers(dest="log_command", required=True, parser_class=OneLineParser)
    )
