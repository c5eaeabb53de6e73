"""``dadhil replay``: an MCAP bus log sent back onto a CAN bus with its recorded timing.

What it is for
    ``dadhil replay run.mcap -i unixcan -c bench0`` sends the raw frames of a
    recording (the ``/can/<channel>/frames`` and ``fd_frames`` topics of
    :mod:`dadhil.bus.mcaplog`) in the order they were logged, each at its
    recorded offset from the first frame divided by ``--speed``. ``--ids``
    keeps only the given arbitration IDs; ``--exclude-node CTRL`` leaves out
    every frame the DBC says CTRL sent, so the rig's side of a log can drive a
    live controller; ``--loop`` plays the file again and again until Ctrl-C.
    At the end (also after Ctrl-C or SIGTERM, which stop between two frames)
    it reports the frames sent and the timing error, the instant ``send`` was
    called minus the scheduled instant, p50/p99/max in microseconds, printed
    and with ``--json``.

Shape
    The schedule is pure (:func:`build_schedule`: which frames, at which
    offsets, from the frames of a file; no clock, no bus) and is what the unit
    tests check; :func:`replay` is the shell that waits and sends, and
    :func:`cmd_replay` the command (reads the file, opens the bus, reports).

Which frames, at which instants
    A file recorded on several bus channels is replayed one channel at a time:
    the only one, else the one ``--source-channel NAME`` names. Error frames
    are not sent (a bus does not transmit them as frames); remote and CAN FD
    frames are. Offsets are taken from the first frame of the channel before
    any filter, so a filtered replay keeps the timing its frames had in the
    recording. The sender of a frame is the DBC's transmitter of its ID; for a
    message with several senders and a ``Source`` signal (ESTOP) it is the node
    ``Source`` names; a frame is left out by ``--exclude-node`` when every node
    that may have sent it is excluded (an ID unknown to the DBC, or an ESTOP
    from ``EXTERNAL``, is always replayed). With ``--loop``, one pass lasts the
    channel's recorded span plus its median frame interval, so periodic
    traffic keeps its period across the seam. ``--speed max`` (or ``0``) sends
    as fast as the bus takes the frames, with no timing figures.

Timing
    Each frame is waited for by sleeping until :data:`SPIN_S` (300 us,
    ``--spin-us``) before its instant and spinning on :func:`time.perf_counter`
    for the rest, with 1 ns timer slack and the garbage collector paused: the
    sleep's overshoot (p99 about 20 us, max 30 us measured on the 2-core VM of
    ``tools/bench_replay.py``) ends inside the spin, so a frame goes out within
    a microsecond of its instant unless the host stalls the process. A longer
    spin (1.5 ms) was measured worse there, not better: at 1 kHz it keeps a
    core busy all the time (7-10 s of CPU per 10 s, against 3 s), and the
    scheduler then preempts the replayer for its receiver and other processes
    more often (interleaved 10 s runs at 1 kHz with a receiver: p99 above
    0.4 ms in 4 of 5 runs with the 1.5 ms spin, in 2 of 7 with 300 us). A frame
    that is late (the host stalled the process) is sent at once and the
    schedule is kept, not shifted: a stall shows up as large errors of the
    frames after it, never as a drift of the whole replay.

Limits
    The whole file is read into memory before the first frame goes out (a
    truncated or damaged file is refused, naming ``dadhil log recover``).
    One output bus; frames keep the IDs, flags and payloads of the file (the
    E2E counters and CRCs are the recorded ones, so a receiver sees a counter
    jump at each seam of a ``--loop``). The timing error does not include the
    time ``send`` itself takes, nor what happens after the frame leaves this
    process. The timing errors of a replay are kept in memory (8 bytes a frame).

Wiring and exit status
    :func:`add_replay_command` adds ``replay`` to the ``dadhil`` sub-commands;
    :func:`main` (``python -m dadhil.app.replay FILE ...``) runs it alone, with
    the same one-line errors. A replay that ends, or is stopped by Ctrl-C or
    SIGTERM, exits 0 after its report; bad input (a missing, garbage, truncated
    or non-MCAP file, a bad option value, a filter that leaves nothing) and a
    send that fails are one line ``dadhil: error: ...`` and exit 2.
"""

