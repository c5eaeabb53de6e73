"""``dadhil rerun A.mcap B.mcap ... [--scheduler tcp://HOST:8786]``: many logs, one engine.

What it is for
    Re-checking a controller change against every bench log there is. Each log
    is re-run exactly as ``dadhil rerun FILE.mcap`` does it
    (:func:`dadhil.app.rerun.rerun`), as one Dask task on the sweeps' engine
    (:func:`dadhil.app.sweep.dask_client`: a LocalCluster, or the cluster at
    ``--scheduler``), and tabulated: ``max_torque_diff`` and the recorded run's
    tracking metrics (:func:`dadhil.app.logreport.run_metrics`).

Limits
    A log's bytes travel with its task, so workers need no shared file system;
    a log of hundreds of megabytes goes through the scheduler too. A log that
    cannot be re-run (not a recording, no cycle) is a row with its error, and
    the command then exits 2 after the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dadhil.app.rerun import RerunReport, rerun
from dadhil.config import Scenario, load_scenario
from dadhil.errors import DadhilError


@dataclass(frozen=True)
class LogJob:
    name: str  # as the user gave it
    data: bytes
    scenario: Scenario | None  # None: the log's recorded scenario


@dataclass(frozen=True)
class LogRow:
    """One log's re-run, or why it could not be re-run (``error``)."""

    file: str
    report: RerunReport | None
    metrics: dict[str, Any] | None  # of the recorded run (its readings), not of the re-run
    error: str | None

    def to_dict(self) -> dict[str, Any]:
        return {
            "file": self.file,
            **(self.report.to_dict() if self.report is not None else {}),
            "metrics": self.metrics,
            "error": self.error,
        }


def rerun_log(job: LogJob) -> LogRow:
    """Re-run one log from its bytes (a Dask task: any worker, any machine)."""
    from dadhil.app.logreport import read_recording, run_metrics

    with tempfile.TemporaryDirectory(prefix="dadhil-rerun-") as tmp:
        path = Path(tmp) / (Path(job.name).name or "log.mcap")
        path.write_bytes(job.data)
        try:
            report = rerun(path, job.scenario)
            if report.cycles_compared == 0:
                raise DadhilError(f"{path}: no recorded control cycle to compare")
            metrics = run_metrics(read_recording(path))
        except DadhilError as exc:
            return LogRow(job.name, None, None, str(exc).replace(str(path), job.name))
    return LogRow(job.name, dataclasses.replace(report, file=job.name), metrics, None)


def rerun_logs(
    files: Sequence[str],
    scenario: Scenario | None = None,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[LogRow]:
    """Every log re-run on the engine; rows in the order of ``files``."""
    from dadhil.app.sweep import dask_client

    jobs = [LogJob(f, _read_log(f), scenario) for f in files]
    rows: list[LogRow | None] = [None] * len(jobs)
    with dask_client(scheduler, workers or min(len(jobs), _local_workers())) as engine:
        for done, (i, row) in enumerate(engine.map_completed(rerun_log, jobs), 1):
            rows[i] = row
            if progress is not None:
                progress(done, len(jobs))
    assert all(r is not None for r in rows)
    return [r for r in rows if r is not None]


def _read_log(name: str) -> bytes:
    """The bytes of a regular file (checked before any worker starts)."""
    path = Path(name)
    if not path.is_file():
        reason = "not a regular file" if path.exists() else "no such file"
        raise DadhilError(f"{name}: cannot read the recording: {reason}")
    try:
        return path.read_bytes()
    except OSError as exc:
        raise DadhilError(f"{name}: cannot read the recording ({exc.strerror or exc})") from None


def _local_workers() -> int:
    from dadhil.app.sweep import local_workers

    return local_workers()


COLUMNS = (
    ("max_torque_diff", "max |dtau| [N m]", "{:.3g}"),
    ("rms_torque_diff", "rms dtau [N m]", "{:.3g}"),
    ("cycles_compared", "cycles", "{:d}"),
    ("rmse_rad", "RMSE [rad]", "{:.5f}"),
    ("rmse_steady_rad", "RMSE 2nd half [rad]", "{:.6f}"),
    ("settling_time_s", "settling [s]", "{:.3f}"),
    ("recovery_time_s", "recovery [s]", "{:.3f}"),
    ("max_abs_error_rad", "max |e| [rad]", "{:.4f}"),
)


def format_table(rows: Sequence[LogRow]) -> str:
    """A plain-text table, one log a line (the errors after it)."""
    header = ["log", *(title for _, title, _ in COLUMNS)]
    body = []
    for r in rows:
        if r.report is None:
            body.append([r.file, "error", *([""] * (len(COLUMNS) - 1))])
            continue
        values = {**r.report.to_dict(), **(r.metrics or {})}
        cells = []
        for key, _, pattern in COLUMNS:
            v = values.get(key)
            cells.append("never" if v is None else pattern.format(v))
        body.append([r.file, *cells])
    widths = [max(len(row[i]) for row in [header, *body]) for i in range(len(header))]
    lines = [
        "  ".join(
            c.ljust(w) if i == 0 else c.rjust(w)
            for i, (c, w) in enumerate(zip(row, widths, strict=True))
        )
        for row in [header, *body]
    ]
    lines += [r.error for r in rows if r.error]  # each names its file
    return "\n".join(lines)


def cmd_rerun_batch(args: argparse.Namespace) -> int:
    """``dadhil rerun`` with several logs or ``--scheduler``."""
    from dadhil.app.cli import DelayedProgress
    from dadhil.app.report import check_output_file, save_json

    if args.json:
        check_output_file(Path(args.json), "JSON")
    if args.workers is not None and args.workers < 1:
        raise DadhilError(f"--workers {args.workers}: expected a whole number >= 1")
    if args.scheduler and args.workers:
        raise DadhilError("--workers starts a LocalCluster: not with --scheduler")
    scenario = load_scenario(args.scenario) if args.scenario else None
    with DelayedProgress(not args.quiet) as bar:
        rows = rerun_logs(
            args.files,
            scenario,
            scheduler=args.scheduler,
            workers=args.workers,
            progress=lambda done, total: bar.update("re-running", done / total),
        )
    if args.json:
        save_json(Path(args.json), [r.to_dict() for r in rows])
    failed = [r for r in rows if r.error]
    if not args.quiet:
        print(format_table(rows))
    if failed:
        raise DadhilError(
            f"{len(failed)} of {len(rows)} logs could not be re-run; first: {failed[0].error}"
        )
    return 0
