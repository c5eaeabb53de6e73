"""``dadhil hil``: the whole stack in one command, emulator and controller on a real bus.

It makes a private ``unixcan`` bus (a fresh 0700 directory, removed at the end)
unless ``-i/-c`` name one (e.g. ``-i socketcan -c vcan0``), starts
``firmware_sim`` as a **separate process** on it, runs the controller node of
:mod:`dadhil.node.loop` in this process, then stops both and reports tracking
and timing metrics. The scenario is parsed once, here, with the command-line
overrides applied; the emulator gets it as a complete scenario file
(:func:`~dadhil.config.dump_scenario`).

Clean-up is unconditional: the emulator is asked to stop (SIGTERM), killed if it
does not within a few seconds, and dies with this process if this process is
killed (``PR_SET_PDEATHSIG``); the bus directory and its socket files are removed.
Both nodes run with the same real-time settings (``--rt-priority``, SCHED_FIFO by
default where permitted); ``--cpu`` pins the controller only.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dadhil.app.recording import RecordOptions, open_recorder
from dadhil.bus.shell import die_with_parent, open_bus
from dadhil.config import Scenario, dump_scenario
from dadhil.errors import DadhilError
from dadhil.node.loop import LoopOptions, check_fifo_spin, run_controller
from dadhil.node.records import CycleLog, LoopSummary
from dadhil.node.supervisor import Supervisor
from dadhil.protocol.codec import Codec
from firmware_sim.summary import EmulatorSummary

HIL_ENCODER_TIMEOUT_MS = 45.0
"""The encoder timeout of a realtime ``dadhil hil`` run unless one is given.