from __future__ import annotations

import argparse
import array
import gc
import sys
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from dadhil.app.cmdline import command_main
from dadhil.bus.mcaplog import McapLogError, McapReader, open_log, scan
from dadhil.bus.shell import install_stop_handlers, lower_timer_slack, open_bus
from dadhil.bus.timing import summary_us
from dadhil.errors import BusError, DadhilError
from dadhil.options import EXIT_OK, add_bus_arguments, bus_kwargs, number
from dadhil.protocol.codec import Codec
from dadhil.protocol.dbc import SOURCE_SIGNAL, MessageSpec

__all__ = [
    "SPEED_MAX",
    "SPIN_S",
    "ReplayError",
    "ReplayReport",
    "Schedule",
    "Skipped",
    "add_replay_command",
    "build_schedule",
    "cmd_replay",
    "main",
    "parse_ids",
    "parse_speed",
    "read_frames",
    "replay",
    "senders_of",
]

SPEED_MAX = 0.0
"""``--speed max``: no waiting between frames."""
SPIN_S = 0.0003
"""Spin this long before each frame's instant, sleep before that (``--spin-us``)."""
MAX_SPEED = 1000.0
_SLEEP_SLICE_S = 0.1  # the longest sleep between two looks at the stop flag (Ctrl-C latency)
_MAX_ID = 0x1FFFFFFF
_NS = 1_000_000_000


class ReplayError(DadhilError):
    """A log cannot be replayed as asked (names the option or the file, and the reason)."""


# --------------------------------------------------------------------------- option values


def parse_speed(text: str) -> float:
    """An argparse ``type``: ``max`` or ``0`` (as fast as possible), else a factor in (0, 1000]."""
    if text.strip().lower() == "max":
        return SPEED_MAX
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number or max") from None
    if not (value == SPEED_MAX or 0 < value <= MAX_SPEED):  # also refuses nan and inf
        raise argparse.ArgumentTypeError(
            f"{text}: out of range, allowed (0, {MAX_SPEED:g}], or 0 / max for no waiting"
        )
    return value


def parse_ids(text: str) -> frozenset[int]:
    """An argparse ``type``: comma-separated CAN IDs, hex (``0x181``) or decimal (``385``)."""
    ids: set[int] = set()
    for word in text.split(","):
        item = word.strip()
        try:
            value = int(item, 16) if item.lower().startswith("0x") else int(item, 10)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{item!r}: expected a CAN ID, hex (0x181) or decimal (385)"
            ) from None
        if not 0 <= value <= _MAX_ID:
            raise argparse.ArgumentTypeError(f"{item}: out of range, allowed 0..0x1FFFFFFF")
        ids.add(value)
    return frozenset(ids)


# --------------------------------------------------------------------------- the schedule (pure)


def senders_of(spec: MessageSpec, data: bytes | bytearray) -> frozenset[str]:
    """The nodes that may have sent a frame of ``spec`` with payload ``data``.

    The DBC's transmitters; for a message with several and a ``Source`` signal,
    the node its value names (an empty set for a source that is no node,
    ``EXTERNAL``, or a payload too short to carry it).
    """
    if not spec.per_source_e2e:
        return spec.senders
    sig = spec.signals[SOURCE_SIGNAL]
    if len(data) * 8 < sig.start + sig.length:
        return frozenset()
    raw = (int.from_bytes(data, "little") >> sig.start) & ((1 << sig.length) - 1)
    name = (sig.choices or {}).get(raw)
    return frozenset({name}) if name in spec.senders else frozenset()


