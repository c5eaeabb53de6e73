"""How many bits, and how much bus time, one CAN frame costs on the wire.

Pure functions for bus-load accounting: given the shape of a frame (payload
length, identifier format, classic or FD, bit-rate switch) they return its
length in bits and its duration at given bit rates, so that a 1 Mbit/s budget
can be checked without hardware (the ``unixcan`` interface uses them for its
statistics). No clock, no I/O.

Classic CAN (Davis, Burns, Bril, Lukkien, "Controller Area Network (CAN)
schedulability analysis: refuted, revisited and revised", Real-Time Systems
35, 2007, eq. 1), for a payload of ``n`` bytes::

    unstuffed   = g + 8 n + 13        g = 34 (11-bit ID), 54 (29-bit ID)
    stuff bits  = floor((g + 8 n - 1) / 4)           (worst case)

``g + 8 n`` is the stuffed region (SOF up to the end of the CRC: 34 + 8 n bits
for a base frame, 54 + 8 n for an extended frame); the 13 others are CRC
delimiter, ACK slot, ACK delimiter, 7-bit EOF and the 3-bit intermission (IFS).
So an 8-byte base frame is 44 + 64 = 108 bits, 111 with the IFS, and at most
111 + 24 = 135 bits with worst-case stuffing; an 8-byte extended frame 131 and
160. A remote frame carries no data field (``n = 0`` whatever its DLC).

CAN FD (ISO 11898-1:2015), an approximation that is exact in the field lengths
but simplified in two places:

* arbitration phase, nominal rate: SOF, ID, RRS, IDE, FDF, res, BRS = 17 bits
  (base) or 36 bits (extended: SOF, ID 11, SRR, IDE, ID 18, RRS, FDF, res, BRS);
* data phase, data rate if BRS is set: ESI + DLC + 8 n (5 + 8 n), stuff count
  (4), CRC (17 bits up to 16 bytes, 21 above), fixed stuff bits (one before
  the stuff count and one every 4 bits after: 6 or 7) and the CRC delimiter
  (the real switch back happens at its sample point; it is counted whole in
  the data phase);
* tail, nominal rate: ACK slot, ACK delimiter, EOF (7) and IFS (3) = 12 bits;
* worst-case dynamic stuff bits over SOF..end of data, ``floor((L - 1) / 4)``
  with ``L = arbitration + 5 + 8 n``, split so that ``floor((A - 1) / 4)`` fall
  in the arbitration phase (``A`` its length) and the rest in the data phase.

An error frame (a SocketCAN-style error report) is costed as the worst-case
error frame: 6-bit error flag, up to 6 bits of superposed flags, 8-bit
delimiter and the 3-bit IFS, 23 bits at the nominal rate.

Limits: bit-exact worst case only; the real stuffing depends on the bits sent,
overload frames and retransmissions are not modelled, nor is the FD payload
padding beyond the length given (pass the padded length, e.g. 12 for 10 bytes).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import can

#: Intermission (inter-frame space) between two frames, in bits.
IFS_BITS = 3
#: Worst-case error frame: 6 flag + 6 superposed flag + 8 delimiter + 3 IFS.
ERROR_FRAME_BITS = 23
#: Valid CAN FD payload lengths, in bytes.
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)

_CLASSIC_TAIL = 10  # CRC delimiter, ACK slot, ACK delimiter, EOF (7)
_FD_TAIL = 9  # ACK slot, ACK delimiter, EOF (7)


@dataclass(frozen=True)
class FrameBits:
    """Length of one frame: bits at the nominal rate and bits at the data rate.

    ``data`` is non-zero only for CAN FD frames with the bit-rate switch set;
    every other bit of a frame travels at the nominal (arbitration) rate.
    """

    nominal: int
    data: int = 0

    @property
    def total(self) -> int:
        """All bits of the frame, whatever their rate."""
        return self.nominal + self.data

    def duration(self, bitrate: float, data_bitrate: float | None = None) -> float:
        """Time on the bus in seconds, at ``bitrate`` (and ``data_bitrate`` for the
        data phase; defaults to ``bitrate``)."""
        if bitrate <= 0:
            raise ValueError(f"bitrate must be positive, got {bitrate}")
        rate = bitrate if data_bitrate is None else data_bitrate
        if rate <= 0:
            raise ValueError(f"data_bitrate must be positive, got {data_bitrate}")
        return self.nominal / bitrate + self.data / rate


def _check_length(n: int, maximum: int) -> None:
    if not 0 <= n <= maximum:
        raise ValueError(f"payload length must be within 0..{maximum} bytes, got {n}")


def classic_frame_bits(
    n: int,
    extended: bool = False,
    *,
    remote: bool = False,
    worst_case_stuffing: bool = True,
    include_ifs: bool = True,
) -> int:
    """Bits of a classic CAN data or remote frame with an ``n``-byte payload.

    ``g + 8 n + 13 + floor((g + 8 n - 1) / 4)`` with ``g`` = 34 (11-bit ID) or
    54 (29-bit ID); the stuffing term only if ``worst_case_stuffing``, and 3 bits
    less without the IFS. A remote frame has no data field (``n`` is ignored).
    """
    _check_length(n, 8)
    g = 54 if extended else 34
    stuffed_region = g + (0 if remote else 8 * n)
    bits = stuffed_region + _CLASSIC_TAIL
    if worst_case_stuffing:
        bits += (stuffed_region - 1) // 4
    if include_ifs:
        bits += IFS_BITS
    return bits


def fd_frame_bits(
    n: int,
    extended: bool = False,
    *,
    bitrate_switch: bool = False,
    worst_case_stuffing: bool = True,
    include_ifs: bool = True,
) -> FrameBits:
    """Bits of a CAN FD frame with an ``n``-byte payload (``n`` in :data:`FD_LENGTHS`).

    See the module docstring for the field lengths and the approximation. With
    ``bitrate_switch`` the data phase is returned in :attr:`FrameBits.data`,
    otherwise every bit is nominal.
    """
    if n not in FD_LENGTHS:
        raise ValueError(f"CAN FD payload length must be one of {FD_LENGTHS}, got {n}")
    arbitration = 36 if extended else 17
    data_stuffed = 5 + 8 * n  # ESI, DLC, data
    crc = 17 if n <= 16 else 21
    fixed_stuff = -(-(4 + crc) // 4)  # ceil: one before the stuff count, one every 4 bits
    data_phase = data_stuffed + 4 + crc + fixed_stuff + 1  # + CRC delimiter
    nominal = arbitration + _FD_TAIL + (IFS_BITS if include_ifs else 0)
    if worst_case_stuffing:
        arbitration_stuff = (arbitration - 1) // 4
        total_stuff = (arbitration + data_stuffed - 1) // 4
        nominal += arbitration_stuff
        data_phase += total_stuff - arbitration_stuff
    if bitrate_switch:
        return FrameBits(nominal=nominal, data=data_phase)
    return FrameBits(nominal=nominal + data_phase)


def frame_bits(
    n: int,
    *,
    extended: bool = False,
    fd: bool = False,
    bitrate_switch: bool = False,
    remote: bool = False,
    error: bool = False,
    worst_case_stuffing: bool = True,
) -> FrameBits:
    """Bits of any frame a python-can ``Message`` can describe, IFS included.

    Dispatches to :func:`classic_frame_bits`, :func:`fd_frame_bits` or
    :data:`ERROR_FRAME_BITS`. ``n`` is the payload length in bytes (for FD,
    rounded up to the next valid FD length as a controller pads it).
    """
    if error:
        return FrameBits(nominal=ERROR_FRAME_BITS)
    if fd:
        _check_length(n, 64)
        padded = next(length for length in FD_LENGTHS if length >= n)
        return fd_frame_bits(
            padded,
            extended,
            bitrate_switch=bitrate_switch,
            worst_case_stuffing=worst_case_stuffing,
        )
    return FrameBits(
        nominal=classic_frame_bits(
            n, extended, remote=remote, worst_case_stuffing=worst_case_stuffing
        )
    )


def message_bits(msg: can.Message) -> FrameBits:
    """:func:`frame_bits` of a python-can Message: its length, ID kind, FD, RTR, error flags."""
    return frame_bits(
        len(msg.data),
        extended=msg.is_extended_id,
        fd=msg.is_fd,
        bitrate_switch=msg.bitrate_switch,
        remote=msg.is_remote_frame,
        error=msg.is_error_frame,
    )


def bus_load(busy_s: float, elapsed_s: float) -> float:
    """Fraction of ``elapsed_s`` during which the bus carried frames (``busy_s``).

    1.0 means saturated; above 1.0 the offered traffic could not fit on a real bus.
    """
    if elapsed_s <= 0:
        raise ValueError(f"elapsed time must be positive, got {elapsed_s}")
    return busy_s / elapsed_s
