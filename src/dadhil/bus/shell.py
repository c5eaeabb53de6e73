"""What every node process needs around its loop, written once for the controller and the emulator.

* :func:`open_bus`: any python-can bus, or one :class:`~dadhil.errors.BusError`
  naming the interface and channel;
* :func:`install_stop_handlers`: SIGINT and SIGTERM turned into one call, and
  :func:`remember_interrupts`: a Ctrl-C during the start is never lost;
* :func:`die_with_parent`, :func:`lower_timer_slack`: the two ``prctl`` calls.

No decisions of a node live here, and no command line (:mod:`dadhil.options` holds
the options both nodes spell alike): only plumbing between a process and its host.
The real-time settings (``--rt-priority``, ``--cpu``, the memory lock) are
:mod:`dadhil.bus.realtime`'s.
"""

from __future__ import annotations

import contextlib
import ctypes
import signal
import threading
from collections.abc import Callable
from typing import Any

import can

from dadhil.errors import BusError

PR_SET_PDEATHSIG = 1  # prctl(2)
PR_SET_TIMERSLACK = 29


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
