"""The ``dadhil`` command line.

Sub-commands: ``sim`` (one offline closed-loop run), ``compare`` (the
ablation study), ``run`` (the real-time controller on a CAN bus), ``hil`` (the
emulator and the controller together: the main job), ``monitor`` (a live view of
any bus), ``log`` (MCAP bus logs: ``info``, ``recover``) and ``emulate`` (the
firmware emulator alone, as ``python -m firmware_sim``).

Every error a user can cause ends as one line on stderr, ``dadhil: error: ...``,
and exit status 2; a run that ends in SAFE prints ``dadhil: fault: <cause>`` and
exits 1. Nothing already written is removed.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib
import os
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from dadhil import __version__
from dadhil.app.cmdline import DelayedProgress, run_command, with_rig_bus
from dadhil.app.logtool import add_log_commands
from dadhil.app.recording import (
    add_record_arguments,
    add_record_command,
    open_recorder,
    record_options,
)
from dadhil.bus.realtime import Scheduling
from dadhil.bus.shell import open_bus, remember_interrupts
from dadhil.config import (
    ANGLE_SOURCES,
    Scenario,
    builtin_scenarios,
    fault_help,
    load_scenario,
)
from dadhil.errors import ConfigError, DadhilError
from dadhil.options import (
    EXIT_FAULT,
    OneLineParser,
    add_bus_arguments,
    add_host_arguments,
    bus_kwargs,
    number,
)

PAPER_TARGETS = {  # the design targets on the packaged `paper` scenario (README)
    "rmse_rad": 0.008,
    "rmse_steady_rad": 0.001,
    "settling_time_s": 0.25,
    "recovery_time_s": 0.1,
}
HIL_STEADY_TARGET = 0.0015  # realtime HIL: the measured delay is not the designed one
TIMING_TARGETS = {"latency_p50_us": 150.0, "latency_p99_us": 600.0}  # at 1 kHz, realtime
MISSED_TARGET = 0.001


def _metrics_table(
    title: str,
    rows: Sequence[tuple[str, dict[str, Any]]],
    targets: dict[str, float] | None = None,
) -> Table:
    from dadhil.app.report import METRIC_COLUMNS, fmt_metric

    table = Table(title=escape(title))
    table.add_column("design")
    for _, header, _ in METRIC_COLUMNS:
        table.add_column(escape(header), justify="right")  # "[rad]" is not rich markup
    for label, metrics in rows:
        cells = (fmt_metric(k, metrics.get(k), metrics) for k, _, _ in METRIC_COLUMNS)
        table.add_row(escape(label), *cells)
    if targets:
        table.add_row(
            "target",
            *(f"<= {targets[k]:g}" if k in targets else "" for k, _, _ in METRIC_COLUMNS),
            style="dim",
        )
    return table


def _targets(
    scenario_name: str, *, hil: bool = False, duration_s: float | None = None
) -> dict[str, float] | None:
    """The targets of the packaged `paper` scenario, for a run of its whole 10 s."""
    if scenario_name != "paper" or (duration_s is not None and abs(duration_s - 10.0) > 1e-6):
        return None
    return {**PAPER_TARGETS, "rmse_steady_rad": HIL_STEADY_TARGET} if hil else PAPER_TARGETS


def _stdout_console() -> Console:
    """Full-width tables on a terminal; 150 columns when piped, so nothing wraps."""
    probe = Console()
    return probe if probe.is_terminal else Console(width=150)


def cmd_sim(args: argparse.Namespace) -> int:
    from dadhil.app.report import plot_run, save_json
    from dadhil.app.sim import simulate

    scenario = load_scenario(args.scenario)
    changes: dict[str, Any] = {}
    if args.design == "best":
        if not scenario.best:
            raise DadhilError(f"{scenario.source}: --design best: the scenario has no [best] table")
        changes.update(scenario.best)
    if args.drive:
        changes["drive"] = args.drive
    if args.observer:
        changes["observer"] = args.observer
    if args.law:
        changes["law"] = args.law
    if changes:
        scenario = scenario.with_controller(**changes)
    _check_outputs(args)
    with DelayedProgress(not args.quiet) as bar:
        result = simulate(scenario, progress=lambda f: bar.update("simulating", f))
    summary = result.summary()
    if args.json:
        save_json(Path(args.json), summary)
    if args.plot:
        plot_run(result, Path(args.plot))
    if not args.quiet:
        c = scenario.controller
        label = f"{c.drive}, {c.law}" + (f", observer {c.observer}" if c.law == "regulator" else "")
        if args.design == "best":
            label = f"best design ({label})"
        console = _stdout_console()
        table = _metrics_table(
            f"dadhil sim: {scenario.name}", [(label, result.metrics)], _targets(scenario.name)
        )
        console.print(table)
        console.print(
            f"simulated {scenario.duration_s:g} s in {result.wall_s:.3f} s "
            f"({result.realtime_factor:.0f}x real time)"
        )
        for what, path in (("summary", args.json), ("plot", args.plot)):
            if path:
                console.print(f"wrote {what} to {path}")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from dadhil.app.report import run_compare

    scenario = load_scenario(args.scenario)
    out = Path(args.out)
    with DelayedProgress(not args.quiet) as bar:
        results = run_compare(scenario, out, progress=bar.update)
    if not args.quiet:
        console = _stdout_console()
        rows = [(v.label, r.metrics) for v, r in results.values()]
        console.print(
            _metrics_table(f"dadhil compare: {scenario.name}", rows, _targets(scenario.name))
        )
        console.print(f"wrote {out / 'compare.md'}, {out / 'compare.json'}, {out / 'compare.png'}")
    return 0


def _timing_table(summary: dict[str, Any]) -> Table:
    """How the loop kept time, with the targets; a lockstep run shows no wall-clock figures."""
    lockstep = summary.get("timing") == "lockstep"
    table = Table(title="timing (lockstep: no wall-clock figures)" if lockstep else "timing")
    table.add_column("metric")
    table.add_column("value", justify="right")
    table.add_column("target", justify="right", style="dim")
    cycles = summary.get("cycles") or 0
    rate_ok = abs((summary.get("rate_hz") or 0) - 1000.0) < 1e-6
    rows = [("cycles", "cycles", "{:d}", "")]
    if not lockstep:
        rows += [
            ("latency p50 [us]", "latency_p50_us", "{:.0f}", "latency_p50_us"),
            ("latency p99 [us]", "latency_p99_us", "{:.0f}", "latency_p99_us"),
            ("latency max [us]", "latency_max_us", "{:.0f}", ""),
            ("encoder interval p50 [us]", "enc_interval_p50_us", "{:.0f}", ""),
            ("encoder jitter p99 [us]", "enc_jitter_p99_us", "{:.0f}", ""),
            ("command jitter p99 [us]", "cmd_jitter_p99_us", "{:.0f}", ""),
        ]
    rows += [("lost encoder frames", "lost_encoder_frames", "{:d}", "")]
    if not lockstep:
        rows += [("skipped encoder periods", "skipped_encoder_periods", "{:d}", "")]
    for label, key, pattern, target in rows:
        if summary.get(key) is not None:
            goal = f"<= {TIMING_TARGETS[target]:g}" if target and rate_ok else ""
            table.add_row(escape(label), pattern.format(summary[key]), goal)
    if not lockstep and summary.get("missed_cycles") is not None:
        missed = summary["missed_cycles"]
        share = 100.0 * missed / cycles if cycles else 0.0
        goal = f"<= {100 * MISSED_TARGET:g} %" if rate_ok else ""
        table.add_row("missed cycles", f"{missed} ({share:.3f} %)", goal)
    if summary.get("encoder_timeout_us") is not None:
        table.add_row(
            escape("encoder timeout [ms]"), f"{summary['encoder_timeout_us'] / 1e3:g}", ""
        )
    rejected = summary.get("rejected") or {}
    text = ", ".join(f"{k} {v}" for k, v in rejected.items() if v) or "0"
    table.add_row("rejected frames", text, "")
    _host_rows(table, summary)
    return table


def _host_rows(table: Table, summary: dict[str, Any]) -> None:
    """What each node got from the host and its CPU per cycle (the emulator's: ``hil``)."""
    emulator = summary.get("emulator") or {}
    nodes = (
        ("controller", summary, "cpu_per_cycle_us", "cycle"),
        ("emulator", emulator, "cpu_per_period_us", "period"),
    )
    for node, part, key, per in nodes:
        if part.get(key) is not None:
            table.add_row(escape(f"{node} CPU per {per} [us]"), f"{part[key]:.0f}", "")
        if node == "controller" and part.get("kernel_cycles") is not None:
            cycles = part.get("cycles") or 0
            table.add_row("compiled cycles", f"{part['kernel_cycles']} of {cycles}", "")
        sched = part.get("scheduling")
        if sched:
            granted = Scheduling(
                sched["policy"], sched["priority"], sched["memory_locked"], tuple(sched["cpus"])
            )
            table.add_row(f"{node} scheduling", escape(granted.describe()), "")


def _print_loop_summary(title: str, summary: dict[str, Any]) -> None:
    console = _stdout_console()
    if "rmse_rad" in summary:
        label = f"{summary.get('drive', '')} drive, observer {summary.get('observer', '')}"
        targets = _targets(
            str(summary.get("scenario")), hil=True, duration_s=summary.get("duration_s")
        )
        console.print(_metrics_table(title, [(label, summary)], targets))
    console.print(_timing_table(summary))
    phase = summary.get("phase")
    console.print(f"ended: {phase}")  # a SAFE cause follows once, as the fault line


def _run_scenario(args: argparse.Namespace) -> Scenario:
    """The scenario of ``run``/``hil`` with ``--rate`` and ``--timing`` applied, parsed once."""
    scenario = load_scenario(args.scenario).with_emulator(timing=args.timing)
    if args.profile:
        scenario = scenario.with_drive(profile=args.profile)
    if args.angle_source:
        try:
            scenario = scenario.with_drive(angle_source=args.angle_source)
        except ConfigError as exc:
            raise exc.as_option("--angle-source") from None
    if args.torque_limit is not None:
        try:
            scenario = scenario.with_drive(torque_limit_nm=args.torque_limit)
        except ConfigError as exc:
            if exc.key == "drive.torque_limit_nm":
                raise exc.as_option("--torque-limit") from None
            raise ConfigError(f"--torque-limit {args.torque_limit:g}: {exc}") from None
    return scenario.with_rate_option(args.rate)


def _controller_bus_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    kwargs = bus_kwargs(args.bus_kwargs)
    if args.spin_us is not None:
        kwargs["busy_poll_us"] = args.spin_us
    return kwargs


def cmd_run(args: argparse.Namespace) -> int:
    from dadhil.node.loop import LoopOptions, run_controller

    scenario = _run_scenario(args)
    args = with_rig_bus(args, scenario.bus)
    _check_run_args(args)
    _check_spin(args, scenario)
    _check_outputs(args)
    record = record_options(args)
    options = LoopOptions.for_run(
        scenario,
        duration_s=args.duration,
        encoder_timeout_ms=args.encoder_timeout_ms,
        rt_priority=args.rt_priority,
        cpu=args.cpu,
        encoder_may_skip=args.encoder_skips,
        **({} if args.spin_us is None else {"spin_s": args.spin_us * 1e-6}),
    )
    from dadhil.node.supervisor import Supervisor

    supervisor = Supervisor(scenario, options.supervisor)  # the node, built once
    kwargs = {"can_filters": supervisor.can_filters, **_controller_bus_kwargs(args)}
    bus = open_bus(args.interface, args.channel, args.bitrate, **kwargs)
    with contextlib.ExitStack() as stack:
        telemetry = None
        if _wants_monitor(args):
            from dadhil.app.hil import monitor_process

            work = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="dadhil-run-")))
            telemetry = str(work / "telemetry.sock")
            stack.enter_context(
                monitor_process(
                    args.interface,
                    args.channel,
                    dict(os.environ),
                    Path(telemetry),
                    None,
                    args.bitrate,
                )
            )
        try:
            recorder = open_recorder(record, scenario, args.channel)
            loop = run_controller(
                bus,
                scenario,
                options,
                supervisor=supervisor,
                telemetry=telemetry,
                recorder=recorder,
            )
        finally:
            bus.shutdown()
    assert loop.summary is not None
    return _finish(args, f"dadhil run: {scenario.name}", loop.summary.to_dict())


