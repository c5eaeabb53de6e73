"""Command line of the firmware emulator.

    python -m firmware_sim -i unixcan -c bench0 --scenario paper
    python -m firmware_sim -i socketcan -c vcan0 --timing lockstep --duration 10
    python -m firmware_sim -i unixcan -c bench0 --fault drop:message=ENC_POS,probability=0.01
    python -m firmware_sim -i unixcan -c bench0 --profile odrive --odrive-nodes 1,2

The bus and host options are the controller's, from :mod:`dadhil.bus.shell`:
python-can's ``-i/--interface``, ``-c/--channel``, ``-b/--bitrate``,
``--bus-kwargs KEY=VALUE ...`` (left out, python-can's own configuration
decides), ``--rt-priority N`` (default: SCHED_FIFO at a moderate priority with
the memory locked, where permitted) and ``--cpu N``: applied in realtime timing
only, with one warning line where not permitted (:mod:`dadhil.bus.realtime`),
and the summary says what the process got. ``--fault KIND:key=value,...``
takes the fields of a ``[[fault]]`` table and adds to the scenario's faults.
``--profile odrive`` makes the two drives ODrive axes speaking CAN Simple 0.6
(nodes ``--odrive-nodes``, default 1,2; the encoder stays the DBC's ENC_POS),
released by default when both axes are in closed loop (``--release armed``;
``running`` waits for the controller's CTRL_HEARTBEAT as with the native drives,
what ``dadhil hil --profile odrive`` uses): see :class:`firmware_sim.rig.Rig`.
The emulator runs until SIGINT or SIGTERM, or for ``--duration`` seconds of
plant time; then it prints a summary on stdout (and writes it as JSON with
``--json PATH``: :meth:`~firmware_sim.summary.EmulatorSummary.to_dict`),
leaves the bus (a unixcan socket is removed) and exits 0. A bad option,
scenario, fault or bus ends as one line on stderr and exit status 2; a bus
that fails during the run, exit status 1.

:func:`main` and :func:`build_parser` are reusable (``dadhil emulate``
delegates to them).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import os
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import can

from dadhil.bus.realtime import apply_realtime, current_scheduling
from dadhil.bus.shell import install_stop_handlers, open_bus
from dadhil.config import DriveConfig, Scenario, fault_help, load_scenario
from dadhil.errors import ConfigError, DadhilError
from dadhil.options import (
    EXIT_FAULT,
    EXIT_OK,
    EXIT_USAGE,
    OneLineParser,
    add_bus_arguments,
    add_host_arguments,
    bus_kwargs,
    number,
)
from dadhil.protocol.codec import Codec
from firmware_sim.emulator import Emulator
from firmware_sim.faults import plan_faults
from firmware_sim.profiles import (
    PROFILES,
    RELEASE_MODES,
    check_profile,
    default_release,
)
from firmware_sim.summary import format_summary

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")

log = logging.getLogger("firmware_sim")


def resolve_drives(args: argparse.Namespace, drive: DriveConfig) -> argparse.Namespace:
    """``args`` with the drive options left out taken from the scenario's ``[drive]``:
    ``--profile`` its profile, ``--odrive-nodes`` its nodes, ``--release`` the profile's
    default."""
    out = argparse.Namespace(**vars(args))
    if out.profile is None:
        out.profile = drive.profile
    if out.odrive_nodes is None:
        out.odrive_nodes = (drive.odrive_node1, drive.odrive_node2)
    if out.release is None:
        out.release = default_release(out.profile)
    return out


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    """The argument parser of the emulator (``prog`` names it in messages and help)."""
    parser = OneLineParser(
        prog=prog or "python -m firmware_sim",
        description="Firmware emulator: the ENC, DRV1 and DRV2 nodes and the backlash plant "
        "on a CAN bus, speaking the dadhil DBC (or, with --profile odrive, two ODrive "
        "axes speaking CAN Simple 0.6 and the DBC's encoder).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=fault_help(),
    )
    add_bus_arguments(parser)
    run = parser.add_argument_group("run")
    run.add_argument("--scenario", default="paper", help="packaged scenario name or TOML file")
    run.add_argument("--dbc", help="CAN database (default: the packaged dadhil.dbc)")
    run.add_argument(
        "--rate",
        type=number(0, lo_open=True),
        metavar="HZ",
        help="encoder rate = the controller's loop rate, Hz (default: the scenario's)",
    )
    run.add_argument(
        "--timing",
        choices=("realtime", "lockstep"),
        help="wall clock, or one period per received command pair (default: the scenario's)",
    )
    run.add_argument(
        "--duration",
        type=number(0, 1e7, lo_open=True),
        metavar="S",
        help="stop after S seconds of plant time (default: run until SIGINT/SIGTERM)",
    )
    run.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND:key=value,...",
        help="inject a fault, fields as in [[fault]] (repeatable), "
        "e.g. drop:message=ENC_POS,probability=0.01",
    )
    run.add_argument(
        "--seed",
        type=number(0, 2**63 - 1, integer=True),
        help="random seed (default: the scenario's)",
    )
    run.add_argument(
        "--profile",
        choices=PROFILES,
        help="what the two drives speak: the dadhil DBC or ODrive CAN Simple 0.6 "
        "(default: the scenario's [drive] profile)",
    )
    run.add_argument(
        "--odrive-nodes",
        type=_node_pair,
        metavar="N1,N2",
        help="--profile odrive: CAN Simple node IDs of drive 1 and drive 2 "
        "(default: the scenario's drive.odrive_node1, odrive_node2)",
    )
    run.add_argument(
        "--release",
        choices=RELEASE_MODES,
        help="when the rig's brake lets the pendulum go: on the controller's RUNNING "
        "heartbeat (default), when a drive is first armed (--profile odrive: when both "
        "axes are in CLOSED_LOOP_CONTROL; its default there), or at start",
    )
    run.add_argument(
        "--preload",
        type=number(0),
        metavar="NM",
        help="drive preload of the held initial state, N m "
        "(default: the scenario's bias for a dual drive, 0 for a single one)",
    )
    run.add_argument(
        "--miswire-drive",
        type=int,
        choices=(1, 2),
        action="append",
        default=[],
        metavar="N",
        help="a faulty rig for `dadhil check`: drive N (1 or 2) is wired with the wrong sign, "
        "the plant gets the opposite of the torque it applies (repeatable)",
    )
    run.add_argument(
        "--spin-us",
        type=number(0, 1e6, hi_open=True),
        default=150.0,
        metavar="US",
        help="realtime: busy-wait this long before each encoder deadline (default 150)",
    )
    add_host_arguments(parser)  # applied in realtime timing only
    out = parser.add_argument_group("output")
    out.add_argument("--log-level", choices=LOG_LEVELS, default="INFO", type=str.upper)
    out.add_argument("--json", type=Path, metavar="PATH", help="write the summary here as JSON")
    return parser


def _node_pair(text: str) -> tuple[int, int]:
    parts = text.split(",")
    try:
        first, second = (int(part, 0) for part in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected two node IDs, N1,N2 (e.g. 1,2)"
        ) from None
    return first, second


def _configure_logging(level: str) -> None:
    logging.basicConfig(
        level=logging.WARNING, stream=sys.stderr, format="%(name)s %(levelname)s: %(message)s"
    )
    log.setLevel(level)


def _scenario(args: argparse.Namespace, codec: Codec) -> Scenario:
    scenario = load_scenario(args.scenario).with_rate_option(args.rate)
    faults = plan_faults(scenario, args.fault, codec.messages)
    emulator = scenario.emulator
    if args.timing is not None:
        emulator = dataclasses.replace(emulator, timing=args.timing)
    changes: dict[str, Any] = {"emulator": emulator, "faults": faults}
    if args.seed is not None:
        changes["seed"] = args.seed
    return dataclasses.replace(scenario, **changes)


def _check_options(args: argparse.Namespace, scenario: Scenario, codec: Codec) -> None:
    if not 0 <= args.spin_us < 1e6 / scenario.loop.rate_hz:
        raise ConfigError(f"--spin-us {args.spin_us}: expected 0 <= US < one encoder period")
    check_profile(
        args.profile,
        release=args.release,
        odrive_nodes=args.odrive_nodes,
        faults=scenario.faults,
        codec=codec,
    )
    limit = scenario.drive.torque_limit_nm
    if args.preload is not None and not 0 <= args.preload <= limit:
        raise ConfigError(
            f"--preload {args.preload}: expected 0 <= NM <= drive.torque_limit_nm ({limit:g})"
        )


def main(argv: Sequence[str] | None = None, *, prog: str | None = None) -> int:
    """Run the emulator; return the exit status (0 done, 2 bad input, 1 bus failure)."""
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    _configure_logging(args.log_level)
    try:
        codec = Codec.load(args.dbc)
        scenario = _scenario(args, codec)
        args = resolve_drives(args, scenario.drive)
        _check_options(args, scenario, codec)
        bus = open_bus(args.interface, args.channel, args.bitrate, **bus_kwargs(args.bus_kwargs))
    except DadhilError as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    status = EXIT_OK
    wake_r = wake_w = -1
    restore = None
    granted = None
    try:
        main_thread = threading.current_thread() is threading.main_thread()
        if main_thread:
            wake_r, wake_w = os.pipe()
            os.set_blocking(wake_r, False)
            os.set_blocking(wake_w, False)
        emulator = Emulator(
            scenario,
            codec,
            bus,
            timing=scenario.emulator.timing,
            duration_s=args.duration,
            release=args.release,
            preload_nm=args.preload,
            spin_s=args.spin_us * 1e-6,
            wake_fd=wake_r,
            miswired=tuple(args.miswire_drive),
            profile=args.profile,
            odrive_nodes=args.odrive_nodes,
        )
        if main_thread:
            restore = install_stop_handlers(emulator.stop)
            signal.set_wakeup_fd(wake_w, warn_on_full_buffer=False)
        if scenario.emulator.timing == "realtime":
            emulator.warm_up()  # numba's compile (or cache) before SCHED_FIFO, not under it
            granted = apply_realtime(args.rt_priority, args.cpu)
            for warning in granted.warnings:
                log.warning("%s", warning)
            emulator.scheduling = granted.scheduling
        else:
            emulator.scheduling = current_scheduling()
        log.info("on %s: %s", bus.channel_info, scenario.description or scenario.name)
        try:
            summary = emulator.run()
        except can.CanError as exc:
            log.error("bus failure: %s", exc)
            emulator.stop("bus failure")
            summary = emulator.summary()
            status = EXIT_FAULT
        print(format_summary(summary), flush=True)
        if args.json is not None:
            try:
                args.json.write_text(json.dumps(summary.to_dict(), indent=2) + "\n")
            except OSError as exc:
                print(
                    f"{parser.prog}: error: cannot write {args.json}: {exc.strerror}",
                    file=sys.stderr,
                )
                status = EXIT_USAGE
    finally:
        if granted is not None:
            granted.restore()  # a caller's process (dadhil emulate in a test) as it was
        if restore is not None:
            with contextlib.suppress(ValueError):
                signal.set_wakeup_fd(-1)
            restore()
        bus.shutdown()
        for fd in (wake_r, wake_w):
            if fd >= 0:
                os.close(fd)
    return status


if __name__ == "__main__":
    sys.exit(main())
