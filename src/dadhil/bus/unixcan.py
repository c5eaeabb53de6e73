"""python-can interface ``unixcan``: a CAN bus between processes of one host, no broker.

For hosts whose kernel has no CAN (no SocketCAN, no vcan: many containers and CI
VMs), this module lets processes of one user share a virtual CAN bus::

    bus = can.Bus(interface="unixcan", channel="bench0")
    python -m can.logger -i unixcan -c bench0

How it works. Every bus instance binds one Unix datagram socket (AF_UNIX,
SOCK_DGRAM) in the channel directory ``<base>/<channel>/`` and sends each frame
with one ``sendto`` to every other socket found there, so a frame reaches every
instance on the channel, and itself only with ``receive_own_messages=True``. The
list is cached: a join or leave bumps a counter file every instance has mapped,
and a sender rescans when it changed (no system call per frame; a newcomer gets
every frame sent after its join returned; :class:`~dadhil.bus.unixchannel.Peers`). A datagram is a
24-byte header (magic ``b"uC"``, version, sender id, sequence number, float64
timestamp) followed by a SocketCAN ``struct can_frame`` (16 bytes) or
``struct canfd_frame`` (72 bytes) in host byte order, the kind told by the
length as in SocketCAN. The timestamp of a received message is the sender's
``time.time()`` at send (the instant the frame was "on the wire"), or the
message's own timestamp with ``preserve_timestamps=True``.

Delivery. As on a CAN bus, a receiver that does not keep up loses frames and
never slows a sender. ``send`` hands each frame to every peer without waiting
(``MSG_DONTWAIT``); a peer whose kernel queue is full (it holds
``net.unix.max_dgram_qlen`` + 1 datagrams, 11 by default) misses that frame, and
only that peer. ``send`` does not raise for it and its ``timeout`` is unused: the
sender counts the drop per peer (``stats.dropped``, ``stats.dropped_by_peer``; a
warning at most once a second) and the receiver sees it as a gap in that
sender's sequence numbers (``stats.seq_gaps``, ``stats.frames_lost``) at the next
frame it gets from that sender: a sender numbers each frame once for all peers,
so a frame one peer missed is a gap there although the others got it. With
``delivery="reliable"``, for a tool that must not lose a frame it sends (e.g.
``python -m can.player -i unixcan -c bench0 --bus-kwargs delivery=reliable``),
``send`` instead waits while a peer's queue is full, up to its ``timeout`` in
total (``None``: forever, ``0``: not at all), then raises
:class:`UnixCanOperationError` naming the peers that did not get the frame (the
others did): a stopped peer stalls that sender. The mode is the sender's own: a
receiver cannot make others wait for it (a stopped tool would freeze the
controller again), so a recorder that must see every frame reads from a thread
(e.g. :class:`can.Notifier`) and checks ``stats.frames_lost``. Frames from one
sender arrive in order. A peer that leaves removes its socket file (also at
interpreter exit without ``shutdown()``); the socket of a process that died is
removed by the next sender.

Latency. ``recv`` polls the socket for ``busy_poll_us`` (default 100 us) before it
sleeps (waking a sleeping process costs tens of microseconds on a VM): a python-can
round trip takes ~20-35 us at the median so and ~80-130 us without
(``tools/bench_transport.py``), for up to ``busy_poll_us`` of CPU per empty wait. A
node's hot path uses :meth:`UnixCanBus.frame_port` instead (:mod:`dadhil.bus.port`:
no ``can.Message``, a spin only from the instant its frame is expected).

Security. The base directory must be the user's and not writable by others, channel
directories are mode 0700, sockets 0600, symbolic links are never followed (a
``*.sock`` link is not sent to: ``stats.links_ignored``), and there is no network
listener: :mod:`dadhil.bus.unixchannel` holds those rules and the channel names.

Bus load. Each frame is costed with :mod:`dadhil.bus.busload` at ``bitrate`` (and
``data_bitrate`` for FD with BRS); :attr:`UnixCanBus.stats` and :meth:`UnixCanBus.bus_load`
report what this instance saw (read them from one thread for exact counts).

Limits: one host, one user; no arbitration (frames are not reordered by ID and
there is no bus-off or error-passive state), no ACK or retransmission, and the
bit rate is used for accounting only: frames travel as fast as the host allows.
A sender's socket buffer (``SO_SNDBUF``, capped by ``net.core.wmem_max``) also
holds its frames waiting in peers' queues, so dozens of stalled peers at once
would make it drop frames for every peer.
Linux only (AF_UNIX datagram semantics and the socket-path limit of 107 bytes).
"""

