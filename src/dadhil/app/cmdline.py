"""The house's command-line plumbing below ``dadhil``'s parser: run a command, show progress.

:func:`run_command` runs a parsed sub-command the way every ``dadhil`` command
runs (warnings as ``dadhil: ...`` lines, bad input one ``dadhil: error:`` line and
exit 2, Ctrl-C exit 130); :func:`command_main` is ``python -m dadhil.app.X``'s
entry for one sub-command, with the same errors and exit codes as ``dadhil X``;
:class:`DelayedProgress` is the progress bar long commands show. The parser
itself (:mod:`dadhil.app.cli`) is above everything; this module is below every
command, so no command imports the command line. :func:`with_rig_bus` fills the bus
options a command line leaves out from a rig file's ``[bus]``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Callable, Sequence

from rich.console import Console
from rich.progress import BarColumn, Progress, TaskID, TextColumn, TimeRemainingColumn

from dadhil.bus.shell import remember_interrupts
from dadhil.config import BusConfig
from dadhil.errors import DadhilError
from dadhil.options import EXIT_USAGE, OneLineParser

AddCommand = Callable[["argparse._SubParsersAction[argparse.ArgumentParser]"], None]


class DelayedProgress:
    """A progress bar that appears only once a run has taken about a second.

    Short runs stay silent; it draws on stderr and only when that is a terminal.
    """

    def __init__(self, enabled: bool = True, delay_s: float = 1.0) -> None:
        self._console = Console(stderr=True)
        self._enabled = enabled and self._console.is_terminal
        self._delay = delay_s
        self._t0 = time.monotonic()
        self._progress: Progress | None = None
        self._tasks: dict[str, TaskID] = {}

    def update(self, label: str, fraction: float) -> None:
        if not self._enabled:
            return
        if self._progress is None:
            if time.monotonic() - self._t0 < self._delay:
                return
            self._progress = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                TextColumn("{task.percentage:>3.0f}%"),
                TimeRemainingColumn(),
                console=self._console,
                transient=True,
            )
            self._progress.start()
        if label not in self._tasks:
            self._tasks[label] = self._progress.add_task(label, total=1.0)
        self._progress.update(self._tasks[label], completed=fraction)

    def close(self) -> None:
        if self._progress is not None:
            self._progress.stop()

    def __enter__(self) -> DelayedProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def configure_logging(*, quiet: bool) -> None:
    """Warnings as ``dadhil: ...`` lines on stderr (errors only with --quiet).

    A bus's own notes (a sequence gap, a peer that does not read) are counted in
    the summaries; they are not news for a person watching a run.
    """
    logging.basicConfig(
        level=logging.ERROR if quiet else logging.WARNING,
        stream=sys.stderr,
        format="dadhil: %(message)s",
    )
    logging.getLogger("dadhil.bus").setLevel(logging.ERROR)
    # A log file's own problems (a cut recording, read to its last complete chunk) are
    # news: the reader says so once.
    logging.getLogger("dadhil.bus.mcaplog").setLevel(logging.WARNING)


def run_command(args: argparse.Namespace) -> int:
    """Run the parsed sub-command ``args.func(args)``: its exit code, or the house's errors."""
    configure_logging(quiet=getattr(args, "quiet", False))
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except DadhilError as exc:
        print(f"dadhil: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("dadhil: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:
        where = f" {exc.filename}" if exc.filename else ""
        print(f"dadhil: error:{where} {exc.strerror or exc}", file=sys.stderr)
        return EXIT_USAGE


def command_main(name: str, add_command: AddCommand, argv: Sequence[str] | None = None) -> int:
    """``python -m dadhil.app.<module> ARGS``: ``dadhil <name> ARGS``, as the CLI runs it."""
    restore = remember_interrupts()  # a Ctrl-C while the command starts is never lost
    try:
        parser = OneLineParser(prog="dadhil")
        add_command(parser.add_subparsers(dest="command", parser_class=OneLineParser))
        args = parser.parse_args([name, *(sys.argv[1:] if argv is None else argv)])
        return run_command(args)
    finally:
        restore()


def with_rig_bus(args: argparse.Namespace, rig: BusConfig) -> argparse.Namespace:
    """``args`` with ``-i``, ``-c``, ``-b`` and ``--bus-kwargs`` left out on the command line
    taken from a rig file's ``[bus]`` (its interface, channel, bitrate and kwargs; empty
    and 0 are "not given"); ``args`` itself is left as it is.

    The command line wins: another ``-i`` ignores the file's bus altogether (a rig
    file run on a virtual bus), the same ``-i`` takes what else it leaves out, and
    its ``--bus-kwargs`` come after the file's.
    """
    if not rig.interface or args.interface not in (None, rig.interface):
        return args
    out = argparse.Namespace(**vars(args))
    out.interface = rig.interface
    if args.channel is None and rig.channel:
        out.channel = rig.channel
    if args.bitrate is None and rig.bitrate:
        out.bitrate = rig.bitrate
    out.bus_kwargs = [*rig.kwargs, *args.bus_kwargs]
    return out
