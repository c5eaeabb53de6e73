"""``dadhil rerun FILE.mcap``: the controller again, offline, on a recorded run's frames.

What it is for
    The regression check of a controller change against bench logs. The
    recording of ``dadhil run/hil --record`` holds every frame the controller
    received and sent, in causal order (each received frame before the
    commands it caused), the scenario (attachment ``scenario.toml``) and the
    supervisor's rules (metadata ``dadhil.supervisor``). A fresh
    :class:`~dadhil.node.supervisor.Supervisor` (the pure core: no bus, no
    clock) is fed the received frames with their timestamps as its time, and
    each RUNNING cycle's commands are compared with the commands recorded after
    the same frame: decoded torques through the drive profile's codec (our DBC, or
    ODrive CAN Simple's Set_Input_Torque), cycle by cycle. For the
    same scenario and version, ``max_torque_diff`` is 0 exactly; ``--scenario``
    re-runs a changed design on the same readings.

Limits
    The readings are the recorded ones: a changed controller's different
    torques do not move the recorded plant (open loop on the recorded
    closed-loop data). Timer-driven behaviour (the heartbeat while the
    encoder is silent, the SAFE window) is replayed at frame arrivals only, so
    a run that ended in SAFE is compared up to its SAFE entry.

Many logs, one engine (``dadhil rerun A.mcap B.mcap ... [--scheduler tcp://HOST:8786]``)
    Re-checking a controller change against every bench log there is: each log
    is re-run as :func:`rerun` does it, as one Dask task on the sweeps' engine
    (:func:`dadhil.app.sweep.dask_client`: a LocalCluster, or the cluster at
    ``--scheduler``), and tabulated: ``max_torque_diff`` and the recorded run's
    tracking metrics (:func:`dadhil.app.logreport.run_metrics`). A log's bytes
    travel with its task, so workers need no shared file system; a log that
    cannot be re-run (not a recording, no cycle) is a row with its error, and the
    command then exits 2 after the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import can
from mcap.records import Attachment, Metadata

from dadhil.bus.mcaplog import McapLogError, McapReader, open_log, scan
from dadhil.config import DriveConfig, Scenario, load_scenario
from dadhil.errors import DadhilError
from dadhil.node.events import Phase, SupervisorOptions
from dadhil.node.recorder import SUPERVISOR_METADATA
from dadhil.node.supervisor import Supervisor
from dadhil.protocol import odrive
from dadhil.protocol.codec import Codec
from dadhil.protocol.values import DriveMode

SCENARIO_ATTACHMENT = "scenario.toml"


@dataclass(frozen=True)
class RecordedRun:
    """What a controller recording holds for a re-run."""

    frames: list[can.Message]  # file order
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]


def read_recording(path: str | os.PathLike[str]) -> RecordedRun:
    """Frames, metadata and attachments of an MCAP file (a cut file: its complete part)."""
    name = os.fspath(path)
    with McapReader(name) as reader:
        frames = [msg for _, msg in reader.frames()]
    metadata: dict[str, dict[str, str]] = {}
    attachments: dict[str, bytes] = {}
    with open_log(name) as f:
        for record in scan(f, name):
            if isinstance(record, Metadata):
                metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Attachment):
                attachments[record.name] = bytes(record.data)
    return RecordedRun(frames, metadata, attachments)


def recorded_scenario(run: RecordedRun, source: str) -> Scenario:
    """The scenario of the recording (its ``scenario.toml`` attachment)."""
    text = run.attachments.get(SCENARIO_ATTACHMENT)
    if text is None:
        raise McapLogError(
            f"{source}: no {SCENARIO_ATTACHMENT} attachment (not a dadhil run --record "
            "recording?): give --scenario"
        )
    with tempfile.TemporaryDirectory(prefix="dadhil-rerun-") as tmp:
        file = Path(tmp) / SCENARIO_ATTACHMENT
        file.write_bytes(text)
        return load_scenario(str(file))


def recorded_options(run: RecordedRun, source: str) -> SupervisorOptions:
    meta = run.metadata.get(SUPERVISOR_METADATA)
    if meta is None or "options" not in meta:
        raise McapLogError(
            f"{source}: no {SUPERVISOR_METADATA} metadata: not recorded by dadhil run/hil --record"
        )
    try:
        values = json.loads(meta["options"])
        known = {f.name for f in fields(SupervisorOptions)}
        return SupervisorOptions(**{k: v for k, v in values.items() if k in known})
    except (ValueError, TypeError) as exc:
        raise McapLogError(
            f"{source}: {SUPERVISOR_METADATA} metadata does not parse: {exc}"
        ) from None


@dataclass(frozen=True)
class RerunReport:
    """The comparison, cycle by cycle; :meth:`to_dict` is its JSON."""

    file: str
    scenario: str
    frames_fed: int
    cycles_compared: int
    cycles_unmatched: int  # re-run cycles without recorded commands after their frame
    max_torque_diff: float
    max_torque_diff_k: int | None
    rms_torque_diff: float
    mode_mismatches: int
    rerun_phase: str

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _command_decoder(codec: Codec, drive: DriveConfig) -> Callable[[int, bytes], tuple[float, int]]:
    """(torque N m, drive mode) of a command frame, in the scenario's drive profile.

    The ODrive's Set_Input_Torque has no mode: its axis state is the mode, so a
    command is counted as TORQUE (the profile sends it only to armed axes).
    """
    if drive.profile == "odrive":

        def odrive_command(_frame_id: int, data: bytes) -> tuple[float, int]:
            return odrive.parse_set_input_torque(data), int(DriveMode.TORQUE)

        return odrive_command
    decoder = codec.receiver(messages=["DRV1_CMD", "DRV2_CMD"])

    def native_command(frame_id: int, data: bytes) -> tuple[float, int]:
        decoder.reset()  # each frame on its own: the counters are the bus's business
        _, (tau, mode) = decoder.unpack(frame_id, data)
        return float(tau), int(mode)

    return native_command


def rerun(path: str | os.PathLike[str], scenario: Scenario | None = None) -> RerunReport:
    """Feed the recorded received frames to a fresh supervisor and compare the commands."""
    name = os.fspath(path)
    run = read_recording(name)
    options = recorded_options(run, name)
    if scenario is None:
        scenario = recorded_scenario(run, name)
    codec = Codec.load()
    sup = Supervisor(scenario, options, codec=codec)
    decode = _command_decoder(codec, scenario.drive)
    cmd_ids = set(sup.cmd_ids)
    started = False
    pending: tuple[int, list[tuple[float, int]]] | None = None  # the cycle's k, its commands
    fed = compared = unmatched = mismatched_modes = 0
    worst, worst_k, sq = 0.0, None, 0.0
    for msg in run.frames:
        t = msg.timestamp
        if msg.is_rx:
            if pending is not None:
                unmatched += 1
                pending = None
            if not started:
                sup.start(t)
                started = True
            sup.on_timer(t)
            out = sup.on_frame(t, msg.arbitration_id, msg.data, t)
            fed += 1
            if out.cycle is not None and out.commands is not None and sup.phase is not Phase.SAFE:
                values = [decode(frame.arbitration_id, frame.data) for frame in out.commands]
                pending = (out.cycle.k, values)
        elif msg.arbitration_id in cmd_ids and pending is not None:
            try:
                tau, mode = decode(msg.arbitration_id, bytes(msg.data))
            except DadhilError:
                continue
            k, values = pending
            index = 0 if msg.arbitration_id == sup.cmd_ids[0] else 1
            want_tau, want_mode = values[index]
            diff = abs(tau - want_tau)
            if diff > worst:
                worst, worst_k = diff, k
            sq += diff * diff
            if mode != want_mode:
                mismatched_modes += 1
            if index == 1:
                compared += 1
                pending = None
        if sup.done:
            break
    n = max(1, 2 * compared)
    return RerunReport(
        file=name,
        scenario=scenario.name,
        frames_fed=fed,
        cycles_compared=compared,
        cycles_unmatched=unmatched,
        max_torque_diff=worst,
        max_torque_diff_k=worst_k,
        rms_torque_diff=math.sqrt(sq / n),
        mode_mismatches=mismatched_modes,
        rerun_phase=sup.phase.value,
    )


def format_report(report: RerunReport) -> str:
    lines = [
        f"{report.file}: {report.cycles_compared} cycles re-run with scenario {report.scenario}",
        f"  max |torque difference| {report.max_torque_diff:.6g} N m"
        + ("" if report.max_torque_diff_k is None else f" (cycle {report.max_torque_diff_k})"),
        f"  rms torque difference   {report.rms_torque_diff:.6g} N m",
        f"  drive-mode mismatches   {report.mode_mismatches}",
    ]
    if report.cycles_unmatched:
        lines.append(f"  {report.cycles_unmatched} cycles had no recorded commands after them")
    return "\n".join(lines)


def cmd_rerun(args: argparse.Namespace) -> int:
    from dadhil.app.report import check_output_file, save_json

    if args.json:
        check_output_file(Path(args.json), "JSON")
    scenario = load_scenario(args.scenario) if args.scenario else None
    report = rerun(args.file, scenario)
    if report.cycles_compared == 0:
        raise McapLogError(f"{args.file}: no recorded control cycle to compare")
    if args.json:
        save_json(Path(args.json), report.to_dict())
    if not args.quiet:
        print(format_report(report))
    return 0


def add_rerun_command(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "rerun",
        help="re-run the controller offline on a recorded run and compare its torques",
        description="Feed the frames a recorded controller received (dadhil run/hil --record) "
        "to the controller again, offline, and compare its torque commands with the recorded "
        "ones cycle by cycle: max_torque_diff is 0 for the same scenario and version.",
    )
    p.add_argument(
        "files",
        nargs="+",
        metavar="FILE.mcap",
        help="recordings of dadhil run/hil --record; several (or --scheduler): re-run on Dask "
        "and tabulated, one row per log",
    )
    p.add_argument("--scenario", help="re-run this scenario instead of the recorded one")
    p.add_argument("--json", metavar="OUT.json", help="write the comparison")
    p.add_argument(
        "--scheduler",
        metavar="tcp://HOST:8786",
        help="re-run the logs on this Dask cluster (default: a LocalCluster for several logs)",
    )
    p.add_argument(
        "--workers", type=int, help="LocalCluster worker processes (default: one per core)"
    )
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(func=cmd_rerun_files)


def cmd_rerun_files(args: argparse.Namespace) -> int:
    """One log in this process (:func:`cmd_rerun`), several or ``--scheduler`` on Dask."""
    if len(args.files) > 1 or args.scheduler:
        return cmd_rerun_batch(args)
    if args.workers:
        raise DadhilError("--workers: only for several logs or --scheduler")
    return cmd_rerun(argparse.Namespace(**{**vars(args), "file": args.files[0]}))


# ----------------------------------------------------------------- many logs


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
    from dadhil.app.cmdline import DelayedProgress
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