from __future__ import annotations

import atexit
import contextlib
import errno
import functools
import logging
import os
import secrets
import select
import socket
import struct
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, NoReturn

import can
from can.bus import BusState, CanProtocol
from can.typechecking import AutoDetectedConfig

from dadhil.bus.busload import frame_bits
from dadhil.bus.port import SKIP_LIMIT, BusFilter, Frame, wait_frame
from dadhil.bus.unixchannel import (
    CHANNEL_RE,
    ENV_BASE_DIR,
    SOCK_SUFFIX,
    Peers,
    UnixCanInitializationError,
    UnixCanOperationError,
    default_base_dir,
    make_dir,
    unlink_if_owner,
    validate_channel,
)
from dadhil.bus.unixwire import (
    CAN_EFF_FLAG,
    CAN_EFF_MASK,
    CAN_ERR_FLAG,
    CAN_RTR_FLAG,
    CAN_SFF_MASK,
    CANFD_BRS,
    CANFD_ESI,
    CLASSIC_SIZE,
    FD_SIZE,
    FRAME_HEAD,
    HEADER_SIZE,
    MAGIC,
    VERSION,
    WIRE,
    encode,
)

__all__ = [
    "DEFAULT_BUSY_POLL_US",
    "DELIVERY_MODES",
    "ENV_BASE_DIR",
    "UnixCanBus",
    "UnixCanInitializationError",
    "UnixCanOperationError",
    "UnixCanStats",
    "default_base_dir",
    "validate_channel",
]

log = logging.getLogger(__name__)

#: Default time ``recv`` polls before it sleeps (see ``busy_poll_us``).
DEFAULT_BUSY_POLL_US = 100.0
#: Values of the ``delivery`` option: what ``send`` does when a peer's queue is full.
DELIVERY_MODES = ("drop", "reliable")

Delivery = Literal["drop", "reliable"]

_MAX_SUN_PATH = 107  # sizeof(sun_path) minus the terminating NUL
_BUF_BYTES = 4 * 1024 * 1024  # capped by net.core.{w,r}mem_max


@dataclass(frozen=True)
class UnixCanStats:
    """Traffic seen by one bus instance since it opened or since ``reset_stats()``.

    ``bits_*`` are worst-case stuffed bits with the IFS (see :mod:`dadhil.bus.busload`);
    ``busy_s`` is the bus time of every frame this instance sent or received from
    another instance, at the configured bit rates, so ``bus_load`` is the share of
    a real bus these frames would occupy.

    Losses, seen from both ends: ``dropped`` counts frames this instance sent that
    a peer did not get because its queue was full (dropped with
    ``delivery="drop"``, timed out with ``"reliable"``), ``dropped_by_peer`` the
    same per peer socket name (a peer stays listed after it leaves). ``seq_gaps``
    counts breaks in another sender's sequence numbers seen here and
    ``frames_lost`` the frames they skipped; a loss shows up at the next frame
    from the same sender. ``links_ignored`` is the number of ``*.sock`` symbolic
    links in the channel directory at the last scan (never sent to).
    """

    frames_sent: int
    frames_received: int
    bits_sent: int
    bits_received: int
    busy_s: float
    elapsed_s: float
    seq_gaps: int
    malformed: int
    peers: int
    dropped: int
    dropped_by_peer: Mapping[str, int] = field(hash=False)  # a dict: not hashable
    frames_lost: int
    links_ignored: int

    @property
    def bus_load(self) -> float:
        """``busy_s / elapsed_s`` (0.0 before any time has passed)."""
        return self.busy_s / self.elapsed_s if self.elapsed_s > 0 else 0.0


