"""``--record FILE.mcap`` and ``--foxglove [HOST:PORT]`` of ``dadhil run`` / ``dadhil hil``.

Builds the controller's :class:`~dadhil.node.recorder.LoopRecorder` with its
sinks: an MCAP file (:class:`~dadhil.bus.mcaplog.McapWriter`: raw and decoded
bus channels, ``/dadhil/controller``, ``/dadhil/events``) that starts with a
``dadhil`` metadata record (scenario, configuration, package versions, git
revision, command line) and the scenario and DBC as attachments; and a live
Foxglove WebSocket server (:mod:`dadhil.node.live`) with the same channels.
The output path is checked before the run, so a bad one never costs a run.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import can

from dadhil import __version__
from dadhil.config import Scenario, dump_scenario
from dadhil.errors import DadhilError
from dadhil.node.recorder import LoopRecorder, McapSink, Sink

SCENARIO_ATTACHMENT = "scenario.toml"
METADATA_NAME = "dadhil"
DEFAULT_FOXGLOVE = "127.0.0.1:8765"
_PACKAGES = ("numpy", "scipy", "control", "python-can", "cantools", "mcap", "filterpy")


@dataclass(frozen=True)
class RecordOptions:
    """Where a run is recorded: an MCAP file, a live Foxglove server, or both."""

    path: str | None = None
    foxglove: str | None = None  # HOST:PORT
    argv: tuple[str, ...] = ()

    @property
    def wanted(self) -> bool:
        return self.path is not None or self.foxglove is not None


def add_record_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--record",
        metavar="FILE.mcap",
        help="record the run: the controller's frames, cycles and phase changes",
    )
    parser.add_argument(
        "--foxglove",
        nargs="?",
        const=DEFAULT_FOXGLOVE,
        metavar="HOST:PORT",
        help=f"live view in the Foxglove app over WebSocket (default {DEFAULT_FOXGLOVE})",
    )


def record_options(args: argparse.Namespace) -> RecordOptions:
    """The options from the command line, checked now (before any run)."""
    opts = RecordOptions(args.record, args.foxglove, tuple(sys.argv))
    if opts.path is not None:
        from dadhil.app.report import check_output_file

        check_output_file(Path(opts.path), "recording", (".mcap",))
    if opts.foxglove is not None:
        host_port(opts.foxglove)
    return opts


def host_port(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (or ``:PORT``, ``PORT``) as a pair; a bad one is a one-line error."""
    host, sep, port_text = text.rpartition(":")
    if not sep:
        host, port_text = "", text
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise DadhilError(f"--foxglove {text}: expected HOST:PORT with a port in 0..65535")
    return host or "127.0.0.1", port


def git_revision() -> str:
    """The git revision of the dadhil checkout this runs from ('' when not a checkout)."""
    here = Path(__file__).resolve().parent

    def git(*args: str) -> subprocess.CompletedProcess[str] | None:
        try:  # a slow host's git may take its time: the recording never waits on it long
            return subprocess.run(
                ["git", "-C", str(here), *args],
                capture_output=True,
                text=True,
                timeout=5,
                check=False,
            )
        except (OSError, subprocess.SubprocessError):
            return None

    out = git("rev-parse", "HEAD")
    if out is None or out.returncode != 0:
        return ""
    rev = out.stdout.strip()
    dirty = git("status", "--porcelain", "--untracked-files=no")
    if dirty is None or dirty.returncode != 0:
        return f"{rev}-unknown"  # the revision, without knowing if the tree is clean
    return rev + ("-dirty" if dirty.stdout.strip() else "")


