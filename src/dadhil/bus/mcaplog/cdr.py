"""The CDR payloads of the frame topics, and the time they are stamped with.

Encodes and decodes the ROS 2 messages the frame topics carry:
``can_msgs/msg/Frame`` (classic frames) and ``ros2_socketcan_msgs/msg/FdFrame``
(CAN FD), plain CDR, little-endian, with the flags ROS lacks in
``header.frame_id`` (:func:`header_frame_id`). The writer's packers pack the
whole MCAP ``Message`` record in one ``struct`` call (the hot path); they check
nothing, their caller does.

Time: a python-can timestamp (float seconds) becomes an integer of nanoseconds
(:func:`ns_from_timestamp`, exact to the nanosecond: no rounding through a float
product), used as the MCAP ``log_time`` and ``publish_time`` and as the ROS
``header.stamp``. Reading it back (:func:`timestamp_from_ns`) gives the same
float for any timestamp from ``2**23`` s (1970-04-08) on, where floats are more
than 1 ns apart, and the nearest float to the nanosecond before that (a
monotonic clock). ``header.stamp`` has ``int32`` seconds: 1970..2038 only.
The recording: docs/design.md §7.
"""

from __future__ import annotations

import struct
from collections.abc import Callable

import can

from dadhil.bus.mcaplog.mcapfile import MESSAGE_HEAD, OP_MESSAGE, McapLogError

NS_PER_S = 1_000_000_000
STAMP_SEC_MAX = 2**31 - 1
"""The last second of ``header.stamp`` (ROS ``int32`` seconds: 2038-01-19)."""

CanChannel = str | int | None
"""A python-can channel as a log gives it back."""

_CDR_LE = b"\x00\x01\x00\x00"  # encapsulation: plain CDR, little-endian, no options


# --------------------------------------------------------------------------- time


def ns_from_timestamp(timestamp: float) -> int:
    """Integer nanoseconds of a python-can timestamp (float seconds), rounded to the nearest.

    ``timestamp - int(timestamp)`` is exact for any float >= 0, so only the
    fraction is multiplied: the product ``timestamp * 1e9`` would already have
    lost up to 128 ns at today's epoch times.
    """
    s = int(timestamp)
    return s * NS_PER_S + round((timestamp - s) * 1e9)


def timestamp_from_ns(ns: int) -> float:
    """The float seconds nearest to ``ns`` nanoseconds (integer true division rounds once)."""
    return ns / NS_PER_S


# --------------------------------------------------------------------------- frame_id


def header_frame_id(channel: object, tx: bool, brs: bool = False, esi: bool = False) -> bytes:
    """The ``header.frame_id`` of a frame: its channel, then its flags (``b"bench0 tx"``)."""
    words = ["" if channel is None else str(channel)]
    words += [w for w, on in (("tx", tx), ("brs", brs), ("esi", esi)) if on]
    return " ".join(words).strip().encode()


def frame_flags(frame_id: str, channel: CanChannel) -> set[str]:
    """The flags (``tx``, ``brs``, ``esi``) of a ``header.frame_id`` on ``channel``."""
    name = "" if channel is None else str(channel)
    rest = frame_id[len(name) :] if frame_id.startswith(name) else frame_id
    return set(rest.split())


# --------------------------------------------------------------------------- encoding


def _frame_cdr_format(n: int) -> str:
    """``struct`` format of a ``can_msgs/msg/Frame`` CDR payload whose frame_id has ``n`` bytes
    with its NUL: encapsulation, stamp, frame_id, then the body 4-aligned (CDR strings
    count their NUL; the body starts after the string length at offset 8)."""
    return f"4siII{n}s{-n % 4}xI???B8s"