class UnixCanBus(can.BusABC):
    """A python-can bus over Unix datagram sockets; see the module docstring.

    :param channel: channel name (``[A-Za-z0-9_.-]``, at most 64 characters).
    :param receive_own_messages: also receive the frames this instance sends.
    :param fd: allow CAN FD frames (``protocol`` is then ``CanProtocol.CAN_FD``).
    :param bitrate: nominal bit rate for bus-load accounting, bit/s.
    :param data_bitrate: FD data-phase bit rate for accounting (default ``bitrate``).
    :param base_dir: directory holding the channel directories (see module docstring).
    :param preserve_timestamps: send the message's own timestamp instead of the time of send.
    :param busy_poll_us: how long ``recv`` polls the socket before it sleeps, in
        microseconds (``0``: sleep at once). Polling trades CPU time for latency.
    :param delivery: what ``send`` does when a peer's receive queue is full:
        ``"drop"`` (default, as on a CAN bus: the frame is dropped for that peer
        and counted, ``send`` never waits) or ``"reliable"`` (``send`` waits up
        to its ``timeout``, then raises; for tools that must not lose a frame
        they send). A string, so ``--bus-kwargs delivery=reliable`` works.
    :param can_filters: software filters, see :meth:`can.BusABC.set_filters`.
    :param kwargs: other python-can options (``timing`` is used for the bit rates;
        the rest are accepted and ignored).
    """

    def __init__(
        self,
        channel: Any = None,
        receive_own_messages: bool = False,
        fd: bool = False,
        bitrate: int | str | None = None,
        data_bitrate: int | str | None = None,
        base_dir: str | os.PathLike[str] | None = None,
        preserve_timestamps: bool = False,
        busy_poll_us: float | str = DEFAULT_BUSY_POLL_US,
        delivery: Delivery | str = "drop",
        can_filters: can.typechecking.CanFilters | None = None,
        **kwargs: Any,
    ) -> None:
        name = validate_channel(channel)
        timing = kwargs.get("timing")
        if bitrate is None and timing is not None:
            bitrate = getattr(timing, "nom_bitrate", None) or getattr(timing, "bitrate", None)
        if data_bitrate is None and timing is not None:
            data_bitrate = getattr(timing, "data_bitrate", None)
        self.bitrate = int(bitrate) if bitrate is not None else 1_000_000
        self.data_bitrate = int(data_bitrate) if data_bitrate is not None else self.bitrate
        if self.bitrate <= 0 or self.data_bitrate <= 0:
            raise UnixCanInitializationError(
                f"unixcan: bit rates must be positive (bitrate={self.bitrate}, "
                f"data_bitrate={self.data_bitrate})"
            )
        self.fd = bool(fd)
        self._can_protocol = CanProtocol.CAN_FD if self.fd else CanProtocol.CAN_20
        self.receive_own_messages = bool(receive_own_messages)
        self.preserve_timestamps = bool(preserve_timestamps)
        self.busy_poll_us = float(busy_poll_us)
        if self.busy_poll_us < 0:
            raise UnixCanInitializationError(
                f"unixcan: busy_poll_us must be >= 0, got {self.busy_poll_us}"
            )
        self._busy_poll_s = self.busy_poll_us * 1e-6
        mode = str(delivery).strip().lower()
        if mode not in DELIVERY_MODES:
            raise UnixCanInitializationError(
                f"unixcan: delivery must be one of {', '.join(DELIVERY_MODES)}, got {delivery!r}"
            )
        self.delivery: Delivery = "reliable" if mode == "reliable" else "drop"
        self._reliable = self.delivery == "reliable"
        self.channel_name = name

        base = os.path.abspath(os.fspath(base_dir)) if base_dir is not None else default_base_dir()
        self.base_dir = base
        self.directory = os.path.join(base, name)
        make_dir(base, private=False, parents=True)  # checked before the channel is made in it
        make_dir(self.directory, private=True, parents=False)

        self._id = secrets.randbits(32)
        self._name = f"{os.getpid()}-{self._id:08x}{SOCK_SUFFIX}"
        self.path = os.path.join(self.directory, self._name)
        if len(os.fsencode(self.path)) + 5 > _MAX_SUN_PATH:  # + 5: the ".tmp" name bound first
            raise UnixCanInitializationError(
                f"unixcan: socket path {self.path} is longer than {_MAX_SUN_PATH} bytes; "
                f"use a shorter base directory (base_dir or ${ENV_BASE_DIR})"
            )
        self._peers = Peers(self.directory, self._name, name)
        try:
            self._sock = self._open_socket()
        except BaseException:
            self._peers.close()
            raise
        self._peers.announce()  # after the socket is in place: a sender that rescans finds it
        self._closed = False
        # A program that exits without shutdown() still removes its socket file.
        self._at_exit = functools.partial(unlink_if_owner, self.path, os.getpid())
        atexit.register(self._at_exit)
        self.channel_info = f"unixcan channel {name} ({self.directory})"

        self._send_lock = threading.Lock()
        self._seq = 0
        self._snd_timeout = -1.0  # SO_SNDTIMEO value last set
        self._last_seq: dict[int, int] = {}
        self._costs: dict[int, tuple[int, float]] = {}
        self._last_warning = -1e9
        self._last_drop_warning = -1e9
        self.reset_stats()
        super().__init__(channel=name, can_filters=can_filters, **kwargs)

    def _open_socket(self) -> socket.socket:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        # Bind under a name peers ignore, then rename: a socket file that
        # appears under *.sock is always already bound, so ECONNREFUSED on it
        # can only mean its owner is gone.
        tmp = os.path.join(self.directory, f".{self._name}.tmp")
        try:
            for option in (socket.SO_SNDBUF, socket.SO_RCVBUF):
                with contextlib.suppress(OSError):
                    sock.setsockopt(socket.SOL_SOCKET, option, _BUF_BYTES)
            sock.bind(tmp)
            os.chmod(tmp, 0o600)
            os.rename(tmp, self.path)
        except OSError as exc:
            sock.close()
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise UnixCanInitializationError(
                f"unixcan: cannot bind a socket in {self.directory}: {exc.strerror or exc}"
            ) from exc
        return sock

    # --- statistics -------------------------------------------------------

    def reset_stats(self) -> None:
        """Zero the counters of :attr:`stats` and restart its clock."""
        self._t0 = time.monotonic()
        self._frames_sent = 0
        self._bits_sent = 0
        self._busy_sent = 0.0
        self._frames_received = 0
        self._bits_received = 0
        self._busy_received = 0.0
        self._seq_gaps = 0
        self._frames_lost = 0
        self._malformed = 0
        self._dropped = 0
        self._dropped_by_peer: dict[str, int] = {}

    @property
    def stats(self) -> UnixCanStats:
        """A snapshot of the traffic counters (see :class:`UnixCanStats`)."""
        return UnixCanStats(
            frames_sent=self._frames_sent,
            frames_received=self._frames_received,
            bits_sent=self._bits_sent,
            bits_received=self._bits_received,
            busy_s=self._busy_sent + self._busy_received,
            elapsed_s=time.monotonic() - self._t0,
            seq_gaps=self._seq_gaps,
            malformed=self._malformed,
            peers=len(self._peers.paths),
            dropped=self._dropped,
            dropped_by_peer=dict(self._dropped_by_peer),
            frames_lost=self._frames_lost,
            links_ignored=self._peers.links_ignored,
        )

    def bus_load(self, elapsed_s: float | None = None) -> float:
        """Share of the bus used by the frames seen, over ``elapsed_s`` seconds
        (default: since the bus opened or since :meth:`reset_stats`)."""
        busy = self._busy_sent + self._busy_received
        if elapsed_s is None:
            elapsed_s = time.monotonic() - self._t0
        return busy / elapsed_s if elapsed_s > 0 else 0.0

    def _cost(self, can_id: int, length: int, flags: int, is_fd: bool) -> tuple[int, float]:
        key = (can_id & 0xE0000000) | (flags << 8) | length | (0x10000 if is_fd else 0)
        cost = self._costs.get(key)
        if cost is None:
            bits = frame_bits(
                length,
                extended=bool(can_id & CAN_EFF_FLAG),
                fd=is_fd,
                bitrate_switch=bool(flags & CANFD_BRS),
                remote=bool(can_id & CAN_RTR_FLAG),
                error=bool(can_id & CAN_ERR_FLAG),
            )
            cost = (bits.total, bits.duration(self.bitrate, self.data_bitrate))
            self._costs[key] = cost
        return cost

    # --- peers ------------------------------------------------------------

    @property
    def peers(self) -> list[str]:
        """Socket paths of the other instances on the channel (rescanned now)."""
        with self._send_lock:
            self._peers.scan()
            return list(self._peers.paths)

    # --- send -------------------------------------------------------------

    def _encode(
        self, msg: can.Message, seq: int, timestamp: float
    ) -> tuple[bytes, tuple[int, float]]:
        """The datagram for ``msg`` and its cost (bits, bus seconds)."""
        datagram, can_id, length, flags = encode(msg, self._id, seq, timestamp, fd=self.fd)
        return datagram, self._cost(can_id, length, flags, msg.is_fd)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send ``msg`` to every instance on the channel.

        With ``delivery="drop"`` (the default) this never waits: a peer whose
        receive queue is full misses the frame, which is counted in
        :attr:`stats` (``dropped``, ``dropped_by_peer``), and ``timeout`` is unused.
        With ``delivery="reliable"`` it waits while a peer's queue is full, for at
        most ``timeout`` seconds in total (``None``: no limit, ``0``: never), then
        raises :class:`UnixCanOperationError` naming the peers that missed the frame.
        """
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        deadline = self._deadline(timeout)
        with self._send_lock:
            self._check_open()  # under the lock: shutdown() closes the peers under it
            self._seq = seq = (self._seq + 1) & 0xFFFFFFFFFFFFFFFF
            datagram, cost = self._encode(msg, seq, timestamp)
            missed = self._deliver(datagram, cost, deadline)
        if missed:
            raise self._not_delivered(missed, timeout)

    def _deadline(self, timeout: float | None) -> float | None:
        if self._reliable and timeout is not None:
            return time.monotonic() + max(timeout, 0.0)
        return None

    def _deliver(
        self, datagram: bytes, cost: tuple[int, float], deadline: float | None
    ) -> list[str]:
        """Hand ``datagram`` to every peer (under the send lock); the peers that missed
        it with ``delivery="reliable"``."""
        sock = self._sock
        missed: list[str] = []
        targets = self._peers.targets()  # Peers.drop makes a new list: safe to iterate
        if self.receive_own_messages:
            targets = [*targets, self.path]
        for path in targets:
            try:
                sock.sendto(datagram, socket.MSG_DONTWAIT, path)
            except BlockingIOError:
                if self._reliable:
                    if self._send_blocking(datagram, path, deadline):
                        continue
                    missed.append(path)
                self._count_drop(path)
            except OSError as exc:
                self._send_failed(path, exc)
        self._frames_sent += 1
        self._bits_sent += cost[0]
        self._busy_sent += cost[1]
        return missed

    def _not_delivered(self, missed: list[str], timeout: float | None) -> UnixCanOperationError:
        who = ", ".join(os.path.basename(p) for p in missed)
        return UnixCanOperationError(
            f"unixcan {self.channel_name}: frame not delivered to {who}: receive queue "
            f"full for {timeout} s (a peer is not reading)",
            error_code=errno.EAGAIN,
        )

    def _send_blocking(self, datagram: bytes, path: str, deadline: float | None) -> bool:
        """Retry a send to a full receiver until ``deadline``; False if it timed out."""
        sock = self._sock
        if deadline is None:
            wait = 0.0  # SO_SNDTIMEO 0 means block forever
        else:
            wait = deadline - time.monotonic()
            if wait <= 0:
                return False
        if wait != self._snd_timeout:
            seconds = int(wait)
            micros = max(int((wait - seconds) * 1e6), 1 if seconds == 0 and wait > 0 else 0)
            sock.setsockopt(
                socket.SOL_SOCKET, socket.SO_SNDTIMEO, struct.pack("@ll", seconds, micros)
            )
            self._snd_timeout = wait
        # The kernel sleeps in sendto until the receiver reads or SO_SNDTIMEO expires.
        try:
            sock.sendto(datagram, 0, path)
        except BlockingIOError:
            return False
        except OSError as exc:
            self._send_failed(path, exc)
        return True

    def _count_drop(self, path: str) -> None:
        """A peer missed a frame: its queue was full."""
        name = os.path.basename(path)
        by_peer = self._dropped_by_peer
        by_peer[name] = by_peer.get(name, 0) + 1
        self._dropped += 1
        if self._reliable:
            return  # send raises, naming the peer
        now = time.monotonic()
        if now - self._last_drop_warning >= 1.0:  # at most one line a second
            self._last_drop_warning = now
            log.warning(
                "unixcan %s: dropping frames for peer %s, its receive queue is full "
                "(%d dropped for it so far, %d for all peers)",
                self.channel_name,
                name,
                by_peer[name],
                self._dropped,
            )

    def _send_failed(self, path: str, exc: OSError) -> None:
        """A send to one peer failed: drop a peer that is gone, raise anything else."""
        if isinstance(exc, ConnectionRefusedError):
            self._peers.drop(path, stale=True)  # its process died: remove the stale socket
        elif isinstance(exc, FileNotFoundError):
            self._peers.drop(path, stale=False)  # it left
        else:
            raise UnixCanOperationError(
                f"unixcan: send to {path} failed: {exc.strerror or exc}", error_code=exc.errno
            ) from exc

    # --- receive ----------------------------------------------------------

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        self._check_open()
        datagram: bytes | None
        try:
            datagram = self._sock.recv(FD_SIZE + 1, socket.MSG_DONTWAIT)
        except BlockingIOError:
            datagram = self._wait_recv(timeout)
        except OSError as exc:
            self._raise_recv_error(exc)
        if datagram is None:
            return None, False
        if not datagram and self._closed:  # shutdown() from another thread
            raise UnixCanOperationError("unixcan: bus was shut down while receiving")
        return self._decode(datagram), False

    def _wait_recv(self, timeout: float | None) -> bytes | None:
        sock = self._sock
        if timeout is not None and timeout <= 0:
            return None
        if self._busy_poll_s > 0:
            # Poll for a short while before sleeping: waking a sleeping process
            # costs tens of microseconds on a virtual machine, more than a reply takes.
            spin = self._busy_poll_s if timeout is None else min(self._busy_poll_s, timeout)
            start = time.perf_counter()
            end = start + spin
            recv = sock.recv
            while time.perf_counter() < end:
                try:
                    return recv(FD_SIZE + 1, socket.MSG_DONTWAIT)
                except BlockingIOError:
                    pass
                except OSError as exc:
                    self._raise_recv_error(exc)
            if timeout is not None:
                timeout -= time.perf_counter() - start
        if timeout is None:
            try:
                datagram = sock.recv(FD_SIZE + 1)  # blocking socket: sleeps in the kernel
            except OSError as exc:
                self._raise_recv_error(exc)
            return datagram
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            # a fresh poll object per wait: one may not be polled from two threads
            poller = select.poll()
            poller.register(sock.fileno(), select.POLLIN)
            if not poller.poll(remaining * 1000.0):
                return None
            try:
                return sock.recv(FD_SIZE + 1, socket.MSG_DONTWAIT)
            except BlockingIOError:
                continue  # another thread took it
            except OSError as exc:
                self._raise_recv_error(exc)

    def _raise_recv_error(self, exc: OSError) -> NoReturn:
        if self._closed:
            raise UnixCanOperationError("unixcan: bus is shut down") from exc
        raise UnixCanOperationError(
            f"unixcan: receive failed: {exc.strerror or exc}", error_code=exc.errno
        ) from exc

    def _accept(self, datagram: bytes) -> tuple[int, int, int, float, bool, bool] | None:
        """Check and count one datagram: ``(can_id, length, flags, timestamp, is_fd, own)``,
        or None for a malformed one (counted)."""
        size = len(datagram)
        if size == CLASSIC_SIZE:
            is_fd = False
        elif size == FD_SIZE:
            is_fd = True
        else:
            self._malformed_datagram(f"{size} bytes")
            return None
        magic, version, _, sender, seq, timestamp, can_id, length, flags, _, _ = WIRE.unpack_from(
            datagram
        )
        if magic != MAGIC or version != VERSION:
            self._malformed_datagram(f"magic {magic!r} version {version}")
            return None
        if length > (64 if is_fd else 8):
            self._malformed_datagram(f"payload length {length}")
            return None
        last = self._last_seq.get(sender)
        if last is not None and seq != last + 1:
            self._sequence_gap(sender, seq, last)
        self._last_seq[sender] = seq
        own = sender == self._id
        self._frames_received += 1
        if not own:  # own frames are already counted as sent
            bits, busy = self._cost(can_id, length, flags, is_fd)
            self._bits_received += bits
            self._busy_received += busy
        return can_id, length, flags, timestamp, is_fd, own

    def _decode(self, datagram: bytes) -> can.Message | None:
        accepted = self._accept(datagram)
        if accepted is None:
            return None
        can_id, length, flags, timestamp, is_fd, own = accepted
        extended = bool(can_id & CAN_EFF_FLAG)
        error = bool(can_id & CAN_ERR_FLAG)
        remote = bool(can_id & CAN_RTR_FLAG)
        return can.Message(
            timestamp=timestamp,
            arbitration_id=can_id & (CAN_EFF_MASK if extended or error else CAN_SFF_MASK),
            is_extended_id=extended,
            is_remote_frame=remote,
            is_error_frame=error,
            channel=self.channel_name,
            dlc=length,
            data=None if remote else datagram[HEADER_SIZE + 8 : HEADER_SIZE + 8 + length],
            is_fd=is_fd,
            is_rx=not own,
            bitrate_switch=bool(flags & CANFD_BRS),
            error_state_indicator=bool(flags & CANFD_ESI),
            check=False,
        )

    def _sequence_gap(self, sender: int, seq: int, last: int) -> None:
        self._seq_gaps += 1
        lost = seq - last - 1 if seq > last else 0
        self._frames_lost += lost
        now = time.monotonic()
        if now - self._last_warning >= 1.0:  # at most one line a second
            self._last_warning = now
            log.warning(
                "unixcan %s: sequence gap from sender %08x: %d after %d, %d frames lost "
                "(%d gaps, %d frames lost so far)",
                self.channel_name,
                sender,
                seq,
                last,
                lost,
                self._seq_gaps,
                self._frames_lost,
            )

    def _malformed_datagram(self, what: str) -> None:
        self._malformed += 1
        now = time.monotonic()
        if now - self._last_warning < 1.0:
            return
        self._last_warning = now
        log.warning("unixcan %s: dropped a malformed datagram (%s)", self.channel_name, what)

    # --- python-can API ---------------------------------------------------

    def frame_port(self) -> UnixCanPort:
        """The bus's :class:`~dadhil.bus.port.FramePort` (:class:`UnixCanPort`)."""
        return UnixCanPort(self)

    def _check_open(self) -> None:
        if self._closed:
            raise UnixCanOperationError("unixcan: the bus is shut down")

    def fileno(self) -> int:
        """The receiving socket: readable when a frame is waiting (for select,
        asyncio readers and :class:`can.Notifier`)."""
        return self._sock.fileno()

    @property
    def state(self) -> BusState:
        """Always ``BusState.ACTIVE``: there are no bus errors to become passive."""
        return BusState.ACTIVE

    @state.setter
    def state(self, new_state: BusState) -> None:
        raise NotImplementedError("unixcan has no bus state to set")

    def shutdown(self) -> None:
        """Leave the channel: remove the socket file and close the socket."""
        if self._is_shutdown:
            return
        super().shutdown()
        self._closed = True
        atexit.unregister(self._at_exit)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
        with self._send_lock:
            with contextlib.suppress(OSError):
                self._peers.announce()
            self._peers.close()
        with contextlib.suppress(OSError):
            self._sock.shutdown(socket.SHUT_RDWR)  # wakes a thread blocked in recv
        self._sock.close()

    @staticmethod
    def _detect_available_configs() -> Sequence[AutoDetectedConfig]:
        """Channels that exist in the default base directory."""
        base = default_base_dir()
        try:
            with os.scandir(base) as entries:
                names = sorted(
                    e.name
                    for e in entries
                    if CHANNEL_RE.fullmatch(e.name) and e.is_dir(follow_symlinks=False)
                )
        except OSError:
            return []
        return [{"interface": "unixcan", "channel": name} for name in names]


