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

The modules (docs/design.md §7)
    :mod:`~dadhil.bus.mcaplog.writer`
        :class:`McapWriter`: frames in, a chunk in the file every 50 ms, so a
        killed recorder loses at most the last 100 ms.
    :mod:`~dadhil.bus.mcaplog.reader`
        :class:`McapReader`; :func:`scan` (:class:`McapScan`) reads a cut file
        to its last complete chunk (``dadhil log recover``); :func:`open_log`.
    :mod:`~dadhil.bus.mcaplog.cdr`
        the CDR payloads of the frame topics, both ways, and the time: float
        seconds to exact integer nanoseconds (:func:`ns_from_timestamp`) and
        back (:func:`timestamp_from_ns`).
    :mod:`~dadhil.bus.mcaplog.schemas`
        the schemas, topic names and channel metadata above, and the decoded
        records' JSON schemas (:func:`message_json_schema`).
    :mod:`~dadhil.bus.mcaplog.mcapfile`
        :class:`McapFile`, the chunked MCAP file under the writer, and
        :class:`McapLogError`, the one error of the package.

Limits
    Message indexes cost 16 uncompressed bytes per message, more than a
    compressed frame (about 17 bytes), so they are off by default: the chunk
    indexes stay (with their time ranges), and readers read a chunk to find a
    topic's messages (the ``mcap`` package from 1.6, Foxglove's ``@mcap/core``
    since 2025, the Go and Rust readers). ``message_index=True`` writes them,
    for faster topic queries in long files. Each module's docstring says its
    own limits.
"""

from dadhil.bus.mcaplog.cdr import (
    frame_cdr_packer,
    frame_record_packer,
    header_frame_id,
    ns_from_timestamp,
    timestamp_from_ns,
)
from dadhil.bus.mcaplog.mcapfile import (
    DEFAULT_CHUNK_SIZE,
    DEFAULT_COMPRESSION_LEVEL,
    MAGIC,
    McapFile,
    McapLogError,
)
from dadhil.bus.mcaplog.reader import McapReader, McapScan, open_log, scan
from dadhil.bus.mcaplog.schemas import (
    E2E_REASONS,
    FD_FRAME_SCHEMA,
    FD_FRAME_SCHEMA_NAME,
    FRAME_SCHEMA,
    FRAME_SCHEMA_NAME,
    decoded_topic,
    fd_frames_topic,
    frames_topic,
    message_json_schema,
    topic_segment,
)
from dadhil.bus.mcaplog.writer import DEFAULT_FLUSH_INTERVAL_S, McapWriter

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
    "frame_cdr_packer",
    "frame_record_packer",
    "frames_topic",
    "header_frame_id",
    "message_json_schema",
    "ns_from_timestamp",
    "open_log",
    "scan",
    "timestamp_from_ns",
    "topic_segment",
]
