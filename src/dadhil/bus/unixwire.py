"""The unixcan datagram: a 24-byte header and a SocketCAN frame (docs/design.md §1).

A datagram is a header (magic ``b"uC"``, version, reserved, sender id, sequence
number, float64 timestamp) followed by a SocketCAN ``struct can_frame`` (16 bytes)
or ``struct canfd_frame`` (72 bytes) in host byte order, the kind told by the
length as in SocketCAN. :func:`encode` makes one of a python-can message; the bus
(:mod:`dadhil.bus.unixcan`) sends, receives and checks them. Pure: no socket.
"""

from __future__ import annotations

import struct

import can

from dadhil.bus.unixchannel import UnixCanOperationError

# SocketCAN constants (linux/can.h)
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_SFF_MASK = 0x000007FF
CAN_EFF_MASK = 0x1FFFFFFF
CANFD_BRS = 0x01
CANFD_ESI = 0x02
CANFD_FDF = 0x04

MAGIC = b"uC"
VERSION = 1
# header: magic, version, reserved, sender id, sequence, timestamp;
# then can_frame / canfd_frame head: can_id, len, flags (__pad), __res0, len8_dlc/__res1
WIRE = struct.Struct("=2sBBIQdIBBBB")
HEADER_SIZE = 24
CLASSIC_SIZE = HEADER_SIZE + 16
FD_SIZE = HEADER_SIZE + 72
ZEROS = bytes(64)
FD_PADDED = [can.util.dlc2len(can.util.len2dlc(length)) for length in range(65)]
FRAME_HEAD = struct.Struct("=2sBBIQdIB3x8s")  # a classic frame's whole datagram


def encode(
    msg: can.Message, sender: int, seq: int, timestamp: float, *, fd: bool
) -> tuple[bytes, int, int, int]:
    """``(datagram, can_id with its flags, length, FD flags)`` of ``msg`` from ``sender``.

    Raises UnixCanOperationError for an ID or a payload out of range, or an FD frame
    on a bus opened without ``fd``.
    """
    can_id = msg.arbitration_id
    if msg.is_extended_id or msg.is_error_frame:
        if not 0 <= can_id <= CAN_EFF_MASK:
            raise UnixCanOperationError(f"unixcan: 29-bit ID out of range: {can_id:#x}")
        if msg.is_extended_id:
            can_id |= CAN_EFF_FLAG
    elif not 0 <= can_id <= CAN_SFF_MASK:
        raise UnixCanOperationError(
            f"unixcan: 11-bit ID out of range: {can_id:#x} (set is_extended_id=True?)"
        )
    if msg.is_remote_frame:
        can_id |= CAN_RTR_FLAG
    if msg.is_error_frame:
        can_id |= CAN_ERR_FLAG
    data = msg.data
    n = len(data)
    if msg.is_fd:
        if not fd:
            raise UnixCanOperationError("unixcan: CAN FD frame on a bus opened without fd=True")
        if n > 64:
            raise UnixCanOperationError(f"unixcan: CAN FD payload of {n} bytes (max 64)")
        length = FD_PADDED[n]
        flags = CANFD_FDF
        if msg.bitrate_switch:
            flags |= CANFD_BRS
        if msg.error_state_indicator:
            flags |= CANFD_ESI
        pad = 64 - n
    else:
        if n > 8:
            raise UnixCanOperationError(f"unixcan: classic CAN payload of {n} bytes (max 8)")
        length = min(msg.dlc, 8) if msg.is_remote_frame else n
        flags = 0
        pad = 8 - n
    head = WIRE.pack(MAGIC, VERSION, 0, sender, seq, timestamp, can_id, length, flags, 0, 0)
    return head + bytes(data) + ZEROS[:pad], can_id, length, flags