def _finish(args: argparse.Namespace, title: str, summary: dict[str, Any]) -> int:
    """Write the JSON (also after a fault: nothing recorded is lost), print, exit code."""
    from dadhil.app.report import save_json

    if args.json:
        save_json(Path(args.json), summary)
    if not args.quiet:
        _print_loop_summary(title, summary)
        if args.json:
            _stdout_console().print(f"wrote the summary to {args.json}")
    if summary.get("cause"):
        print(f"dadhil: fault: {summary['cause']}", file=sys.stderr)
        return EXIT_FAULT
    return 0


def _check_outputs(args: argparse.Namespace) -> None:
    """A bad --json or --plot path is refused now, not after the run it would lose."""
    from dadhil.app.report import PLOT_SUFFIXES, check_output_file

    if getattr(args, "json", None):
        check_output_file(Path(args.json), "JSON")
    if getattr(args, "plot", None):
        check_output_file(Path(args.plot), "plot", PLOT_SUFFIXES)


def _wants_monitor(args: argparse.Namespace) -> bool:
    """A live view (``dadhil monitor`` in its own process) on a terminal, unless --quiet."""
    return not args.quiet and sys.stderr.isatty()


def cmd_monitor(args: argparse.Namespace) -> int:
    from dadhil.app.monitor import run_monitor

    scenario = load_scenario(args.scenario)
    return run_monitor(
        args.interface,
        args.channel,
        bitrate=args.bitrate,
        bus_kwargs=bus_kwargs(args.bus_kwargs),
        telemetry_path=args.telemetry,
        counts_per_rev=scenario.encoder.counts_per_rev,
        duration_s=args.duration,
        force_terminal=True if args.force_terminal else None,
    )


