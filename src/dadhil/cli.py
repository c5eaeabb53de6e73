"""The ``dadhil`` command line.

Sub-commands: ``sim`` (one offline closed-loop run) and ``compare`` (the
ablation study). Every error a user can cause ends as one line on stderr,
``dadhil: error: ...``, and exit status 2; nothing already written is removed.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, Progress, TaskID, TextColumn, TimeRemainingColumn
from rich.table import Table

from dadhil import __version__
from dadhil.config import builtin_scenarios, load_scenario
from dadhil.errors import DadhilError

EXIT_USAGE = 2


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


def _metrics_table(title: str, rows: Sequence[tuple[str, dict[str, Any]]]) -> Table:
    from dadhil.report import METRIC_COLUMNS, fmt_metric

    table = Table(title=title)
    table.add_column("design")
    for _, header, _ in METRIC_COLUMNS:
        table.add_column(header, justify="right")
    for label, metrics in rows:
        table.add_row(label, *(fmt_metric(k, metrics.get(k)) for k, _, _ in METRIC_COLUMNS))
    return table


def _stdout_console() -> Console:
    """Full-width tables on a terminal; 150 columns when piped, so nothing wraps."""
    probe = Console()
    return probe if probe.is_terminal else Console(width=150)


def cmd_sim(args: argparse.Namespace) -> int:
    from dadhil.report import plot_run, save_json
    from dadhil.sim import simulate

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
        console = _stdout_console()
        console.print(_metrics_table(f"dadhil sim: {scenario.name}", [(label, result.metrics)]))
        console.print(
            f"simulated {scenario.duration_s:g} s in {result.wall_s:.3f} s "
            f"({result.realtime_factor:.0f}x real time)"
        )
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from dadhil.report import run_compare

    scenario = load_scenario(args.scenario)
    out = Path(args.out)
    with DelayedProgress(not args.quiet) as bar:
        results = run_compare(scenario, out, progress=bar.update)
    if not args.quiet:
        console = _stdout_console()
        rows = [(v.label, r.metrics) for v, r in results.values()]
        console.print(_metrics_table(f"dadhil compare: {scenario.name}", rows))
        console.print(f"wrote {out / 'compare.md'}, {out / 'compare.json'}, {out / 'compare.png'}")
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors as one line, like every other error."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="dadhil", description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--version", action="version", version=f"dadhil {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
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
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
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


if __name__ == "__main__":
    sys.exit(main())
