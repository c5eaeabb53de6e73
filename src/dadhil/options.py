"""The command lines' shared pieces, spelt once for both nodes and every ``dadhil`` command.

* exit codes: :data:`EXIT_OK`, :data:`EXIT_FAULT` (a run that ended in SAFE),
  :data:`EXIT_USAGE` (bad input: one line on stderr);
* :class:`OneLineParser`: argparse whose usage errors are one line, exit 2;
* :func:`number`: an argparse ``type`` for a finite number in a range;
* :func:`add_bus_arguments` / :func:`bus_kwargs`: the bus options with
  python-can's spelling (``-i/-c/-b``, ``--bus-kwargs KEY=VALUE ...`` as
  ``python -m can.logger`` takes them);
* :func:`add_host_arguments`: ``--rt-priority N`` and ``--cpu N``
  (:func:`dadhil.bus.realtime.apply_realtime` applies them).

Ground floor: the emulator's command line (``python -m firmware_sim``) uses them
as ``dadhil``'s does.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

import can

from dadhil.errors import ConfigError

EXIT_OK = 0
EXIT_FAULT = 1  # a run that ended in SAFE (or a bus failure)
EXIT_USAGE = 2  # bad input: one line on stderr

DEFAULT_RT_PRIORITY = 45
"""SCHED_FIFO priority of a node unless ``--rt-priority`` says otherwise.

Moderate on purpose: above everything SCHED_OTHER (a test runner, a build, a
browser), below the kernel threads the nodes depend on: PREEMPT_RT's threaded
interrupt handlers run at FIFO 50 (the CAN controller's and the network's among
them, which deliver our frames) and the migration and watchdog threads at 99; a
node above the interrupt threads would delay its own frames. ksoftirqd and the
kworkers stay SCHED_OTHER: a FIFO node starves them unless it sleeps in every
period, which both nodes do (docs/design.md §5.4). 45 leaves room both ways for a
rig's own threads (cyclictest's usual 80 for a measurement, a logger below).
"""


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
    """``--rt-priority N`` (default None: SCHED_FIFO at the default priority where
    permitted) and ``--cpu N``."""
    group = parser.add_argument_group("host")
    group.add_argument(
        "--rt-priority",
        type=number(0, 99, integer=True),
        default=None,
        metavar="N",
        help=f"SCHED_FIFO priority 1-99, with the memory locked (default: {DEFAULT_RT_PRIORITY} "
        "where the host permits it, else normal priority and one warning saying how to "
        "permit it; 0: off)",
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
