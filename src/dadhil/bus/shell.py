"""What every node process needs around its loop, written once for the controller and the emulator.

* :func:`open_bus`: any python-can bus, or one :class:`~dadhil.errors.BusError`
  naming the interface and channel;
* :func:`add_bus_arguments` / :func:`bus_kwargs`: the bus options with
  python-can's spelling (``-i/-c/-b``, ``--bus-kwargs KEY=VALUE ...`` as
  ``python -m can.logger`` takes them);
* :func:`add_host_arguments` / :func:`apply_realtime`: ``--rt-priority N``
  (SCHED_FIFO) and ``--cpu N`` (affinity), applied where permitted;
* :func:`install_stop_handlers`: SIGINT and SIGTERM turned into one call, and
  :func:`remember_interrupts`: a Ctrl-C during the start is never lost;
* :func:`die_with_parent`, :func:`lower_timer_slack`: the two ``prctl`` calls;
* :class:`OneLineParser`: argparse whose usage errors are one line, exit 2.

No decisions of a node live here: only plumbing between a process and its host.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import math
import os
import signal
import threading
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

import can

from dadhil.errors import BusError, ConfigError

EXIT_OK = 0
EXIT_FAULT = 1  # a run that ended in SAFE (or a bus failure)
EXIT_USAGE = 2  # bad input: one line on stderr

PR_SET_PDEATHSIG = 1  # prctl(2)
PR_SET_TIMERSLACK = 29


def number(
    lo: float = -math.inf,
    hi: float = math.inf,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    integer: bool = False,
) -> Callable[[str], float]:
    """An argparse ``type``: a finite number in the interval, else one line naming the option.

    ``nan``, ``inf`` and out-of-range values are refused where they are typed,
    before anything starts (argparse adds the option's name to the message).
    """

    def parse(text: str) -> float:
        try:
            value: float = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r}: expected {'an integer' if integer else 'a number'}"
            ) from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r}: must be a finite number")
        below = value < lo or (lo_open and value == lo)
        above = value > hi or (hi_open and value == hi)
        if below or above:
            left, right = "(" if lo_open else "[", ")" if hi_open else "]"
            raise argparse.ArgumentTypeError(
                f"{text}: out of range, allowed {left}{lo:g}, {hi:g}{right}"
            )
        return value

    parse.__name__ = "integer" if integer else "number"  # argparse names the type in errors
    return parse


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a usage error as one line, ``prog: error: ...``, exit 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def add_bus_arguments(parser: argparse.ArgumentParser, *, required: bool = False) -> None:
    """``-i/--interface``, ``-c/--channel``, ``-b/--bitrate``, ``--bus-kwargs`` (python-can's)."""
    group = parser.add_argument_group("bus (python-can conventions)")
    group.add_argument(
        "-i", "--interface", required=required, help="python-can interface, e.g. unixcan, socketcan"
    )
    group.add_argument(
        "-c", "--channel", required=required, help="channel, e.g. bench0 (unixcan), vcan0, can0"
    )
    group.add_argument("-b", "--bitrate", type=number(1, 1e8, integer=True), help="bit rate, bit/s")
    group.add_argument(
        "--bus-kwargs",
        nargs="+",
        action="extend",  # given twice, both count (python-can's would keep the last)
        default=[],
        metavar="KEY=VALUE",
        help="extra keyword arguments of can.Bus, e.g. --bus-kwargs fd=True receive_own_messages=0",
    )


def add_host_arguments(parser: argparse.ArgumentParser) -> None:
    """``--rt-priority N`` and ``--cpu N``."""
    group = parser.add_argument_group("host")
    group.add_argument(
        "--rt-priority",
        type=number(0, 99, integer=True),
        default=0,
        metavar="N",
        help="run with SCHED_FIFO priority N, 1-99 (needs the privilege; default 0: off)",
    )
    group.add_argument(
        "--cpu", type=number(0, 4095, integer=True), metavar="N", help="pin the process to CPU N"
    )


def bus_kwargs(items: Sequence[str]) -> dict[str, Any]:
    """``KEY=VALUE`` strings as can.Bus keyword arguments (values cast as python-can does)."""
    kwargs: dict[str, Any] = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or not key.isidentifier():
            raise ConfigError(f"--bus-kwargs {item!r}: expected KEY=VALUE")
        kwargs[key] = can.util.cast_from_string(value)
    return kwargs


def apply_rig_bus(args: argparse.Namespace, rig: Any) -> None:
    """Fill ``-i``, ``-c``, ``-b`` and ``--bus-kwargs`` left out on the command line from a
    rig file's ``[bus]`` (``rig``: its interface, channel, bitrate and kwargs; empty and
    0 are "not given").

    The command line wins: another ``-i`` ignores the file's bus altogether (a rig
    file run on a virtual bus), the same ``-i`` takes what else it leaves out, and
    its ``--bus-kwargs`` come after the file's.
    """
    if not rig.interface or args.interface not in (None, rig.interface):
        return
    args.interface = rig.interface
    if args.channel is None and rig.channel:
        args.channel = rig.channel
    if args.bitrate is None and rig.bitrate:
        args.bitrate = rig.bitrate
    args.bus_kwargs = [*rig.kwargs, *args.bus_kwargs]


def open_bus(
    interface: str | None, channel: str | None, bitrate: int | None = None, **kwargs: Any
) -> can.BusABC:
    """A python-can bus, or one :class:`BusError` naming the interface and channel.

    ``interface`` None leaves the choice to python-can's own configuration
    (``~/.canrc``, ``CAN_INTERFACE``); an error then says how to name one.
    """
    args: dict[str, Any] = dict(kwargs)
    if bitrate:
        args["bitrate"] = bitrate
    try:
        return can.Bus(interface=interface, channel=channel, **args)
    except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
        if interface is None and isinstance(exc, can.CanInterfaceNotImplementedError):
            raise BusError(
                "no CAN interface: give -i INTERFACE -c CHANNEL (e.g. -i unixcan -c bench0) "
                "or configure one for python-can"
            ) from None
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise BusError(f"cannot open CAN bus -i {interface} -c {channel}: {reason}") from None


def apply_realtime(priority: int, cpu: int | None) -> list[str]:
    """SCHED_FIFO at ``priority`` (0: leave the policy) and affinity to ``cpu`` (None: leave it).

    Returns a warning for each part that was not permitted; the process runs on.
    """
    warnings: list[str] = []
    if priority > 0:
        try:
            prio = min(priority, os.sched_get_priority_max(os.SCHED_FIFO))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        except (OSError, AttributeError) as exc:
            warnings.append(
                f"--rt-priority {priority}: SCHED_FIFO not permitted ({exc}); normal priority"
            )
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except (OSError, AttributeError) as exc:
            warnings.append(f"--cpu {cpu}: CPU affinity not permitted ({exc})")
    return warnings


_interrupted: list[str] = []  # SIGINTs that came before a loop's handlers (remember_interrupts)


def remember_interrupts() -> Callable[[], None]:
    """From now on SIGINT raises KeyboardInterrupt, as Python's own handler does, and
    is remembered: the next :func:`install_stop_handlers` passes it on at once.
    Returns a function restoring the old handler (and forgetting).

    CPython reports an exception raised in a finalizer (a ``__del__``, a weakref
    callback, run by the garbage collector at any moment of a start) as unraisable
    and goes on: a Ctrl-C whose handler ran there would be lost, and the run would
    start and go on as if none had come. Main thread only (nothing elsewhere).
    """

    def handler(_signum: int, _frame: Any) -> None:
        _interrupted.append("SIGINT")
        raise KeyboardInterrupt

    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = signal.signal(signal.SIGINT, handler)

    def restore() -> None:
        _interrupted.clear()
        signal.signal(signal.SIGINT, signal.default_int_handler if previous is None else previous)

    return restore


def install_stop_handlers(on_stop: Callable[[str], None]) -> Callable[[], None]:
    """SIGINT and SIGTERM call ``on_stop(signal_name)``; returns a function restoring the old ones.

    A SIGINT remembered since :func:`remember_interrupts` (one whose
    KeyboardInterrupt got lost) calls ``on_stop`` at once. Outside the main
    thread (where Python allows no handlers) it installs nothing.
    """
    previous: dict[signal.Signals, Any] = {}

    def handler(signum: int, _frame: Any) -> None:
        on_stop(signal.Signals(signum).name)

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, handler)
        if _interrupted:
            _interrupted.clear()
            on_stop("SIGINT")

    def restore() -> None:
        for sig, old in previous.items():
            # None: the old handler was not installed from Python; the default is the best guess.
            signal.signal(sig, signal.SIG_DFL if old is None else old)

    return restore


def die_with_parent(sig: int = signal.SIGTERM) -> None:
    """Ask Linux to send ``sig`` to this process when its parent dies (a ``preexec_fn``)."""
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(sig))


def lower_timer_slack() -> None:
    """Ask Linux for 1 ns timer slack (default 50 us): sleeps end closer to their deadline."""
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0)