def _check_run_args(args: argparse.Namespace) -> None:
    if args.spin_us is not None and args.interface not in (None, "unixcan"):
        raise DadhilError("--spin-us applies to -i unixcan only")


def _check_spin(args: argparse.Namespace, scenario: Scenario) -> None:
    from dadhil.node.loop import check_fifo_spin

    check_fifo_spin(args.spin_us, args.rt_priority, scenario.period_s)


def cmd_hil(args: argparse.Namespace) -> int:
    from dadhil.app.hil import HilOptions, run_hil
    from dadhil.protocol.codec import Codec
    from firmware_sim.faults import plan_faults

    _check_run_args(args)
    _check_outputs(args)
    record = record_options(args)
    if (args.interface is None) != (args.channel is None):
        raise DadhilError("give both -i and -c, or neither (a private unixcan bus)")
    if args.adapter and args.interface is not None:
        raise DadhilError("--adapter puts an emulated adapter on the private bus: not with -i/-c")
    scenario = _run_scenario(args)
    _check_spin(args, scenario)
    # The whole fault plan, checked as the emulator will check it, before any process starts.
    codec = Codec.load()
    # The whole fault plan in the scenario the emulator reads (one way in, as TOML).
    scenario = dataclasses.replace(
        scenario, faults=plan_faults(scenario, args.fault or (), codec.messages)
    )
    opts = HilOptions(
        scenario=scenario,
        duration_s=args.duration,
        interface=args.interface,
        channel=args.channel,
        bitrate=args.bitrate,
        bus_kwargs=_controller_bus_kwargs(args),
        spin_us=args.spin_us,
        monitor=_wants_monitor(args),
        rt_priority=args.rt_priority,
        cpu=args.cpu,
        encoder_timeout_ms=args.encoder_timeout_ms,
        record=record,
        adapter=args.adapter,
    )
    summary = run_hil(opts, codec).summary
    title = f"dadhil hil: {summary.loop.scenario} ({summary.timing})"
    return _finish(args, title, summary.to_dict())