``dadhil hil`` plays a simulated rig on a general-purpose host, which stalls
processes for 3-10 ms several times per 10 s, and on bad days for 25-30 ms
(README): the rig default of 3 periods would end such runs in SAFE although
nothing is wrong with the rig. 45 ms tolerates those stalls and stays below
the drives' 50 ms command watchdog, so a controller that really stops still
trips the drives second.
``dadhil run`` against a rig keeps 3 periods.
"""

_WORKDIR = re.compile(r"dadhil-(?:hil|bus)-(\d+)-")


def remove_stale_workdirs(tmp: str | None = None) -> list[str]:
    """Remove the work and bus directories of ``dadhil hil`` runs whose process is gone.

    A run killed with SIGKILL cannot clean up; the next one does. Only
    directories (never links) owned by this user, named with a dead PID.
    """
    base = Path(tmp or tempfile.gettempdir())
    removed = []
    with contextlib.suppress(OSError):
        for entry in os.scandir(base):
            match = _WORKDIR.match(entry.name)
            if match is None:
                continue
            try:
                st = entry.stat(follow_symlinks=False)
            except OSError:
                continue
            if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid():
                continue
            if _alive(int(match.group(1))):
                continue
            shutil.rmtree(entry.path, ignore_errors=True)
            removed.append(entry.path)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's: not ours to judge
    return True


@dataclass(frozen=True)
class HilOptions:
    scenario: Scenario  # with the run's overrides (rate, timing) already applied
    duration_s: float | None = None
    interface: str | None = None  # None: a private unixcan bus
    channel: str | None = None
    bitrate: int | None = None
    bus_kwargs: dict[str, Any] = field(default_factory=dict)  # the controller's can.Bus
    monitor: bool = False  # a `dadhil monitor` process draws the live view
    monitor_stderr: int | None = None  # where it draws (None: this process's stderr)
    rt_priority: int | None = None  # both nodes' (None: SCHED_FIFO by default where permitted)
    cpu: int | None = None  # the controller's
    emulator_args: tuple[str, ...] = ()
    encoder_timeout_ms: float | None = None
    record: RecordOptions = field(default_factory=RecordOptions)  # --record, --foxglove
    adapter: str | None = None  # "slcan": the controller behind an emulated USB-CAN adapter
    spin_us: float | None = None  # the controller's busy-poll around each ENC_POS (None: 100)


@contextlib.contextmanager
def emulator_process(
    scenario_file: Path,
    interface: str,
    channel: str,
    bitrate: int | None,
    env: dict[str, str],
    workdir: Path,
    extra: tuple[str, ...] = (),
) -> Iterator[subprocess.Popen[bytes]]:
    """``python -m firmware_sim`` on the bus; always stopped on exit."""
    cmd = [
        sys.executable, "-m", "firmware_sim", "-i", interface, "-c", channel,
        "--scenario", str(scenario_file), "--json", str(workdir / "emulator.json"),
    ]  # fmt: skip
    if bitrate:
        cmd += ["-b", str(bitrate)]
    cmd += list(extra)
    with _child(cmd, env, stdout=workdir / "emulator.log", stderr=subprocess.STDOUT) as child:
        yield child


SLCAN_BITRATE = 1_000_000


@contextlib.contextmanager
def slcan_adapter_process(channel: str, env: dict[str, str], workdir: Path) -> Iterator[str]:
    """An emulated USB-CAN (slcan) adapter bridging unixcan ``channel`` to a pseudo-terminal.

    Yields the terminal's path once the adapter serves it; the adapter is always
    stopped on exit. Its log is ``workdir/slcan.log``.
    """
    link = workdir / "ttyCAN"
    cmd = [
        sys.executable, "-m", "dadhil.bus.slcan_adapter", "-i", "unixcan", "-c", channel,
        "--link", str(link), "-b", str(SLCAN_BITRATE),
    ]  # fmt: skip
    with _child(cmd, env, stderr=workdir / "slcan.log") as child:
        deadline = time.monotonic() + 60.0
        while not link.exists():
            if child.poll() is not None or time.monotonic() > deadline:
                raise DadhilError(
                    f"the slcan adapter did not start: {_tail(workdir / 'slcan.log')}"
                )
            time.sleep(0.02)
        yield str(link)


@contextlib.contextmanager
def monitor_process(
    interface: str,
    channel: str,
    env: dict[str, str],
    telemetry: Path | None,
    stderr: int | None = None,
    bitrate: int | None = None,
) -> Iterator[subprocess.Popen[bytes]]:
    """``dadhil monitor`` on the bus, drawing on ``stderr``; stopped on exit.

    The live view is drawn by its own process, so drawing never takes the
    controller's cycles (the interpreter's lock included).
    """
    cmd = [sys.executable, "-m", "dadhil", "monitor", "-i", interface, "-c", channel]
    if telemetry is not None:
        cmd += ["--telemetry", str(telemetry)]
    if bitrate:
        cmd += ["-b", str(bitrate)]
    if stderr is not None:
        cmd += ["--force-terminal"]
    with _child(cmd, env, stderr=stderr) as child:
        # Its start (imports) must not compete with the nodes' first cycles: wait for it.
        deadline = time.monotonic() + 30.0
        while (
            telemetry is not None
            and not telemetry.exists()
            and child.poll() is None
            and time.monotonic() < deadline
        ):
            time.sleep(0.02)
        yield child


@contextlib.contextmanager
def _child(
    cmd: list[str],
    env: dict[str, str],
    *,
    stdout: Path | None = None,
    stderr: Path | int | None = subprocess.DEVNULL,
) -> Iterator[subprocess.Popen[bytes]]:
    """A child process of this run: no stdin, output to a log file (a Path) or as given,
    dead with its parent (PR_SET_PDEATHSIG), and always stopped (:func:`_stop`) on exit."""
    with contextlib.ExitStack() as stack:
        out: Any = subprocess.DEVNULL
        if stdout is not None:
            out = stack.enter_context(stdout.open("wb"))
        err: Any = stack.enter_context(stderr.open("wb")) if isinstance(stderr, Path) else stderr
        child = subprocess.Popen(
            cmd, env=env, stdin=subprocess.DEVNULL, stdout=out, stderr=err,
            preexec_fn=die_with_parent,
        )  # fmt: skip
        try:
            yield child
        finally:
            _stop(child)


def _stop(child: subprocess.Popen[bytes]) -> None:
    """SIGTERM, then SIGKILL if it has not exited within 5 s."""
    if child.poll() is None:
        child.send_signal(signal.SIGTERM)
        try:
            child.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


def _tail(path: Path, lines: int = 3) -> str:
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return " | ".join(text[-lines:])


@dataclass(frozen=True)
class HilSummary:
    """The controller's summary, the emulator's, and how the emulator ended."""

    loop: LoopSummary
    emulator: EmulatorSummary | None  # None: it wrote none (it died)
    timing: str
    emulator_exit: str | None = None  # "emulator exited 1: <its last lines>" when it failed
    encoder_timeout: str = ""  # the timeout and why it was chosen

    @property
    def cause(self) -> str | None:
        """Why the run ended in SAFE (None after a clean run), with the emulator's exit."""
        cause = self.loop.cause
        if cause is not None and self.emulator_exit is not None:
            return f"{cause} ({self.emulator_exit})"
        return cause

    @property
    def gap_crossings(self) -> int | None:
        """Times a mesh entered its gap, from the emulator's truth plant."""
        return None if self.emulator is None else self.emulator.gap_crossings

    def to_dict(self) -> dict[str, Any]:
        out = self.loop.to_dict()
        out["cause"] = self.cause
        if self.emulator is not None:
            out["emulator"] = self.emulator.to_dict()
            out["gap_crossings"] = self.emulator.gap_crossings
        out["timing"] = self.timing
        out["encoder_timeout"] = self.encoder_timeout
        return out


@dataclass
class HilResult:
    summary: HilSummary
    log: CycleLog  # the controller's per-cycle records

    @property
    def cause(self) -> str | None:
        return self.summary.cause