@dataclass(frozen=True)
class Skipped:
    """Frames of the file that a pass does not send, by reason."""

    other_channels: int = 0
    error_frames: int = 0
    by_id: int = 0
    by_node: int = 0

    def to_dict(self) -> dict[str, int]:
        return {
            "other_channels": self.other_channels,
            "error_frames": self.error_frames,
            "by_id": self.by_id,
            "by_node": self.by_node,
        }


@dataclass(frozen=True)
class Schedule:
    """What one replay sends: frames, their offsets from the start, passes.

    ``offsets_ns[k]`` is the instant of ``messages[k]`` after the start of a
    pass, already divided by the speed (all 0 for :data:`SPEED_MAX`);
    ``pass_ns`` is how long a pass lasts when ``loop`` is set (pass ``p``
    starts at ``p * pass_ns``).
    """

    channel: str
    messages: tuple[can.Message, ...]
    offsets_ns: tuple[int, ...]
    pass_ns: int
    loop: bool
    speed: float
    skipped: Skipped = field(default_factory=Skipped)

    def __len__(self) -> int:
        return len(self.messages)

    def events(self) -> Iterator[tuple[int, can.Message]]:
        """``(offset_ns from the start, message)`` in sending order; endless with ``loop``."""
        start = 0
        while True:
            for offset, msg in zip(self.offsets_ns, self.messages, strict=True):
                yield start + offset, msg
            if not self.loop:
                return
            start += self.pass_ns


def _channel_name(msg: can.Message) -> str:
    return "" if msg.channel is None else str(msg.channel)


def _pick_channel(frames: Sequence[tuple[int, can.Message]], wanted: str | None, name: str) -> str:
    channels = sorted({_channel_name(m) for _, m in frames})
    listed = ", ".join(repr(c) for c in channels)
    if wanted is not None:
        if wanted not in channels:
            raise ReplayError(f"--source-channel {wanted!r}: not in {name} (channels: {listed})")
        return wanted
    if len(channels) > 1:
        raise ReplayError(
            f"{name} holds frames of {len(channels)} channels ({listed}): "
            "give --source-channel NAME"
        )
    return channels[0]


