"""Writing ``.mcap`` bus logs: the python-can writer, and how a crash loses at most 100 ms.

:class:`McapWriter` is the python-can writer plugin (``can.Logger``,
``python -m can.logger -f run.mcap``): every frame on its channel's frame
topic, the DBC messages decoded on their own topics, and anything else through
:meth:`~McapWriter.write_json`, :meth:`~McapWriter.write_metadata` and
:meth:`~McapWriter.attach`; the layout is in the package docstring
(:mod:`dadhil.bus.mcaplog`).

Crash safety: a chunk is finished when it reaches ``chunk_size`` bytes, and a
timer thread finishes the open chunk every ``flush_interval_s`` (default 50 ms)
and hands it to the operating system, so a frame is in the file at most 50 ms
after it was written (later only if the host stalls the process): ``kill -9``
of a recorder loses at most the frames of the last 100 ms, and
:func:`~dadhil.bus.mcaplog.reader.scan` reads every complete chunk of such a
file. A crash of the host itself can lose what the kernel had not written yet
(no ``fsync``). Limits: no appending; a classic frame with more than 8 data
bytes, a timestamp outside 1970..2038 and a JSON record with NaN are refused
with :class:`~dadhil.bus.mcaplog.mcapfile.McapLogError`. Frames may come from
several threads (one lock, also taken by the timer). docs/design.md §7.
"""

from __future__ import annotations

import hashlib
import json
import platform
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, BinaryIO

import can
from can.io.generic import BinaryIOMessageWriter
from can.typechecking import StringPathLike

from dadhil.bus.mcaplog.cdr import (
    NS_PER_S,
    STAMP_SEC_MAX,
    fd_record_packer,
    frame_record_packer,
    header_frame_id,
)
from dadhil.bus.mcaplog.mcapfile import (
    DEFAULT_CHUNK_SIZE,
    DEFAULT_COMPRESSION_LEVEL,
    MESSAGE_HEAD,
    OP_MESSAGE,
    McapFile,
    McapLogError,
    library_name,
    package_version,
)
from dadhil.bus.mcaplog.schemas import (
    FD_FRAME_SCHEMA,
    FD_FRAME_SCHEMA_NAME,
    FRAME_SCHEMA,
    FRAME_SCHEMA_NAME,
    channel_metadata,
    decoded_topic,
    e2e_reason,
    fd_frames_topic,
    frames_topic,
    message_json_schema,
    topic_segment,
)
from dadhil.files import read_text
from dadhil.protocol.codec import Codec, Receiver
from dadhil.protocol.dbc import MessageSpec, default_dbc_path
from dadhil.protocol.errors import FrameError

DEFAULT_FLUSH_INTERVAL_S = 0.05
"""A chunk is finished at most this long after it started (half the 100 ms loss budget)."""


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
        self.fd_packs: dict[tuple[bytes, int], Callable[[int, can.Message, bytes], bytes]] = {}
        self.receiver: Receiver | None = None
        self.decoded: dict[str, _Decoded] = {}


class McapWriter(BinaryIOMessageWriter):
    """python-can writer of ``.mcap`` bus logs (the layout: :mod:`dadhil.bus.mcaplog`).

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
            "library": library_name(),
            "python": platform.python_version(),
            "python-can": can.__version__,
            "mcap": package_version("mcap"),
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
            nsec = round((t - sec) * 1e9)  # t - int(t) is exact (ns_from_timestamp)
        except (ValueError, OverflowError):  # NaN, infinity
            sec = nsec = -1
        if nsec >= NS_PER_S:  # the fraction rounded up to the next second
            sec, nsec = sec + 1, nsec - NS_PER_S
        if sec < 0 or nsec < 0 or sec > STAMP_SEC_MAX:
            raise McapLogError(f"timestamp {t!r}: outside 1970..2038 (ROS int32 seconds)")
        ns = sec * NS_PER_S + nsec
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
                frames_topic(bus.segment), "cdr", sid, channel_metadata(bus.channel)
            )
            bus.frames_index = self._mcap.index(bus.frames_cid)
        pack = frame_record_packer(bus.frames_cid, header_frame_id(bus.channel, tx=not rx))
        if rx:
            bus.rx_pack = pack
        else:
            bus.tx_pack = pack
        return pack

    def _fd_frame(self, bus: _Bus, ns: int, msg: can.Message) -> None:
        if not bus.fd_cid:
            sid = self._schema(FD_FRAME_SCHEMA_NAME, "ros2msg", FD_FRAME_SCHEMA)
            bus.fd_cid = self._mcap.add_channel(
                fd_frames_topic(bus.segment), "cdr", sid, channel_metadata(bus.channel)
            )
            bus.fd_index = self._mcap.index(bus.fd_cid)
        data = bytes(msg.data)
        if len(data) > 64:
            raise McapLogError(f"CAN FD frame with {len(data)} data bytes")
        fid = header_frame_id(
            bus.channel, not msg.is_rx, msg.bitrate_switch, msg.error_state_indicator
        )
        key = (fid, len(data))
        pack = bus.fd_packs.get(key)
        if pack is None:
            pack = bus.fd_packs[key] = fd_record_packer(bus.fd_cid, fid, len(data))
        record = pack(ns, msg, data)
        self._append(bus.fd_index, ns, record)

    def _decode(self, bus: _Bus, receiver: Receiver, ns: int, msg: can.Message) -> None:
        try:
            name, values = receiver.unpack(msg.arbitration_id, msg.data)
        except FrameError as exc:
            name = exc.message_name or ""
            topic = bus.decoded.get(name) or self._decoded(bus, name)
            record: dict[str, Any] = {
                "e2e": e2e_reason(exc),
                "e2e_detail": exc.detail,
            }
            if len(msg.data) == topic.length:
                record["Counter"] = topic.counter(msg.data)
            payload = json.dumps(record, separators=(",", ":")).encode()
        else:
            topic = bus.decoded.get(name) or self._decoded(bus, name)
            payload = (topic.template % (topic.counter(msg.data), *values)).encode()
        head = MESSAGE_HEAD.pack(OP_MESSAGE, 22 + len(payload), topic.cid, 0, ns, ns)
        self._append(topic.index, ns, head + payload)

    def _decoded(self, bus: _Bus, name: str) -> _Decoded:
        assert self._codec is not None
        spec = self._codec.message(name)
        schema = json.dumps(message_json_schema(spec), separators=(",", ":")).encode()
        sid = self._schema(name, "jsonschema", schema)
        topic = decoded_topic(bus.segment, name)
        cid = self._mcap.add_channel(topic, "json", sid, channel_metadata(bus.channel))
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
            head = MESSAGE_HEAD.pack(
                OP_MESSAGE, 22 + len(payload), entry[1], 0, log_time_ns, log_time_ns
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
