"""``dadhil hil``: the whole stack in one command, emulator and controller on a real bus.

It makes a private ``unixcan`` bus (a fresh 0700 directory, removed at the end)
unless ``-i/-c`` name one (e.g. ``-i socketcan -c vcan0``), starts
``firmware_sim`` as a **separate process** on it, runs the controller loop of
:mod:`dadhil.node.loop` in this process, then stops both and reports tracking and
timing metrics. The emulator gets the same scenario, with the command-line
overrides (rate, timing) written into a small scenario file that inherits it.

Clean-up is unconditional: the emulator is asked to stop (SIGTERM), killed if it
does not within a few seconds, and dies with this process if this process is
killed (``PR_SET_PDEATHSIG``); the bus directory and its socket files are removed.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dadhil.config import Scenario, load_scenario
from dadhil.errors import ConfigError, DadhilError
from dadhil.node.loop import (
    ControlLoop,
    LoopOptions,
    open_bus,
    run_controller,
)

PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


@dataclass(frozen=True)
class HilOptions:
    scenario: str
    duration_s: float | None = None
    rate_hz: float | None = None
    timing: str = "realtime"
    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    dashboard: bool = False
    realtime: bool = False
    cpu: int | None = None
    emulator_args: tuple[str, ...] = ()
    encoder_timeout_ms: float | None = None
    busy_poll_us: float | None = None  # unixcan: spin this long in recv before sleeping


def scenario_override(base: str, rate_hz: float | None, timing: str) -> str:
    """TOML of a scenario that inherits ``base`` and sets the run's overrides.

    A new loop rate keeps the base's command delay unless that is longer than
    the new period, which it then becomes (the design supports one period).
    """
    ref = base if not (base.endswith(".toml") or Path(base).exists()) else str(Path(base).resolve())
    name = load_scenario(base).name
    lines = [
        f"base = {json.dumps(ref)}",
        f"name = {json.dumps(name)}",
        "[emulator]",
        f"timing = {json.dumps(timing)}",
    ]
    if rate_hz is not None:
        delay = min(load_scenario(base).loop.command_delay_s, 1.0 / rate_hz)
        lines += ["[loop]", f"rate_hz = {rate_hz!r}", f"command_delay_s = {delay!r}"]
    return "\n".join(lines) + "\n"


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
        "--scenario", str(scenario_file), "--summary-json", str(workdir / "emulator.json"),
    ]  # fmt: skip
    if bitrate:
        cmd += ["-b", str(bitrate)]
    cmd += list(extra)
    log_file = (workdir / "emulator.log").open("wb")
    child = subprocess.Popen(
        cmd,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=log_file,
        stderr=subprocess.STDOUT,
        preexec_fn=_die_with_parent,
    )
    try:
        yield child
    finally:
        if child.poll() is None:
            child.send_signal(signal.SIGTERM)
            try:
                child.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
        log_file.close()


def _tail(path: Path, lines: int = 3) -> str:
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return " | ".join(text[-lines:])


@dataclass
class HilResult:
    summary: dict[str, Any]  # controller summary, with the emulator's under "emulator"
    loop: ControlLoop  # per-cycle records in .log

    @property
    def cause(self) -> str | None:
        cause = self.summary.get("cause")
        return None if cause is None else str(cause)


def run_hil(opts: HilOptions) -> HilResult:
    """Run the HIL demo; the summary's ``cause`` says why it ended in SAFE, if it did."""
    scenario: Scenario = load_scenario(opts.scenario)  # validate before starting anything
    work = Path(tempfile.mkdtemp(prefix="dadhil-hil-"))  # 0700
    cleanup = [work]
    try:
        scenario_file = work / "scenario.toml"
        scenario_file.write_text(scenario_override(opts.scenario, opts.rate_hz, opts.timing))
        try:
            scenario = load_scenario(str(scenario_file))
        except ConfigError as exc:
            raise ConfigError(
                str(exc).replace(f"{scenario_file}: loop.rate_hz", "--rate")
            ) from None
        env = dict(os.environ)
        bus_kwargs: dict[str, Any] = {}
        if opts.interface is None:
            interface, channel = "unixcan", "hil"
            # A Unix socket path has at most 107 bytes: keep the bus directory short.
            if len(str(work)) <= 60:
                base = work / "bus"
                base.mkdir(mode=0o700)
            else:
                base = Path(tempfile.mkdtemp(prefix="dadhil-bus-", dir="/tmp"))
                cleanup.append(base)
            env["DADHIL_UNIXCAN_DIR"] = str(base)
            bus_kwargs["base_dir"] = str(base)
            if opts.busy_poll_us is not None:
                bus_kwargs["busy_poll_us"] = opts.busy_poll_us
        else:
            interface = opts.interface
            channel = opts.channel or ""
            if not channel:
                raise DadhilError("-i given without -c: name the channel too")
        options = LoopOptions.for_run(
            scenario,
            duration_s=opts.duration_s,
            timing=opts.timing,
            encoder_timeout_ms=opts.encoder_timeout_ms,
            realtime=opts.realtime,
            cpu=opts.cpu,
            # The emulator is ours: wait as long as its start takes (seconds of imports
            # on a slow host), but stop at once if it exits (peer_alive below).
            start_timeout_s=120.0,
        )
        with emulator_process(
            scenario_file, interface, channel, opts.bitrate, env, work, opts.emulator_args
        ) as child:
            bus = open_bus(interface, channel, opts.bitrate, **bus_kwargs)
            try:
                loop = run_controller(
                    bus,
                    scenario,
                    options,
                    dashboard=opts.dashboard,
                    peer_alive=lambda: child.poll() is None,
                )
            finally:
                bus.shutdown()
            summary = loop.result
            code = child.poll()
            if summary.get("cause") and code not in (None, 0):
                detail = _tail(work / "emulator.log")
                summary["cause"] = f"{summary['cause']} (emulator exited {code}: {detail})"
        emu = work / "emulator.json"
        if emu.exists():
            with contextlib.suppress(ValueError, OSError):
                summary["emulator"] = json.loads(emu.read_text())
                per_mesh = summary["emulator"].get("gap_crossings_per_mesh")
                if per_mesh is not None:  # from the emulator's truth plant
                    summary["gap_crossings"] = int(sum(per_mesh))
        summary["timing"] = opts.timing
        return HilResult(summary, loop)
    finally:
        for path in cleanup:
            shutil.rmtree(path, ignore_errors=True)