def build_schedule(
    frames: Sequence[tuple[int, can.Message]],
    *,
    name: str = "the log",
    speed: float = 1.0,
    loop: bool = False,
    ids: Iterable[int] | None = None,
    exclude_nodes: Iterable[str] = (),
    source_channel: str | None = None,
    codec: Codec | None = None,
) -> Schedule:
    """The schedule of a replay of ``frames`` (``(log_time_ns, message)`` in file order).

    Args:
        frames: what :func:`read_frames` (or :meth:`McapReader.frames`) gives.
        name: names the file in errors.
        speed: time factor (2: twice as fast), or :data:`SPEED_MAX`.
        loop: play the frames again and again.
        ids: arbitration IDs to keep (None: all).
        exclude_nodes: DBC nodes whose frames are left out (needs ``codec``).
        source_channel: the bus channel of the file to replay (None: the only one).
        codec: the DBC that tells each frame's sender.

    Raises:
        ReplayError: no frame, several channels and none chosen, an unknown
            channel, node or ID, nothing left after the filters, a ``loop``
            without two instants to space the passes by, a bad speed.
    """
    if not (speed == SPEED_MAX or 0 < speed <= MAX_SPEED):
        raise ReplayError(f"--speed {speed!r}: allowed (0, {MAX_SPEED:g}], or 0 for no waiting")
    if not frames:
        raise ReplayError(f"{name}: no CAN frames to replay")
    channel = _pick_channel(frames, source_channel, name)
    mine = [(t, m) for t, m in frames if _channel_name(m) == channel]
    excluded = frozenset(exclude_nodes)
    if excluded:
        if codec is None:
            raise ReplayError("--exclude-node needs the DBC (no codec given)")
        unknown = sorted(excluded - set(codec.nodes))
        if unknown:
            raise ReplayError(
                f"--exclude-node {', '.join(unknown)}: not a node of {codec.path} "
                f"(nodes: {', '.join(codec.nodes)})"
            )
    keep_ids = None if ids is None else frozenset(ids)
    if keep_ids is not None:
        present = {m.arbitration_id for _, m in mine}
        absent = sorted(keep_ids - present)
        if absent:
            there = ", ".join(f"0x{i:X}" for i in sorted(present))
            raise ReplayError(
                f"--ids {', '.join(f'0x{i:X}' for i in absent)}: no such frame on channel "
                f"{channel!r} of {name} (IDs there: {there})"
            )

    first_ns = mine[0][0]
    times = [t for t, m in mine]
    messages: list[can.Message] = []
    offsets: list[int] = []
    n_error = n_id = n_node = 0
    for t, msg in mine:
        if msg.is_error_frame:
            n_error += 1
            continue
        if keep_ids is not None and msg.arbitration_id not in keep_ids:
            n_id += 1
            continue
        if excluded and codec is not None and _sent_by(codec, msg, excluded):
            n_node += 1
            continue
        messages.append(msg)
        offsets.append(_scaled(t - first_ns, speed))
    if not messages:
        raise ReplayError(f"{name}: no frame of channel {channel!r} is left after the filters")

    pass_ns = 0
    if loop:
        gaps = np.diff(np.asarray(times, dtype=np.int64))
        gaps = gaps[gaps > 0]
        if gaps.size == 0:
            raise ReplayError(
                f"--loop: the frames of channel {channel!r} of {name} are all at one instant; "
                "nothing spaces one pass from the next"
            )
        pass_ns = _scaled(times[-1] - first_ns + int(np.median(gaps.astype(np.float64))), speed)
    return Schedule(
        channel=channel,
        messages=tuple(messages),
        offsets_ns=tuple(offsets),
        pass_ns=pass_ns,
        loop=loop,
        speed=speed,
        skipped=Skipped(
            other_channels=len(frames) - len(mine),
            error_frames=n_error,
            by_id=n_id,
            by_node=n_node,
        ),
    )


def _scaled(ns: int, speed: float) -> int:
    return 0 if speed == SPEED_MAX else round(ns / speed)


def _sent_by(codec: Codec, msg: can.Message, nodes: frozenset[str]) -> bool:
    """True when every node that may have sent ``msg`` is one of ``nodes`` (and there is one)."""
    if msg.is_extended_id:
        return False  # the DBC's messages are all standard-ID frames
    try:
        spec = codec.message_by_id(msg.arbitration_id)
    except DadhilError:
        return False
    senders = senders_of(spec, msg.data)
    return bool(senders) and senders <= nodes


# --------------------------------------------------------------------------- the shell


def read_frames(path: str | Path) -> list[tuple[int, can.Message]]:
    """Every frame of an MCAP file, ``(log_time_ns, message)`` in file order.

    The file is scanned whole first, so a truncated or damaged one is refused
    instead of replayed up to the damage.

    Raises:
        McapLogError: not a regular file, empty, not MCAP, truncated or damaged.
    """
    name = str(path)
    with open_log(name) as f:
        result = scan(f, name)
        for _ in result:
            pass
    if not result.complete:
        raise McapLogError(
            f"{name}: incomplete MCAP file ({result.problem}); "
            f"`dadhil log recover {name} OUT` keeps its {result.chunks} complete chunks"
        )
    with McapReader(name) as reader:
        return list(reader.frames())