class UnixCanPort:
    """:class:`~dadhil.bus.port.FramePort` of a unixcan bus: the hot path without ``can.Message``.

    The same socket, sequence numbers, statistics and peers as the bus's ``recv`` and
    ``send`` (the two may be mixed); the bus's python-can filters apply
    (:class:`~dadhil.bus.port.BusFilter`). A frame's timestamp is the sender's, as
    ``recv`` gives it. ``busy_poll_us`` is ``recv``'s alone: the port spins only from
    ``spin_from``. ``send_frame`` stamps the frame with ``time.time()`` (there is no
    message timestamp to preserve) and follows the bus's ``delivery`` mode.
    """

    def __init__(self, bus: UnixCanBus) -> None:
        self._bus = bus
        self._recv = bus._sock.recv
        self._fd = bus._sock.fileno()
        self._filter = BusFilter(bus)
        self._costs = [bus._cost(0, n, 0, False) for n in range(9)]

    def recv_frame(self, timeout: float | None, spin_from: float | None = None) -> Frame | None:
        """See :meth:`dadhil.bus.port.FramePort.recv_frame`."""
        bus = self._bus
        if bus._closed:
            bus._check_open()
        try:
            frame = self._poll()
            if frame is None and (timeout is None or timeout > 0):
                frame = wait_frame(self._poll, self._fd, timeout, spin_from)
        except OSError as exc:
            bus._raise_recv_error(exc)
        return frame

    def _poll(self) -> Frame | None:
        bus = self._bus
        recv = self._recv
        passes = self._filter.passes
        for _ in range(SKIP_LIMIT):
            try:
                datagram = recv(FD_SIZE + 1, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return None
            if not datagram and bus._closed:  # shutdown() from another thread
                raise UnixCanOperationError("unixcan: bus was shut down while receiving")
            accepted = bus._accept(datagram)
            if accepted is None:
                continue
            can_id, length, _, timestamp, _, _ = accepted
            if can_id & (CAN_RTR_FLAG | CAN_ERR_FLAG):
                continue
            if can_id & CAN_EFF_FLAG:
                ident = can_id & (CAN_EFF_FLAG | CAN_EFF_MASK)
            else:
                ident = can_id & CAN_SFF_MASK
            if passes(ident):
                return ident, datagram[HEADER_SIZE + 8 : HEADER_SIZE + 8 + length], timestamp
        return None

    def send_frame(self, arbitration_id: int, data: bytes, timeout: float | None = None) -> None:
        """See :meth:`dadhil.bus.port.FramePort.send_frame`."""
        n = len(data)
        if not 0 <= arbitration_id <= CAN_SFF_MASK:
            raise UnixCanOperationError(f"unixcan: 11-bit ID out of range: {arbitration_id:#x}")
        if n > 8:
            raise UnixCanOperationError(f"unixcan: classic CAN payload of {n} bytes (max 8)")
        bus = self._bus
        timestamp = time.time()
        deadline = bus._deadline(timeout) if bus._reliable else None
        with bus._send_lock:
            if bus._closed:
                bus._check_open()
            bus._seq = seq = (bus._seq + 1) & 0xFFFFFFFFFFFFFFFF
            datagram = FRAME_HEAD.pack(
                MAGIC,
                VERSION,
                0,
                bus._id,
                seq,
                timestamp,
                arbitration_id,
                n,
                data if type(data) is bytes else bytes(data),
            )
            missed = bus._deliver(datagram, self._costs[n], deadline)
        if missed:
            raise bus._not_delivered(missed, timeout)