def run_metadata(scenario: Scenario, argv: Sequence[str], channel: object) -> dict[str, str]:
    """The ``dadhil`` metadata record of a recording."""
    meta = {
        "scenario": scenario.name,
        "scenario_source": str(scenario.source),
        "rate_hz": f"{scenario.loop.rate_hz:g}",
        "timing": scenario.emulator.timing,
        "drive": scenario.controller.drive,
        "law": scenario.controller.law,
        "observer": scenario.controller.observer,
        "can_channel": str(channel),
        "dadhil": __version__,
        "python": sys.version.split()[0],
        "git_revision": git_revision(),
        "command": " ".join(argv),
    }
    for name in _PACKAGES:
        try:
            meta[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            meta[name] = ""
    return meta


def open_recorder(
    opts: RecordOptions, scenario: Scenario, channel: str | None
) -> LoopRecorder | None:
    """The recorder of one run (its sinks are built in its own process), or None."""
    if not opts.wanted:
        return None
    metadata = run_metadata(scenario, opts.argv, channel)
    scenario_toml = dump_scenario(scenario).encode()
    live_at = host_port(opts.foxglove) if opts.foxglove is not None else None

    def make_sinks() -> list[Sink]:
        sinks: list[Sink] = []
        try:
            if opts.path is not None:
                from dadhil.bus.mcaplog import McapWriter

                writer = McapWriter(opts.path)
                writer.write_metadata(METADATA_NAME, metadata)
                writer.attach(SCENARIO_ATTACHMENT, "application/toml", scenario_toml)
                sinks.append(McapSink(writer))
            if live_at is not None:
                from dadhil.node.live import FoxgloveSink

                live = FoxgloveSink(live_at[0], live_at[1], channel_name=channel)
                print(
                    f"dadhil: Foxglove live view on ws://{live_at[0]}:{live.port} "
                    "(Foxglove app: Open connection, Foxglove WebSocket)",
                    file=sys.stderr,
                    flush=True,
                )
                sinks.append(live)
        except BaseException:
            for sink in sinks:
                sink.close()
            raise
        return sinks

    return LoopRecorder(make_sinks, channel)


# ------------------------------------------------------------------ dadhil record


@dataclass(frozen=True)
class BusRecording:
    """What ``dadhil record`` wrote."""

    file: str
    frames: int
    duration_s: float
    stopped_by: str | None  # the signal, or None when --duration ran out

    def to_dict(self) -> dict[str, object]:
        return {
            "file": self.file,
            "frames": self.frames,
            "duration_s": self.duration_s,
            "stopped_by": self.stopped_by,
        }


def record_bus(
    interface: str | None,
    channel: str | None,
    path: str,
    *,
    bitrate: int | None = None,
    kwargs: dict[str, object] | None = None,
    duration_s: float | None = None,
    argv: Sequence[str] = (),
) -> BusRecording:
    """Record every frame of one bus into ``path`` with decoded channels, until a signal.

    A python-can :class:`can.Notifier` hands each frame to the MCAP writer
    (raw ``/can/<channel>/frames`` and the decoded topics of the DBC); the
    writer finishes a chunk every 50 ms, so ``kill -9`` loses at most the last
    100 ms (``dadhil log recover`` completes the file).
    """
    import threading
    import time

    from dadhil.bus.mcaplog import McapWriter
    from dadhil.bus.shell import install_stop_handlers, open_bus

    bus = open_bus(interface, channel, bitrate, **(kwargs or {}))
    stop = threading.Event()
    stopped_by: list[str] = []

    def on_stop(name: str) -> None:
        stopped_by.append(name)
        stop.set()

    restore = install_stop_handlers(on_stop)
    try:
        writer = McapWriter(path)
        meta = {
            "recorder": "dadhil record",
            "interface": str(interface),
            "can_channel": str(channel),
            "dadhil": __version__,
            "git_revision": git_revision(),
            "command": " ".join(argv),
        }
        writer.write_metadata(METADATA_NAME, meta)
        counter = _Counter()
        notifier = can.Notifier(bus, [writer, counter], timeout=0.05)
        start = time.monotonic()
        try:
            stop.wait(duration_s)
        finally:
            notifier.stop()
            writer.stop()
        return BusRecording(
            path, counter.n, time.monotonic() - start, stopped_by[0] if stopped_by else None
        )
    finally:
        restore()
        bus.shutdown()


class _Counter(can.Listener):
    """Counts the frames (the notifier calls it from its thread)."""

    def __init__(self) -> None:
        self.n = 0

    def on_message_received(self, msg: can.Message) -> None:
        self.n += 1


def cmd_record(args: argparse.Namespace) -> int:
    from dadhil.app.report import check_output_file
    from dadhil.options import bus_kwargs

    check_output_file(Path(args.file), "recording", (".mcap",))
    result = record_bus(
        args.interface,
        args.channel,
        args.file,
        bitrate=args.bitrate,
        kwargs=bus_kwargs(args.bus_kwargs),
        duration_s=args.duration,
        argv=tuple(sys.argv),
    )
    if not args.quiet:
        how = f"stopped by {result.stopped_by}" if result.stopped_by else "duration reached"
        print(
            f"dadhil record: {result.frames} frames in {result.duration_s:.1f} s to "
            f"{result.file} ({how})"
        )
    return 0


def add_record_command(subparsers: argparse._SubParsersAction) -> None:
    from dadhil.options import add_bus_arguments, number

    p = subparsers.add_parser(
        "record",
        help="record any CAN bus to MCAP, raw and decoded, until Ctrl-C",
        description="Record every frame of a bus into FILE.mcap: the raw frames as ROS 2 "
        "can_msgs/msg/Frame and one decoded JSON topic per DBC message (python -m can.logger "
        "writes the raw frames only). Ctrl-C or SIGTERM ends the file cleanly.",
    )
    add_bus_arguments(p, required=True)
    p.add_argument("file", metavar="FILE.mcap", help="the file to write (replaced)")
    p.add_argument("--duration", type=number(0, lo_open=True), help="stop after S seconds")
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(func=cmd_record)