@dataclass
class ReplayReport:
    """What a replay did: frames sent, passes and how well it kept time."""

    file: str
    channel: str
    frames_per_pass: int
    speed: float
    loop: bool
    skipped: Skipped
    frames_sent: int = 0
    passes: int = 0
    """Passes sent whole (a replay stopped in a pass does not count it)."""
    duration_s: float = 0.0
    stopped_by: str | None = None
    timing_error_us: dict[str, float | None] = field(default_factory=dict)
    late_frames: int = 0
    """Frames sent more than 1 ms after their instant."""
    failure: str | None = None
    """Why a send failed and ended the replay (None: it did not)."""
    errors_s: array.array[float] = field(default_factory=lambda: array.array("d"), repr=False)
    """The timing error of every frame sent, in seconds (empty at :data:`SPEED_MAX`)."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "file": self.file,
            "channel": self.channel,
            "speed": "max" if self.speed == SPEED_MAX else self.speed,
            "loop": self.loop,
            "frames_per_pass": self.frames_per_pass,
            "frames_sent": self.frames_sent,
            "passes": self.passes,
            "duration_s": self.duration_s,
            "stopped_by": self.stopped_by,
            "skipped": self.skipped.to_dict(),
            "timing_error_us": self.timing_error_us,
            "late_frames": self.late_frames,
            "failure": self.failure,
        }

    def format(self) -> str:
        """The lines ``dadhil replay`` prints."""
        how = "as fast as possible" if self.speed == SPEED_MAX else f"at {self.speed:g}x"
        lines = [
            f"replayed {self.file} (channel {self.channel!r}) {how}: "
            f"{self.frames_sent} frames in {self.duration_s:.3f} s"
            + (f", {self.passes} whole passes" if self.loop else ""),
        ]
        skipped = ", ".join(
            f"{k.replace('_', ' ')} {v}" for k, v in self.skipped.to_dict().items() if v
        )
        if skipped:
            lines.append(f"left out per pass: {skipped}")
        err = self.timing_error_us
        if err.get("p50_us") is not None:
            lines.append(
                f"timing error [us]: p50 {err['p50_us']:.1f}, p99 {err['p99_us']:.1f}, "
                f"max {err['max_us']:.1f} ({self.late_frames} frames more than 1 ms late)"
            )
        if self.stopped_by:
            lines.append(f"stopped by {self.stopped_by}")
        return "\n".join(lines)


def replay(
    bus: can.BusABC,
    schedule: Schedule,
    *,
    stop: threading.Event | None = None,
    spin_s: float = SPIN_S,
    file: str = "",
) -> ReplayReport:
    """Send ``schedule`` on ``bus`` from now on, until it ends, ``stop`` is set or a send fails.

    A send that fails (``can.CanError``) ends the replay; the report names it
    (:attr:`ReplayReport.failure`) with what was sent before.
    """
    stop = stop or threading.Event()
    report = ReplayReport(
        file=file,
        channel=schedule.channel,
        frames_per_pass=len(schedule),
        speed=schedule.speed,
        loop=schedule.loop,
        skipped=schedule.skipped,
    )
    errors = report.errors_s
    timed = schedule.speed != SPEED_MAX
    clock, sleep, send, stopped = time.perf_counter, time.sleep, bus.send, stop.is_set
    sent = 0
    gc.collect()
    gc.disable()  # a collection in the middle of a spin is a late frame
    start = clock()
    try:
        for offset_ns, msg in schedule.events():
            if timed:
                due = start + offset_ns / _NS
                # Sleep in slices (a look at the stop flag after each) to spin_s before `due`...
                while (left := due - clock()) > spin_s and not stopped():
                    sleep(min(left - spin_s, _SLEEP_SLICE_S))
                if stopped():
                    break
                # ...then spin: a sleep's wake-up overshoots by more than the error allowed.
                while (now := clock()) < due:
                    pass
                errors.append(now - due)
            elif stopped():
                break
            send(msg)
            sent += 1
    except can.CanError as exc:
        report.failure = " ".join(str(exc).split()) or type(exc).__name__
    finally:
        gc.enable()
        report.duration_s = clock() - start
        report.frames_sent = sent
        report.passes = sent // len(schedule)
        if timed:
            report.timing_error_us = summary_us(errors)
            report.late_frames = int(np.count_nonzero(np.asarray(errors) > 1e-3))
    return report


def cmd_replay(args: argparse.Namespace) -> int:
    """``dadhil replay``: read, schedule, open the bus, send, report."""
    if args.json:
        from dadhil.app.report import check_output_file

        check_output_file(Path(args.json), "JSON")
    frames = read_frames(args.file)
    codec = Codec.load(args.dbc) if args.exclude_node else None
    schedule = build_schedule(
        frames,
        name=args.file,
        speed=args.speed,
        loop=args.loop,
        ids=None if args.ids is None else frozenset().union(*args.ids),
        exclude_nodes=args.exclude_node,
        source_channel=args.source_channel,
        codec=codec,
    )
    del frames  # the schedule holds what is sent
    bus = open_bus(args.interface, args.channel, args.bitrate, **bus_kwargs(args.bus_kwargs))
    stop = threading.Event()
    signals: list[str] = []

    def on_stop(signal_name: str) -> None:
        signals.append(signal_name)
        stop.set()

    restore = install_stop_handlers(on_stop)
    lower_timer_slack()
    try:
        report = replay(bus, schedule, stop=stop, spin_s=args.spin_us / 1e6, file=args.file)
    finally:
        restore()
        bus.shutdown()
    report.stopped_by = signals[0] if signals else None
    if args.json:
        from dadhil.app.report import save_json

        save_json(Path(args.json), report.to_dict())
    if not args.quiet:
        print(report.format())
        if args.json:
            print(f"wrote the report to {args.json}")
    if report.failure:
        raise BusError(f"sending on -i {args.interface} -c {args.channel}: {report.failure}")
    return EXIT_OK


def add_replay_command(subparsers: argparse._SubParsersAction) -> None:
    """Add ``replay`` to the ``dadhil`` sub-commands."""
    p = subparsers.add_parser(
        "replay",
        help="send an MCAP bus log onto a CAN bus with its recorded timing",
        description="Send the raw frames of an MCAP bus log (python -m can.logger -f run.mcap, "
        "dadhil's recorder) onto a CAN bus in recorded order and timing, and report the "
        "timing error (send instant minus scheduled instant).",
    )
    p.add_argument("file", metavar="FILE.mcap", help="the bus log")
    add_bus_arguments(p, required=True)
    p.add_argument(
        "--speed",
        type=parse_speed,
        default=1.0,
        metavar="X",
        help="time factor (2: twice as fast; default 1); max or 0: no waiting",
    )
    p.add_argument("--loop", action="store_true", help="play the file again and again until Ctrl-C")
    p.add_argument(
        "--ids",
        type=parse_ids,
        action="append",
        metavar="ID,...",
        help="send only these IDs, hex (0x181) or decimal (repeatable)",
    )
    p.add_argument(
        "--exclude-node",
        nargs="+",
        action="extend",
        default=[],
        metavar="NODE",
        help="leave out the frames the DBC says NODE sends (e.g. CTRL: replay the rig's side)",
    )
    p.add_argument(
        "--source-channel",
        metavar="NAME",
        help="the recorded bus channel to replay, for a file with several",
    )
    p.add_argument("--dbc", metavar="PATH", help="DBC for --exclude-node (default: dadhil's)")
    p.add_argument(
        "--spin-us",
        type=number(0, 1e6),
        default=SPIN_S * 1e6,
        metavar="US",
        help=f"spin this long before each frame, sleep before that (default {SPIN_S * 1e6:g})",
    )
    p.add_argument("--json", metavar="OUT.json", help="write the report")
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(func=cmd_replay)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m dadhil.app.replay ...``: ``dadhil replay ...``, as the CLI runs it."""
    return command_main("replay", add_replay_command, argv)


if __name__ == "__main__":
    sys.exit(main())
