"""A node's hot path to the bus: frames as ``(id, data, timestamp)``, no ``can.Message``.

python-can's ``bus.recv`` / ``bus.send`` build and read a :class:`can.Message` per
frame: on a slow host that is most of a node's cycle (a unixcan receive cost 22-26 us
against 2-3 us for the system call). :func:`frame_port` gives a bus's
:class:`FramePort` instead; python-can's API of the same bus (``recv``, ``send``,
filters, iteration, notifiers) stays as it is, and the two may be mixed.

* unixcan: the bus's own port (:meth:`dadhil.bus.unixcan.UnixCanBus.frame_port`): its
  socket, its statistics (``stats`` counts the port's frames as ``recv`` would), the
  sender's timestamp.
* python-can's ``socketcan``: :class:`SocketcanPort` on ``bus.socket``, the kernel's
  receive time (``SO_TIMESTAMPNS``, which python-can sets) and the kernel filters
  python-can installed by ``set_filters`` (software filters only where the kernel
  refused them, as python-can does); a raw ``send`` of the 16-byte ``can_frame``.
* anything else (python-can's ``virtual``, ``slcan``, ...): :class:`GenericPort` over
  ``bus.recv`` / ``bus.send``, with the same semantics.

Frames. A standard frame's ID is its 11-bit ID; an extended frame's is its 29-bit ID
with :data:`EXTENDED` (SocketCAN's ``CAN_EFF_FLAG``, bit 31) set, so the two kinds never
alias (an extended 0x101 is not a DRV1_CMD). CAN FD data frames come as data frames
(payload up to 64 bytes); remote and error frames, malformed datagrams (counted by the
bus where ``recv`` counts them) and frames the bus's filters reject are skipped,
never raised. ``recv_frame`` follows the filters the bus has at the moment
(``bus.set_filters`` at any time, ``can_filters`` at open). ``send_frame`` sends one
standard data frame of 0 to 8 bytes. Limits: one thread receiving per port; the
ports assume Linux (``select`` with microsecond timeouts, SocketCAN's ABI).
Design notes: docs/design.md §1 (the bus package).
"""

from __future__ import annotations

import math
import select
import socket
import struct
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import can

from dadhil.errors import BusError

__all__ = [
    "EXTENDED",
    "BusFilter",
    "Frame",
    "FramePort",
    "FramePortError",
    "GenericPort",
    "SocketcanPort",
    "frame_port",
    "wait_frame",
    "wait_readable",
]

EXTENDED = 0x80000000
"""Set in a frame's ID when it is an extended (29-bit) frame (SocketCAN's ``CAN_EFF_FLAG``)."""
SFF_MASK = 0x7FF
EFF_MASK = 0x1FFFFFFF
RTR_FLAG = 0x40000000
ERR_FLAG = 0x20000000
SKIP_LIMIT = 64
"""Frames a port skips (filtered, malformed, error or remote) before it looks at the
clock again: a flood of foreign frames cannot hold ``recv_frame`` past its timeout."""

_ANY = object()  # a filter without "extended": both kinds
Frame = tuple[int, bytes, float]
"""``(arbitration_id, data, timestamp)``: see the module docstring for the ID."""


class FramePortError(can.CanOperationError, BusError):
    """A frame a port cannot send (an ID or a length out of range)."""


class FramePort(Protocol):
    """Frames in and out of one bus without :class:`can.Message` (see the module docstring)."""

    def recv_frame(self, timeout: float | None, spin_from: float | None = None) -> Frame | None:
        """(arbitration_id, data, timestamp [s, time.time() clock]) of the next frame that
        passes the bus's filters (standard and extended data frames as python-can's recv
        would return them, an extended ID with :data:`EXTENDED` set; error and remote
        frames skipped), None at the timeout (``None``: no limit, ``0``: only what is
        waiting). spin_from: a time.perf_counter() instant from which to busy-poll
        instead of blocking in the kernel (the frame is expected soon after it); None:
        never spin. Before spin_from the wait blocks in the kernel."""
        ...

    def send_frame(self, arbitration_id: int, data: bytes, timeout: float | None = None) -> None:
        """A standard (11-bit) data frame; raises can.CanError (python-can's) where bus.send
        would, and for an ID above 0x7FF or more than 8 bytes."""
        ...


def frame_port(bus: can.BusABC) -> FramePort:
    """The bus's own fast port where it has one (unixcan, SocketCAN), else a generic
    adapter over bus.recv/bus.send (python-can's virtual bus, slcan, anything else),
    with the same semantics."""
    own = getattr(bus, "frame_port", None)
    if callable(own):
        port: FramePort = own()
        return port
    socketcan = sys.modules.get("can.interfaces.socketcan.socketcan")  # loaded if bus is one
    if (
        socketcan is not None
        and isinstance(bus, socketcan.SocketcanBus)
        and bus.channel  # "" (every interface): a send needs the message's channel
    ):
        return SocketcanPort(bus)
    return GenericPort(bus)


