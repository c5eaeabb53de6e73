"""A USB-CAN adapter of the LAWICEL "slcan" kind, emulated on a pseudo-terminal.

Bench rigs often reach their CAN bus through a USB serial-line adapter (CANable,
LAWICEL CANUSB, ...) that speaks the ASCII slcan protocol; python-can drives one
with ``-i slcan -c /dev/ttyACM0``. This module stands in for such an adapter on
a host that has none, so that path runs for real: python-can's stock ``slcan``
interface and pyserial open a pseudo-terminal whose other end is bridged to any
python-can bus (``unixcan`` on this project's machines)::

    python -m dadhil.bus.slcan_adapter -i unixcan -c bench0 --link /tmp/ttyCAN0
    python -m dadhil run -i slcan -c /tmp/ttyCAN0 --bus-kwargs sleep_after_open=0

Two parts, as in the rest of dadhil:

* :class:`SlcanProtocol`, the pure core: bytes from the host go in
  (:meth:`SlcanProtocol.feed`), the reply bytes and the frames to put on the
  bus come out (:class:`Reply`); a frame from the bus goes in
  (:meth:`SlcanProtocol.from_bus`), the line to send to the host comes out while
  the channel is open. No clock, no file, no bus.
* :class:`SlcanAdapter`, the shell: a pseudo-terminal in raw mode (no echo, no
  line editing, so bytes pass unchanged), an optional symbolic link to its
  slave (``/dev/pts/N``), and a single-threaded ``select`` loop between the
  terminal and the bus. :func:`main` is the command line.

The commands, and where real adapters differ. Lines end in CR; LF and CR-LF are
accepted too (one line end each). The answer is CR for success and BELL (0x07)
for a refused or malformed line (counted in :class:`SlcanStats`, never raised).

* ``Sn`` (n = 0..8: 10k, 20k, 50k, 100k, 125k, 250k, 500k, 800k/750k, 1M; 9:
  83.3k as CANable firmware has it) and ``sXXYY`` (SJA1000 BTR0/BTR1) set the
  bit rate, only while the channel is closed (BELL when open, as LAWICEL).
* ``O`` opens, ``L`` opens listen-only (frames are received, sending one gets
  BELL), ``C`` closes. LAWICEL adapters refuse ``O`` until a bit rate was set;
  CANable firmware opens at a default bit rate. The default here is CANable's
  behaviour with a default of 1 Mbit/s (``default_bitrate``, the rate of this
  project's bus), because python-can sends no ``S`` command when no bit rate is
  given (``dadhil run -i slcan`` without ``-b``); ``default_bitrate=None`` is
  LAWICEL's refusal. ``O`` on a channel already open in the same mode and ``C``
  on a closed one answer CR (CANable; LAWICEL answers BELL): python-can sends
  ``C`` first and, given a bit rate, ``O`` twice (``C``, ``S8``, an empty
  line, ``O``, ``O``).
* ``tIIILDD..``, ``TIIIIIIIILDD..``, ``rIIIL``, ``RIIIIIIIIL`` send a frame
  while open; the answer is ``z`` CR (standard ID) or ``Z`` CR (extended), as
  LAWICEL adapters answer (CANable answers a bare CR; python-can reads either
  and ignores both). Hex digits may be upper or lower case; the length must be
  exact. CAN FD lines (``d``, ``D``, ``b``, ``B``) get BELL: this is a classic
  CAN adapter, and FD or error frames from the bus are not passed to the host
  (counted as ``bus_skipped``).
* ``V`` answers ``V`` + 4 digits (``V1013``), ``N`` ``N`` + 4 characters
  (``NA123``), ``F`` (status flags, open only) ``F00``; ``Z0``/``Z1`` (closed
  only) turns off/on the 4-hex-digit millisecond timestamp (0..59999) LAWICEL
  appends to received frames, taken here from the frame's own timestamp.
* An empty line answers CR (hosts send a few CRs to flush the adapter's input).

What python-can's ``slcan`` needs (python-can 4.6): it never waits for an
answer; its reader splits what it reads at CR and BELL and parses only lines
starting with a frame letter, so ``z``/``Z``/CR/BELL answers are skipped, and a
timestamp after the data is ignored.

Limits: one channel, no arbitration or bus errors (``F`` always reports 00);
the bit rate is not enforced on the bus side: a host that opens at a rate other
than the shell's ``bus_bitrate`` only gets a warning in the log, where a real bus
would see error frames. Frames for a host that stopped reading are kept up to
64 KiB, then dropped and counted (``serial_dropped``), as a real adapter's
buffer overflows. The shell keeps the terminal's slave open itself, so a host
may close and reopen the port. Linux (and other POSIX hosts with ``openpty``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import logging
import os
import re
import select
import stat
import sys
import tty
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import can

from dadhil.bus.shell import install_stop_handlers, open_bus
from dadhil.errors import BusError, DadhilError
from dadhil.options import (
    EXIT_FAULT,
    EXIT_OK,
    EXIT_USAGE,
    OneLineParser,
    add_bus_arguments,
    bus_kwargs,
)

__all__ = [
    "BELL",
    "BITRATES",
    "OK",
    "Reply",
    "SlcanAdapter",
    "SlcanProtocol",
    "SlcanStats",
    "encode_frame",
    "main",
    "parse_frame",
]

log = logging.getLogger(__name__)

OK: Final = b"\r"
BELL: Final = b"\x07"

#: ``Sn`` command digit -> bit rate, bit/s (LAWICEL S0..S8; S9 as CANable firmware).
BITRATES: Final = {
    "0": 10_000,
    "1": 20_000,
    "2": 50_000,
    "3": 100_000,
    "4": 125_000,
    "5": 250_000,
    "6": 500_000,
    "7": 800_000,  # LAWICEL's S7; python-can calls it 750000, CANable firmware too
    "8": 1_000_000,
    "9": 83_300,
}

# Longer than any classic-CAN line (T + 8 + 1 + 16 + 4 = 30 characters):
# beyond this the line is garbage, however it ends.
_MAX_LINE = 64
_PENDING_LIMIT = 64 * 1024  # bytes kept for a host that does not read
_BUS_BATCH = 64  # bus frames handled before the terminal is looked at again
_HEX = re.compile(rb"[0-9A-Fa-f]*")
_FRAME_KINDS = {  # letter -> (ID digits, extended, remote)
    ord("t"): (3, False, False),
    ord("T"): (8, True, False),
    ord("r"): (3, False, True),
    ord("R"): (8, True, True),
}


class Mode(enum.Enum):
    """The channel state: closed, open, or open listen-only."""

    CLOSED = "closed"
    OPEN = "open"
    LISTEN = "listen"


@dataclass(frozen=True)
class Reply:
    """What one :meth:`SlcanProtocol.feed` call produced.

    ``out``: bytes to write to the host (answers, in order); ``frames``: frames
    to put on the CAN bus, in the order the host sent them.
    """

    out: bytes
    frames: tuple[can.Message, ...]


@dataclass(frozen=True)
class SlcanStats:
    """Counters of one adapter since it was made.

    ``lines``: command lines handled; ``errors``: BELL answers (of which
    ``malformed`` were lines that are not a command at all, e.g. bad hex, a
    wrong length, an unknown letter, an over-long line); ``frames_to_bus`` and
    ``frames_to_host``: frames passed each way; ``bus_skipped``: bus frames the
    protocol cannot carry (CAN FD, error frames); the shell adds
    ``serial_dropped`` (frames for a host that stopped reading) and
    ``bus_send_errors`` (frames the bus refused).
    """

    lines: int = 0
    errors: int = 0
    malformed: int = 0
    frames_to_bus: int = 0
    frames_to_host: int = 0
    bus_skipped: int = 0
    serial_dropped: int = 0
    bus_send_errors: int = 0


def _is_hex(text: bytes) -> bool:
    # int(x, 16) alone would also take "+1", " 1" and "1_0"
    return _HEX.fullmatch(text) is not None


def parse_frame(line: bytes) -> can.Message | None:
    """A ``t``/``T``/``r``/``R`` line (no line end) as a message, or None if malformed.

    The length must be exact: ID digits, one DLC digit 0..8, then 2 hex digits
    per data byte for a data frame and nothing for a remote frame.
    """
    if not line or line[0] not in _FRAME_KINDS:
        return None
    id_digits, extended, remote = _FRAME_KINDS[line[0]]
    head = 1 + id_digits
    if len(line) < head + 1:
        return None
    ident, dlc_char = line[1:head], line[head : head + 1]
    if not _is_hex(ident) or not b"0" <= dlc_char <= b"8":
        return None
    arbitration_id = int(ident, 16)
    if arbitration_id > (0x1FFFFFFF if extended else 0x7FF):
        return None
    dlc = int(dlc_char)
    payload = line[head + 1 :]
    if remote:
        if payload:
            return None
        data = b""
    else:
        if len(payload) != 2 * dlc or not _is_hex(payload):
            return None
        data = bytes.fromhex(payload.decode("ascii"))
    return can.Message(
        arbitration_id=arbitration_id,
        is_extended_id=extended,
        is_remote_frame=remote,
        dlc=dlc,
        data=data,
        timestamp=0.0,  # the shell's bus stamps it when sent
    )


def encode_frame(msg: can.Message, *, timestamp: bool = False) -> bytes | None:
    """The slcan line (CR included) for a classic frame, or None if slcan cannot carry it.

    CAN FD and error frames have no classic slcan line. With ``timestamp`` the
    frame's own ``msg.timestamp`` is appended as LAWICEL does: milliseconds
    modulo 60000, four hex digits.
    """
    if msg.is_fd or msg.is_error_frame:
        return None
    limit = 0x1FFFFFFF if msg.is_extended_id else 0x7FF
    if not 0 <= msg.arbitration_id <= limit:
        return None
    width = 8 if msg.is_extended_id else 3
    if msg.is_remote_frame:
        if not 0 <= msg.dlc <= 8:
            return None
        letter = "R" if msg.is_extended_id else "r"
        line = f"{letter}{msg.arbitration_id:0{width}X}{msg.dlc:d}"
    else:
        data = bytes(msg.data)
        if len(data) > 8:
            return None
        letter = "T" if msg.is_extended_id else "t"
        line = f"{letter}{msg.arbitration_id:0{width}X}{len(data):d}{data.hex().upper()}"
    if timestamp:
        line += f"{int(msg.timestamp * 1000.0) % 60000:04X}"
    return line.encode("ascii") + OK


class SlcanProtocol:
    """The adapter's LAWICEL command interpreter: bytes in, answers and frames out.

    Pure: the only state is the channel's (mode, bit rate, timestamps) and the
    partial line not yet ended. See the module docstring for the commands.

    :param version: the 4 characters after ``V`` (hardware and software version).
    :param serial_number: the 4 characters after ``N``.
    :param default_bitrate: the bit rate ``O`` opens at when no ``S``/``s`` came
        first (CANable firmware); None refuses ``O`` then (LAWICEL).
    """

    def __init__(
        self,
        *,
        version: str = "1013",
        serial_number: str = "A123",
        default_bitrate: int | None = 1_000_000,
    ) -> None:
        for name, value in (("version", version), ("serial_number", serial_number)):
            if len(value) != 4 or not value.isascii() or not value.isalnum():
                raise BusError(f"slcan adapter: {name} {value!r}: expected 4 letters or digits")
        self._version = b"V" + version.encode("ascii") + OK
        self._serial = b"N" + serial_number.encode("ascii") + OK
        self.mode = Mode.CLOSED
        self.bitrate: int | None = default_bitrate
        self.btr: str | None = None  # BTR0/BTR1 of an ``s`` command, hex
        self.timestamps = False
        self._partial = bytearray()
        self._overlong = False
        self._after_cr = False
        self._lines = 0
        self._errors = 0
        self._malformed = 0
        self._to_bus = 0
        self._to_host = 0
        self._skipped = 0

    @property
    def is_open(self) -> bool:
        """True while frames pass (open or listen-only)."""
        return self.mode is not Mode.CLOSED

    def stats(self) -> SlcanStats:
        """The counters so far (the shell's own ones left 0)."""
        return SlcanStats(
            lines=self._lines,
            errors=self._errors,
            malformed=self._malformed,
            frames_to_bus=self._to_bus,
            frames_to_host=self._to_host,
            bus_skipped=self._skipped,
        )

    def feed(self, data: bytes) -> Reply:
        """Handle the bytes the host wrote; a line may span calls."""
        out = bytearray()
        frames: list[can.Message] = []
        for byte in data:
            if byte in (0x0D, 0x0A):
                if byte == 0x0A and self._after_cr:
                    self._after_cr = False  # the LF of a CR-LF: the line already ended
                    continue
                self._after_cr = byte == 0x0D
                out += self._end_line(frames)
                continue
            self._after_cr = False
            if len(self._partial) < _MAX_LINE:
                self._partial.append(byte)
            else:
                self._overlong = True
        return Reply(bytes(out), tuple(frames))

    def from_bus(self, msg: can.Message) -> bytes:
        """The bytes to send the host for a frame seen on the bus (empty while closed)."""
        if not self.is_open:
            return b""
        line = encode_frame(msg, timestamp=self.timestamps)
        if line is None:
            self._skipped += 1
            return b""
        self._to_host += 1
        return line

    # --- commands ------------------------------------------------------------

    def _end_line(self, frames: list[can.Message]) -> bytes:
        line = bytes(self._partial)
        self._partial.clear()
        overlong, self._overlong = self._overlong, False
        self._lines += 1
        if overlong:
            return self._malformed_line()
        if not line:
            return OK
        letter = line[0]
        if letter in _FRAME_KINDS:
            return self._frame(line, frames)
        handler = _COMMANDS.get(letter)
        if handler is None:
            return self._malformed_line()  # unknown letter, CAN FD lines among them
        return handler(self, line[1:])

    def _refuse(self) -> bytes:
        self._errors += 1
        return BELL

    def _malformed_line(self) -> bytes:
        self._malformed += 1
        return self._refuse()

    def _frame(self, line: bytes, frames: list[can.Message]) -> bytes:
        msg = parse_frame(line)
        if msg is None:
            return self._malformed_line()
        if self.mode is not Mode.OPEN:  # closed, or listen-only: nothing may be sent
            return self._refuse()
        frames.append(msg)
        self._to_bus += 1
        return b"Z\r" if msg.is_extended_id else b"z\r"

    def _open(self, args: bytes, mode: Mode) -> bytes:
        if args:
            return self._malformed_line()
        if self.mode is mode:
            return OK
        if self.mode is not Mode.CLOSED or (self.bitrate is None and self.btr is None):
            return self._refuse()
        self.mode = mode
        return OK

    def _cmd_open(self, args: bytes) -> bytes:
        return self._open(args, Mode.OPEN)

    def _cmd_listen(self, args: bytes) -> bytes:
        return self._open(args, Mode.LISTEN)

    def _cmd_close(self, args: bytes) -> bytes:
        if args:
            return self._malformed_line()
        self.mode = Mode.CLOSED
        return OK

    def _cmd_bitrate(self, args: bytes) -> bytes:
        rate = BITRATES.get(args.decode("ascii", "replace"))
        if rate is None:
            return self._malformed_line()
        if self.is_open:
            return self._refuse()
        self.bitrate, self.btr = rate, None
        return OK

    def _cmd_btr(self, args: bytes) -> bytes:
        if len(args) != 4 or not _is_hex(args):
            return self._malformed_line()
        if self.is_open:
            return self._refuse()
        self.bitrate, self.btr = None, args.decode("ascii").upper()
        return OK

    def _cmd_version(self, args: bytes) -> bytes:
        return self._malformed_line() if args else self._version

    def _cmd_serial(self, args: bytes) -> bytes:
        return self._malformed_line() if args else self._serial

    def _cmd_flags(self, args: bytes) -> bytes:
        if args:
            return self._malformed_line()
        return b"F00\r" if self.is_open else self._refuse()

    def _cmd_timestamps(self, args: bytes) -> bytes:
        if args not in (b"0", b"1"):
            return self._malformed_line()
        if self.is_open:
            return self._refuse()
        self.timestamps = args == b"1"
        return OK


_COMMANDS = {
    ord("O"): SlcanProtocol._cmd_open,
    ord("L"): SlcanProtocol._cmd_listen,
    ord("C"): SlcanProtocol._cmd_close,
    ord("S"): SlcanProtocol._cmd_bitrate,
    ord("s"): SlcanProtocol._cmd_btr,
    ord("V"): SlcanProtocol._cmd_version,
    ord("N"): SlcanProtocol._cmd_serial,
    ord("F"): SlcanProtocol._cmd_flags,
    ord("Z"): SlcanProtocol._cmd_timestamps,
}


class SlcanAdapter:
    """An slcan adapter on a new pseudo-terminal, bridged to ``bus``.

    :param bus: the CAN bus on the adapter's far side (not shut down here).
    :param link: also make a symbolic link to the terminal at this path
        (replacing a link already there, never another kind of file; removed at
        :meth:`close` if it still points to this terminal).
    :param protocol: the command interpreter (default :class:`SlcanProtocol()`).
    :param bus_bitrate: the bus's bit rate: a host opening at another one is
        warned about in the log (None: no check).

    :meth:`serve` runs the bridge until :meth:`stop` (safe from a signal
    handler or another thread); use as a context manager to close the terminal.
    """

    def __init__(
        self,
        bus: can.BusABC,
        *,
        link: str | os.PathLike[str] | None = None,
        protocol: SlcanProtocol | None = None,
        bus_bitrate: int | None = None,
    ) -> None:
        self.bus = bus
        self.protocol = protocol or SlcanProtocol()
        self.bus_bitrate = bus_bitrate
        self._master, self._slave = os.openpty()
        # Raw: no echo, no CR->LF mapping, no line buffering. The slave stays
        # open here so a host may close and reopen the port without EIO.
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        self._pending = bytearray()
        self._dropped = 0
        self._send_errors = 0
        self._stopped = False
        self.link: str | None = None
        try:
            if link is not None:
                self._make_link(os.fspath(link))
        except BaseException:
            self._close_fds()
            raise

    def _make_link(self, link: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            if not stat.S_ISLNK(os.lstat(link).st_mode):
                raise BusError(f"slcan adapter: --link {link}: exists and is not a symbolic link")
        tmp = f"{link}.{os.getpid()}.tmp"
        try:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            os.symlink(self.path, tmp)
            os.replace(tmp, link)  # atomic: a host never sees the link missing
        except OSError as exc:
            raise BusError(f"slcan adapter: --link {link}: {exc.strerror or exc}") from None
        self.link = link

    def stats(self) -> SlcanStats:
        """The protocol's counters and the shell's."""
        return dataclasses.replace(
            self.protocol.stats(),
            serial_dropped=self._dropped,
            bus_send_errors=self._send_errors,
        )

    def stop(self) -> None:
        """Make :meth:`serve` return (async-signal and thread safe)."""
        self._stopped = True
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")

    def serve(self) -> None:
        """Bridge terminal and bus until :meth:`stop`.

        One thread, one ``select`` over the terminal, the bus's ``fileno()``
        and a wake-up pipe; a bus without ``fileno()`` is polled every
        millisecond instead.
        """
        try:
            bus_fd: int | None = self.bus.fileno()
        except NotImplementedError:
            bus_fd = None
        readers = [self._master, self._wake_r] + ([] if bus_fd is None else [bus_fd])
        wait = 1.0 if bus_fd is not None else 0.001
        while not self._stopped:
            writers = [self._master] if self._pending else []
            ready, writable, _ = select.select(readers, writers, [], wait)
            if self._master in ready:
                self._from_host()
            if bus_fd is None or bus_fd in ready:
                self._from_bus()
            if self._pending and (writable or ready):
                self._flush()

    def _from_host(self) -> None:
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # EIO cannot happen while we hold the slave; be safe anyway
            return
        was_open = self.protocol.is_open
        reply = self.protocol.feed(data)
        if not was_open and self.protocol.is_open:
            self._check_bitrate()
        for msg in reply.frames:
            try:
                self.bus.send(msg)
            except can.CanError as exc:
                self._send_errors += 1
                log.warning("slcan adapter: the bus refused a frame: %s", exc)
        self._queue(reply.out)

    def _from_bus(self) -> None:
        # a bounded batch: a busy bus must not starve the host's commands
        for _ in range(_BUS_BATCH):
            msg = self.bus.recv(0)
            if msg is None:
                return
            line = self.protocol.from_bus(msg)
            if line:
                self._queue(line, frame=True)

    def _check_bitrate(self) -> None:
        host = self.protocol.bitrate
        if self.bus_bitrate and host and host != self.bus_bitrate:
            log.warning(
                "slcan adapter: the host opened at %d bit/s, the bus runs at %d bit/s "
                "(a real bus would see only error frames)",
                host,
                self.bus_bitrate,
            )

    def _queue(self, data: bytes, *, frame: bool = False) -> None:
        if not data:
            return
        if frame and len(self._pending) + len(data) > _PENDING_LIMIT:
            self._dropped += 1  # the host stopped reading: its buffer overflows
            return
        self._pending += data
        self._flush()

    def _flush(self) -> None:
        try:
            written = os.write(self._master, self._pending)
        except (BlockingIOError, InterruptedError):
            return
        del self._pending[:written]

    def _close_fds(self) -> None:
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def close(self) -> None:
        """Remove the link (if still ours) and close the terminal."""
        if self.link is not None:
            with contextlib.suppress(OSError):
                if os.readlink(self.link) == self.path:
                    os.unlink(self.link)
            self.link = None
        self._close_fds()

    def __enter__(self) -> SlcanAdapter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _parser() -> OneLineParser:
    parser = OneLineParser(
        prog="python -m dadhil.bus.slcan_adapter",
        description=(
            "Emulate a USB-CAN adapter speaking slcan (LAWICEL) on a pseudo-terminal, "
            "bridged to a python-can bus. Prints the terminal's path, runs until Ctrl-C."
        ),
    )
    add_bus_arguments(parser, required=True)
    parser.add_argument("--link", metavar="PATH", help="also make a symbolic link to the terminal")
    parser.add_argument(
        "--serial-number", default="A123", metavar="XXXX", help="the answer to N (default A123)"
    )
    parser.add_argument(
        "--strict-open",
        action="store_true",
        help="refuse O until a bit rate is set, as LAWICEL adapters do "
        "(default: open at 1 Mbit/s, as CANable firmware opens at its default)",
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; see ``-h``. Exit 0 after Ctrl-C, 2 for bad input, 1 if the bus fails."""
    parser = _parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    try:
        protocol = SlcanProtocol(
            serial_number=args.serial_number,
            default_bitrate=None if args.strict_open else 1_000_000,
        )
        bus = open_bus(args.interface, args.channel, args.bitrate, **bus_kwargs(args.bus_kwargs))
    except DadhilError as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        try:
            adapter = SlcanAdapter(
                bus, link=args.link, protocol=protocol, bus_bitrate=args.bitrate or 1_000_000
            )
        except DadhilError as exc:
            print(f"{parser.prog}: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
        with adapter:
            print(adapter.path, flush=True)  # the one line a script reads
            where = f" (link {adapter.link})" if adapter.link else ""
            print(
                f"slcan adapter on {adapter.path}{where} <-> -i {args.interface} -c {args.channel}",
                file=sys.stderr,
                flush=True,
            )
            restore = install_stop_handlers(lambda _name: adapter.stop())
            try:
                adapter.serve()
            except (can.CanError, DadhilError, OSError) as exc:
                print(f"{parser.prog}: bus failed: {exc}", file=sys.stderr)
                return EXIT_FAULT
            finally:
                restore()
            s = adapter.stats()
            print(
                f"slcan adapter: {s.frames_to_bus} frames to the bus, {s.frames_to_host} to the "
                f"host, {s.errors} refused ({s.malformed} malformed), {s.serial_dropped} dropped",
                file=sys.stderr,
            )
    finally:
        bus.shutdown()
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