# Commands whose modules import the control design and matplotlib (two seconds here):
# their parsers are built only when they are the command run.
_HEAVY_COMMANDS = {
    "replay": (
        "dadhil.app.replay",
        "add_replay_command",
        "send an MCAP bus log onto a CAN bus with its recorded timing",
    ),
    "rerun": (
        "dadhil.app.rerun",
        "add_rerun_command",
        "re-run the controller offline on a recorded run and compare its torques",
    ),
    "report": (
        "dadhil.app.logreport",
        "add_report_command",
        "figures and a summary of a recorded run",
    ),
    "sweep": (
        "dadhil.app.sweep",
        "add_sweep_command",
        "robustness study: a Monte Carlo or grid of truth plants on Dask",
    ),
    "check": (
        "dadhil.app.check",
        "add_check_command",
        "preflight of a new rig: nodes, rates, states, encoder noise, bus load; --jog: signs, gap",
    ),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``dadhil`` parser; ``command``: the sub-command about to run (None: all of them)."""
    parser = OneLineParser(
        prog="dadhil",
        description="dadhil: hardware-in-the-loop bridge over CAN for a drive-anti-drive "
        "pendulum with backlash (offline simulation, ablation, HIL, real-time controller).",
    )
    parser.add_argument("--version", action="version", version=f"dadhil {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    scen_help = f"packaged scenario ({', '.join(builtin_scenarios())}) or a .toml path"

    sim = sub.add_parser("sim", help="offline closed-loop simulation of one design")
    sim.add_argument("--scenario", default="paper", help=scen_help)
    sim.add_argument("--drive", choices=("dual", "single"), help="override the scenario's drive")
    sim.add_argument(
        "--observer", choices=("luenberger", "kalman", "none"), help="override the observer"
    )
    sim.add_argument("--law", choices=("regulator", "pid"), help="override the control law")
    sim.add_argument(
        "--design",
        choices=("scenario", "best"),
        default="scenario",
        help="scenario: the [controller] table; best: with the [best] overrides",
    )
    sim.add_argument("--json", metavar="OUT.json", help="write the metrics summary")
    sim.add_argument("--plot", metavar="OUT.png", help="write a plot of the run")
    sim.add_argument("--quiet", action="store_true", help="print nothing on success")
    sim.set_defaults(func=cmd_sim)

    cmp_ = sub.add_parser("compare", help="ablation: single/dual drive, observer, PID, best")
    cmp_.add_argument("--scenario", default="paper", help=scen_help)
    cmp_.add_argument("--out", required=True, metavar="DIR", help="output directory")
    cmp_.add_argument("--quiet", action="store_true", help="print nothing on success")
    cmp_.set_defaults(func=cmd_compare)

    for name, helptext in (
        ("run", "real-time controller loop on a CAN bus"),
        ("hil", "emulator process + controller on a private bus: the HIL demo"),
    ):
        p = sub.add_parser(
            name,
            help=helptext,
            description=helptext,
            formatter_class=argparse.RawDescriptionHelpFormatter,
            epilog=fault_help() if name == "hil" else None,
        )
        add_bus_arguments(p)  # run: or the scenario's [bus], or python-can's own config
        add_host_arguments(p)
        p.add_argument("--scenario", default="paper", help=scen_help)
        p.add_argument(
            "--duration",
            type=number(0, 86400, lo_open=True),
            help="run time, s (default: the scenario's)",
        )
        p.add_argument(
            "--rate", type=number(0, lo_open=True), help="loop rate, Hz (default: the scenario's)"
        )
        p.add_argument(
            "--timing",
            choices=("realtime", "lockstep"),
            default="realtime",
            help="lockstep: the emulator advances one period per command pair",
        )
        p.add_argument(
            "--encoder-timeout-ms",
            type=number(0, 60_000, lo_open=True),
            help="SAFE after this long without a valid ENC_POS (default: 3 periods)",
        )
        p.add_argument(
            "--spin-us",
            type=number(0, 1e6, hi_open=True),
            help="busy-poll from this long before the next ENC_POS is due to this long after "
            "it, blocking in the kernel otherwise, so that every period sleeps once (default "
            "100; 0: never spin); on unixcan also python-can recv's spin before it sleeps",
        )
        p.add_argument(
            "--profile",
            choices=("dadhil", "odrive"),
            help="the drives' protocol: dadhil (our DBC, E2E) or odrive (CAN Simple 0.6); "
            "default: the scenario's [drive] profile",
        )
        p.add_argument(
            "--angle-source",
            choices=ANGLE_SOURCES,
            help="the controller's load angle: load (ENC_POS), motor (mean of both ODrive "
            "axes' estimates, through the gear) or motor1 (drive 1's); odrive only; "
            "default: the scenario's [drive] angle_source",
        )
        p.add_argument(
            "--torque-limit",
            type=number(0, lo_open=True),
            metavar="NM",
            help="clamp every drive command at NM (motor side; the scenario's "
            "drive.torque_limit_nm): a first run on a new rig with a low one",
        )
        p.add_argument("--json", metavar="OUT.json", help="write the summary")
        add_record_arguments(p)
        p.add_argument(
            "--quiet", action="store_true", help="no live view (dadhil monitor), no tables"
        )
        if name == "run":
            p.add_argument(
                "--encoder-skips",
                action="store_true",
                help="the encoder is dadhil's emulator (python -m firmware_sim, realtime), "
                "which skips periods when the host stalls it: tell them by its frames' bus "
                "times and coast through them (dadhil hil does this itself); never with a "
                "real encoder",
            )
        if name == "hil":
            p.add_argument(
                "--fault", action="append", metavar="KIND:key=value,...",
                help="inject a fault in the emulator (repeatable)",
            )  # fmt: skip
            p.add_argument(
                "--adapter",
                choices=("slcan",),
                help="slcan: the controller on python-can's slcan interface, through an "
                "emulated USB-CAN adapter on a pseudo-terminal (private bus only)",
            )
        p.set_defaults(func=cmd_run if name == "run" else cmd_hil)

    mon = sub.add_parser(
        "monitor",
        help="live view of a controller and its rig from another process (any bus)",
        description="A bus peer that decodes every frame (and, with --telemetry, the "
        "controller's own figures) and draws a live view on stderr until Ctrl-C.",
    )
    add_bus_arguments(mon, required=True)
    mon.add_argument("--telemetry", metavar="PATH", help="Unix socket the controller reports to")
    mon.add_argument("--scenario", default="paper", help="for the encoder's counts per rev")
    mon.add_argument("--duration", type=number(0, lo_open=True), help="stop after S seconds")
    mon.add_argument("--force-terminal", action="store_true", help=argparse.SUPPRESS)
    mon.set_defaults(func=cmd_monitor)

    add_log_commands(sub)
    add_record_command(sub)
    for name, (module, adder, helptext) in _HEAVY_COMMANDS.items():
        if command in (None, name):
            getattr(importlib.import_module(module), adder)(sub)
        else:  # listed in --help; its module (and its imports) load only when it runs
            sub.add_parser(name, help=helptext, add_help=False)

    sub.add_parser(
        "emulate", help="the firmware emulator (python -m firmware_sim); see dadhil emulate -h"
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    restore = remember_interrupts()  # a Ctrl-C while the command starts is never lost
    try:
        return _main(list(sys.argv[1:] if argv is None else argv))
    finally:
        restore()


def _main(args_list: list[str]) -> int:
    if args_list[:1] == ["emulate"]:  # its options are the emulator's own: hand them over whole
        from firmware_sim.__main__ import main as emulator_main

        return int(emulator_main(args_list[1:], prog="dadhil emulate"))
    parser = build_parser(args_list[0] if args_list else "")
    return run_command(parser.parse_args(args_list))


if __name__ == "__main__":
    sys.exit(main())