class BusFilter:
    """The bus's current python-can filters as a test of a port's frame ID.

    Compiled again whenever ``bus.filters`` is another object (``set_filters``
    replaces it). Exact filters (a full mask and ``extended`` given, as the codec's
    ``can_filters()``) become one set lookup; anything else is matched as python-can's
    ``BusABC._matches_filters`` does.
    """

    def __init__(self, bus: can.BusABC) -> None:
        self._bus = bus
        self._source: object = None
        self._exact: frozenset[int] | None = None
        self._masks: tuple[tuple[int, int, object], ...] = ()

    def passes(self, ident: int) -> bool:
        filters = self._bus.filters
        if filters is None:
            return True
        if filters is not self._source:
            self._compile(filters)
        if self._exact is not None:
            return ident in self._exact
        extended = bool(ident & EXTENDED)
        arbitration_id = ident & EFF_MASK
        for can_id, mask, want in self._masks:
            if (want is _ANY or want == extended) and (can_id ^ arbitration_id) & mask == 0:
                return True
        return False

    def _compile(self, filters: Sequence[Any]) -> None:
        masks = tuple(
            (int(f["can_id"]), int(f["can_mask"]), f.get("extended", _ANY)) for f in filters
        )
        self._exact = _exact_ids(masks)
        self._masks = masks
        self._source = filters


def _exact_ids(masks: Sequence[tuple[int, int, object]]) -> frozenset[int] | None:
    """The IDs (as a port gives them) the filters pass, if each passes one ID of one kind."""
    ids = set()
    for can_id, mask, want in masks:
        width = EFF_MASK if want is True else SFF_MASK
        if (want is not True and want is not False) or mask & width != width:
            return None
        if can_id & mask & ~width == 0:  # else it matches no frame of that kind
            ids.add((can_id & width) | (EXTENDED if want else 0))
    return frozenset(ids)


def wait_readable(fd: int, seconds: float | None) -> None:
    """Block until ``fd`` is readable or ``seconds`` passed (None: no limit).

    ``select``: microsecond timeouts (``poll`` rounds up to whole milliseconds, which
    would oversleep a ``spin_from`` a few hundred microseconds ahead); ``poll`` only
    for a descriptor beyond ``select``'s 1024.
    """
    if seconds is not None and seconds <= 0:
        return
    if fd < 1024:
        select.select((fd,), (), (), seconds)
    else:
        poller = select.poll()
        poller.register(fd, select.POLLIN)
        poller.poll(None if seconds is None else math.ceil(seconds * 1000.0))


def wait_frame(
    poll: Callable[[], Frame | None], fd: int, timeout: float | None, spin_from: float | None
) -> Frame | None:
    """A port's wait: ``poll()`` (the next frame waiting, never blocking) until it gives
    a frame or ``timeout`` passed, blocking in the kernel on ``fd`` before ``spin_from``
    and polling without a pause from then on."""
    clock = time.perf_counter
    now = clock()
    deadline = None if timeout is None else now + timeout
    while True:
        if spin_from is None or now < spin_from:
            wake = deadline
            if spin_from is not None and (wake is None or spin_from < wake):
                wake = spin_from
            wait_readable(fd, None if wake is None else wake - now)
        frame = poll()
        if frame is not None:
            return frame
        now = clock()
        if deadline is not None and now >= deadline:
            return None


class GenericPort:
    """:class:`FramePort` over ``bus.recv`` / ``bus.send`` for a bus without a port of its own.

    As fast as python-can's API (it is that API): its worth is the one interface.
    Before ``spin_from`` it waits in ``bus.recv(timeout)``, from then on in
    ``bus.recv(0)`` without a pause; a bus that cannot wait shorter than its own
    granularity (a thread's queue) keeps it.
    """

    def __init__(self, bus: can.BusABC) -> None:
        self._bus = bus

    def recv_frame(self, timeout: float | None, spin_from: float | None = None) -> Frame | None:
        recv = self._bus.recv
        clock = time.perf_counter
        deadline = None if timeout is None else clock() + timeout
        while True:
            now = clock()
            if spin_from is not None and now >= spin_from:
                wait: float | None = 0.0
            else:
                wait = None if deadline is None else max(deadline - now, 0.0)
                if spin_from is not None and (wait is None or spin_from - now < wait):
                    wait = spin_from - now
            msg = recv(wait)
            if msg is not None and not (msg.is_error_frame or msg.is_remote_frame):
                ident = msg.arbitration_id
                if msg.is_extended_id:
                    ident = (ident & EFF_MASK) | EXTENDED
                return ident, bytes(msg.data), msg.timestamp
            if deadline is not None and clock() >= deadline:
                return None

    def send_frame(self, arbitration_id: int, data: bytes, timeout: float | None = None) -> None:
        _check_frame(arbitration_id, data)
        msg = can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=data)
        self._bus.send(msg, timeout)