def run_hil(opts: HilOptions, codec: Codec | None = None) -> HilResult:
    """Run the HIL demo; ``result.cause`` says why it ended in SAFE, if it did.

    ``codec``: the DBC the caller loaded already (the controller's; the emulator
    process loads its own).
    """
    scenario = opts.scenario
    spin_us = opts.bus_kwargs.get("busy_poll_us") if opts.spin_us is None else opts.spin_us
    check_fifo_spin(spin_us, opts.rt_priority, scenario.period_s)
    timeout_ms: float | None
    if opts.encoder_timeout_ms is not None:
        timeout_ms, why = opts.encoder_timeout_ms, "as given"
    elif scenario.emulator.timing == "realtime":
        timeout_ms = HIL_ENCODER_TIMEOUT_MS
        why = "dadhil hil's default: tolerates host stalls, below the drives' 50 ms watchdog"
    else:
        timeout_ms, why = None, "lockstep default: wall-clock silence is a slow host"
    options = LoopOptions.for_run(
        scenario,
        duration_s=opts.duration_s,
        encoder_timeout_ms=timeout_ms,
        rt_priority=opts.rt_priority,
        cpu=opts.cpu,
        # The emulator is ours: wait as long as its start takes (seconds of imports
        # on a slow host), but stop at once if it exits (peer_alive below).
        start_timeout_s=120.0,
        # It skips periods when the host stalls it, and on unixcan its frames carry its
        # send times; python-can's slcan stamps them when it reads them (no slots).
        encoder_may_skip=opts.adapter is None,
        **({} if opts.spin_us is None else {"spin_s": opts.spin_us * 1e-6}),
    )
    remove_stale_workdirs()
    work = Path(tempfile.mkdtemp(prefix=f"dadhil-hil-{os.getpid()}-"))  # 0700
    cleanup = [work]
    try:
        scenario_file = work / "scenario.toml"
        scenario_file.write_text(dump_scenario(scenario))
        env = dict(os.environ)
        supervisor = Supervisor(scenario, options.supervisor, codec=codec)  # built once
        bus_kwargs = {"can_filters": supervisor.can_filters, **opts.bus_kwargs}
        if opts.interface is None:
            interface, channel = "unixcan", "hil"
            # A Unix socket path has at most 107 bytes: keep the bus directory short.
            if len(str(work)) <= 60:
                base = work / "bus"
                base.mkdir(mode=0o700)
            else:
                base = Path(tempfile.mkdtemp(prefix=f"dadhil-bus-{os.getpid()}-", dir="/tmp"))
                cleanup.append(base)
            env["DADHIL_UNIXCAN_DIR"] = str(base)
            bus_kwargs["base_dir"] = str(base)
        else:
            interface = opts.interface
            channel = opts.channel or ""
            if not channel:
                raise DadhilError("-i given without -c: name the channel too")
        exit_detail = None
        telemetry = work / "telemetry.sock" if opts.monitor else None
        with contextlib.ExitStack() as stack:
            if opts.monitor:  # first: it is ready before the nodes start
                stack.enter_context(
                    monitor_process(
                        interface, channel, env, telemetry, opts.monitor_stderr, opts.bitrate
                    )
                )
            # The emulator reads the scenario (its faults, its drive profile and nodes)
            # from the file. The rig's brake waits for the controller's RUNNING
            # heartbeat with either profile (our fixture, not the drives' protocol).
            emulator_args = (*opts.emulator_args, "--release", "running")
            if opts.rt_priority is not None:  # else the emulator's default: the same
                emulator_args += ("--rt-priority", str(opts.rt_priority))
            child = stack.enter_context(
                emulator_process(
                    scenario_file, interface, channel, opts.bitrate, env, work, emulator_args
                )
            )
            recorder = open_recorder(opts.record, scenario, channel)
            if opts.adapter == "slcan":
                # The emulator stays on the private unixcan bus; the controller reaches it
                # through python-can's stock slcan interface on the adapter's terminal.
                tty = stack.enter_context(slcan_adapter_process(channel, env, work))
                slcan_kwargs = {k: v for k, v in bus_kwargs.items() if k != "base_dir"}
                slcan_kwargs.pop("busy_poll_us", None)
                bus = open_bus("slcan", tty, SLCAN_BITRATE, sleep_after_open=0, **slcan_kwargs)
            else:
                bus = open_bus(interface, channel, opts.bitrate, **bus_kwargs)
            try:
                loop = run_controller(
                    bus,
                    scenario,
                    options,
                    supervisor=supervisor,
                    telemetry=None if telemetry is None else str(telemetry),
                    peer_alive=lambda: child.poll() is None,
                    recorder=recorder,
                )
            finally:
                bus.shutdown()
            assert loop.summary is not None
            code = child.poll()
            if loop.summary.cause and code not in (None, 0):
                exit_detail = f"emulator exited {code}: {_tail(work / 'emulator.log')}"
        emulator = None
        emu_file = work / "emulator.json"
        if emu_file.exists():
            with contextlib.suppress(ValueError, OSError, DadhilError):
                emulator = EmulatorSummary.from_dict(json.loads(emu_file.read_text()))
        timeout_s = options.supervisor.encoder_timeout_periods * scenario.period_s
        rule = f"{timeout_s * 1e3:g} ms, {why}"
        summary = HilSummary(
            loop.summary, emulator, scenario.emulator.timing, exit_detail, encoder_timeout=rule
        )
        return HilResult(summary, loop.log)
    finally:
        for path in cleanup:
            shutil.rmtree(path, ignore_errors=True)