def frame_record_packer(cid: int, frame_id: bytes) -> Callable[..., bytes]:
    """``pack(ns, sec, nsec, msg)``: the whole ``Message`` record of a classic frame.

    The MCAP record (opcode, length, channel ``cid``, sequence 0, log and
    publish time ``ns``) and its ``can_msgs/msg/Frame`` CDR payload (stamp
    ``sec``/``nsec``, ``frame_id``) in one ``struct`` call: what the writer
    (:meth:`~dadhil.bus.mcaplog.writer.McapWriter.on_message_received`) appends
    with :meth:`~dadhil.bus.mcaplog.mcapfile.McapFile.append`.
    """
    n = len(frame_id) + 1
    s = struct.Struct(MESSAGE_HEAD.format + _frame_cdr_format(n))
    length = s.size - 9
    pack = s.pack

    def pack_frame(ns: int, sec: int, nsec: int, msg: can.Message) -> bytes:
        return pack(
            OP_MESSAGE,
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


def frame_cdr_packer(channel: object, tx: bool) -> Callable[[int, can.Message], bytes]:
    """``pack(ns, msg)``: the ``can_msgs/msg/Frame`` CDR payload of a classic frame, alone.

    The bytes :func:`frame_record_packer` puts after the MCAP record head (it
    packs them, and the head is dropped), for a frame on ``channel`` (``tx``:
    this host sent it), stamped ``ns``: for a live sink (:mod:`dadhil.node.live`)
    that sends the payload without the record. Like that packer it checks
    nothing: ``ns`` must be in 1970..2038 (ROS ``int32`` seconds, else
    :class:`struct.error`) and ``msg`` a classic frame (more than 8 data bytes
    are cut to 8 by ``8s``): the caller checks.
    """
    pack = frame_record_packer(0, header_frame_id(channel, tx))
    head = MESSAGE_HEAD.size

    def pack_cdr(ns: int, msg: can.Message) -> bytes:
        sec, nsec = divmod(ns, NS_PER_S)
        return pack(0, sec, nsec, msg)[head:]  # log time 0: only the stamp is range-checked

    return pack_cdr


def fd_record_packer(
    cid: int, frame_id: bytes, size: int
) -> Callable[[int, can.Message, bytes], bytes]:
    """``pack(ns, msg, data)``: the whole ``Message`` record of a CAN FD frame.

    As :func:`frame_record_packer`, for ``ros2_socketcan_msgs/msg/FdFrame`` with
    ``size`` data bytes (``data``, the frame's bytes; at most 64).
    """
    n = len(frame_id) + 1
    pad = -n % 4
    # id at a 4-aligned offset, 3 one-byte fields, 1 byte to align the sequence length
    s = struct.Struct(f"{MESSAGE_HEAD.format}4siII{n}s{pad}xI??BxI{size}s")
    length = s.size - 9
    pack = s.pack

    def pack_fd(ns: int, msg: can.Message, data: bytes) -> bytes:
        sec, nsec = divmod(ns, NS_PER_S)
        return pack(
            OP_MESSAGE,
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
            msg.is_extended_id,
            msg.is_error_frame,
            msg.dlc,
            size,
            data,
        )

    return pack_fd


# --------------------------------------------------------------------------- decoding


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
    return sec * NS_PER_S + nsec, frame_id, p


def frame_message(data: bytes, channel: CanChannel, log_time: int) -> can.Message:
    """The python-can message of a ``can_msgs/msg/Frame`` CDR payload logged at ``log_time``."""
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
        is_rx="tx" not in frame_flags(frame_id, channel),
    )


def fd_message(data: bytes, channel: CanChannel, log_time: int) -> can.Message:
    """The python-can message of a ``ros2_socketcan_msgs/msg/FdFrame`` CDR payload."""
    _, frame_id, p = _cdr_header(data)
    arbitration_id, ext, err, length = _FD_TAIL.unpack_from(data, p)
    q = p + _FD_TAIL.size
    q += -(q - 4) % 4
    (n,) = struct.unpack_from("<I", data, q)
    flags = frame_flags(frame_id, channel)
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