def _check_frame(arbitration_id: int, data: bytes) -> None:
    if not 0 <= arbitration_id <= SFF_MASK:
        raise FramePortError(f"send_frame: 11-bit ID out of range: {arbitration_id:#x}")
    if len(data) > 8:
        raise FramePortError(f"send_frame: classic CAN payload of {len(data)} bytes (max 8)")


# linux/can.h: struct can_frame / canfd_frame
_CAN_MTU = 16
_CANFD_MTU = 72
_HEAD = struct.Struct("=IB")  # can_id, len
_CAN_FRAME = struct.Struct("=IB3x8s")
_TIMESPEC = struct.Struct("@ll")
_SO_TIMESTAMPNS = 35  # asm-generic/socket.h (not in Python's socket module)
_ANCILLARY = socket.CMSG_SPACE(_TIMESPEC.size)
_FD_PADDED = [can.util.dlc2len(can.util.len2dlc(n)) for n in range(65)]


class SocketcanPort:
    """:class:`FramePort` on python-can's ``socketcan`` bus: ``recvmsg``, ``send`` on its socket.

    The timestamp is the kernel's receive time (``SO_TIMESTAMPNS`` ancillary data, as
    ``bus.recv`` reads it; ``time.time()`` if the kernel gave none). Filters are the
    kernel's, set by python-can's ``set_filters`` on this socket; only if the kernel
    refused them (python-can then filters in software) does the port test them too.
    ``send_frame`` fails at once when the socket's send buffer is full and
    ``timeout`` is None or 0, as ``bus.send`` does, else waits up to ``timeout``.
    ``malformed`` counts frames of an impossible size or length (skipped).
    """

    def __init__(self, bus: can.BusABC) -> None:
        self._bus = bus
        sock: socket.socket = bus.socket  # type: ignore[attr-defined]
        self._sock = sock
        self._fd = sock.fileno()
        self._recvmsg = sock.recvmsg
        self._filter = BusFilter(bus)
        self.malformed = 0

    def recv_frame(self, timeout: float | None, spin_from: float | None = None) -> Frame | None:
        try:
            frame = self._poll()
            if frame is None and (timeout is None or timeout > 0):
                frame = wait_frame(self._poll, self._fd, timeout, spin_from)
        except OSError as exc:  # the socket closed, the interface went down
            raise can.CanOperationError(f"Failed to receive: {exc.strerror}", exc.errno) from exc
        return frame

    def _poll(self) -> Frame | None:
        recvmsg = self._recvmsg
        bus = self._bus
        for _ in range(SKIP_LIMIT):
            try:
                cf, ancillary, _flags, _addr = recvmsg(_CANFD_MTU, _ANCILLARY, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return None
            size = len(cf)
            if size != _CAN_MTU and size != _CANFD_MTU:
                self.malformed += 1
                continue
            can_id, length = _HEAD.unpack_from(cf)
            if can_id & (RTR_FLAG | ERR_FLAG):
                continue
            if size == _CAN_MTU:
                if length > 8:
                    self.malformed += 1
                    continue
            elif length > 64:
                self.malformed += 1
                continue
            else:
                length = _FD_PADDED[length]  # as python-can reads an odd FD length
            ident = (can_id & (EXTENDED | EFF_MASK)) if can_id & EXTENDED else can_id & SFF_MASK
            if not bus._is_filtered and not self._filter.passes(ident):  # type: ignore[attr-defined]
                continue
            timestamp = None
            for level, kind, data in ancillary:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= 16:
                    seconds, nanoseconds = _TIMESPEC.unpack_from(data)
                    timestamp = seconds + nanoseconds * 1e-9
            return ident, cf[8 : 8 + length], time.time() if timestamp is None else timestamp
        return None

    def send_frame(self, arbitration_id: int, data: bytes, timeout: float | None = None) -> None:
        _check_frame(arbitration_id, data)
        frame = _CAN_FRAME.pack(arbitration_id, len(data), bytes(data))
        try:
            try:
                self._sock.send(frame, socket.MSG_DONTWAIT)
            except BlockingIOError:
                self._send_waiting(frame, timeout)
        except OSError as exc:
            raise can.CanOperationError(f"Failed to transmit: {exc.strerror}", exc.errno) from exc

    def _send_waiting(self, frame: bytes, timeout: float | None) -> None:
        deadline = time.monotonic() + (timeout or 0.0)
        while (left := deadline - time.monotonic()) > 0:
            if select.select((), (self._fd,), (), left)[1]:
                try:
                    self._sock.send(frame, socket.MSG_DONTWAIT)
                    return
                except BlockingIOError:
                    continue
        raise can.CanOperationError("Transmit buffer full")
