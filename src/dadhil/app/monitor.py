"""``dadhil monitor``: a live view of a controller and its rig, from another process.

    dadhil monitor -i unixcan -c bench0
    dadhil monitor -i socketcan -c can0 --telemetry /run/user/1000/dadhil.sock

A bus peer like any other: it decodes every frame with the DBC and its E2E
checks (:class:`BusView`: phase from CTRL_HEARTBEAT, drive states, encoder
reading, commands, the controller's latency and missed cycles as seen on the
bus, rejected frames by reason) and, with ``--telemetry PATH``, reads the
controller's own figures (:mod:`dadhil.node.telemetry`: reference, estimated
error, disturbance estimate). ``dadhil hil`` and ``dadhil run`` start one on a
terminal unless ``--quiet``; it works the same against a rig. It draws on
stderr at 4 Hz and never sends a frame. It ends on SIGINT or SIGTERM.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import socket
import time
from collections import deque
from typing import Any

import can

from dadhil.bus.shell import install_stop_handlers, open_bus
from dadhil.bus.timing import percentile
from dadhil.protocol.codec import Codec
from dadhil.protocol.encoder import counts_to_rad
from dadhil.protocol.errors import FrameError
from dadhil.protocol.values import ControllerState, DriveState, fault_names

REFRESH_S = 0.25


class BusView:
    """What the bus shows, frame by frame (bus timestamps; no clock of its own)."""

    def __init__(self, codec: Codec, counts_per_rev: int) -> None:
        self.rx = codec.receiver(None)
        self._counter = {name: codec.counter_reader(name) for name in ("ENC_POS", "DRV2_CMD")}
        self._last_counter: dict[str, int] = {}
        self.counts_per_rev = counts_per_rev
        self.ids = {name: codec.frame_id(name) for name in codec.messages}
        self.phase: str = "-"
        self.drives = {1: "-", 2: "-"}
        self.torque_meas = {1: math.nan, 2: math.nan}
        self.position_rad = math.nan
        self.commands = {1: math.nan, 2: math.nan}
        self.frames = 0
        self._times: deque[float] = deque(maxlen=5000)  # bus timestamps, for the frame rate
        self.latency_us: deque[float] = deque(maxlen=2000)
        self.cycles = 0
        self.missed = 0
        self._enc_ts: float | None = None  # the ENC_POS the controller has not answered yet
        self._answered_ts: float | None = None  # when the last cycle's commands were out
        self.estops = 0

    def update(self, frame_id: int, data: bytes | bytearray, ts: float) -> None:
        self.frames += 1
        self._times.append(ts)
        try:
            name, values = self.rx.unpack(frame_id, data)
        except FrameError:
            self._enc_ts = None  # a cycle we did not see whole is not judged
            return  # counted by the receiver, by reason
        reader = self._counter.get(name)
        if reader is not None:
            counter = reader(data)
            last = self._last_counter.get(name)
            self._last_counter[name] = counter
            if last is not None and (counter - last) & 15 != 1:
                self._enc_ts = None  # frames lost to us (we read slowly): not a missed cycle
                if name == "DRV2_CMD":
                    return
        if name == "ENC_POS":
            if self.phase != "RUNNING":  # the control cycles proper: latency, missed
                self._enc_ts = None
            elif self._answered_ts is None and self._enc_ts is not None:
                self.missed += 1  # a new frame before the previous one was answered
            if self.phase == "RUNNING":
                self._enc_ts, self._answered_ts = ts, None
            self.position_rad = counts_to_rad(int(values[0]), self.counts_per_rev)
        elif name in ("DRV1_CMD", "DRV2_CMD"):
            drive = 1 if name == "DRV1_CMD" else 2
            self.commands[drive] = float(values[0])
            if drive == 2 and self._enc_ts is not None and self._answered_ts is None:
                self._answered_ts = ts
                self.latency_us.append((ts - self._enc_ts) * 1e6)
                self.cycles += 1
        elif name in ("DRV1_STATUS", "DRV2_STATUS"):
            drive = 1 if name == "DRV1_STATUS" else 2
            state, fault = int(values[0]), int(values[1])
            label = DriveState(state).name
            if fault:
                label += f" ({fault_names(fault)})"
            self.drives[drive] = label
            self.torque_meas[drive] = float(values[2])
        elif name == "CTRL_HEARTBEAT":
            self.phase = ControllerState(int(values[0])).name
        elif name == "ESTOP":
            self.estops += 1

    def frame_rate(self) -> float:
        times = self._times
        if len(times) < 2 or times[-1] <= times[0]:
            return 0.0
        return (len(times) - 1) / (times[-1] - times[0])


def render(view: BusView, telemetry: dict[str, Any], title: str) -> Any:
    from rich.table import Table

    def num(value: Any, pattern: str) -> str:
        if value is None or (isinstance(value, float) and not math.isfinite(value)):
            return "-"
        return pattern.format(value)

    lat = list(view.latency_us)
    table = Table(title=title, show_header=False)
    table.add_row("phase (heartbeat)", view.phase)
    table.add_row("drives", f"DRV1 {view.drives[1]}   DRV2 {view.drives[2]}")
    table.add_row("encoder [rad]", num(view.position_rad, "{:+.4f}"))
    table.add_row(
        "commands / measured [N m]",
        f"{num(view.commands[1], '{:.4f}')} / {num(view.torque_meas[1], '{:.4f}')}   "
        f"{num(view.commands[2], '{:.4f}')} / {num(view.torque_meas[2], '{:.4f}')}",
    )
    table.add_row(
        "bus latency p50 / p99 [us]",
        f"{num(percentile(lat, 50), '{:.0f}')} / {num(percentile(lat, 99), '{:.0f}')}"
        "   (target p50 <= 150, p99 <= 600)",
    )
    missed = view.missed / view.cycles if view.cycles else 0.0
    table.add_row("missed cycles", f"{view.missed} ({100 * missed:.2f} %, target <= 0.1 %)")
    table.add_row("bus [frames/s]", f"{view.frame_rate():.0f}")
    reasons = {k: v for k, v in view.rx.stats.by_reason().items() if v}
    table.add_row("rejected frames", ", ".join(f"{k} {v}" for k, v in reasons.items()) or "0")
    if telemetry:
        table.add_row("controller phase", str(telemetry.get("phase", "-")))
        table.add_row("reference r [rad]", num(telemetry.get("r"), "{:+.4f}"))
        table.add_row(
            "tracking error (est.) [mrad]", num(_milli(telemetry.get("error_estimate")), "{:+.3f}")
        )
        table.add_row(
            "disturbance estimate [rad/s^2]", num(telemetry.get("disturbance"), "{:+.3f}")
        )
        if telemetry.get("cause"):
            table.add_row("SAFE", str(telemetry["cause"]))
    return table


def _milli(value: Any) -> float | None:
    return None if value is None else 1e3 * float(value)


def _open_telemetry(path: str) -> socket.socket:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    os.chmod(path, 0o600)
    sock.setblocking(False)
    return sock


def run_monitor(
    interface: str | None,
    channel: str | None,
    *,
    bitrate: int | None = None,
    bus_kwargs: dict[str, Any] | None = None,
    telemetry_path: str | None = None,
    counts_per_rev: int = 16384,
    duration_s: float | None = None,
    force_terminal: bool | None = None,
) -> int:
    """Draw until SIGINT/SIGTERM (or ``duration_s``); returns the exit status (0)."""
    from rich.console import Console
    from rich.live import Live

    codec = Codec.load()
    view = BusView(codec, counts_per_rev)
    bus = open_bus(interface, channel, bitrate, **(bus_kwargs or {}))
    sock = _open_telemetry(telemetry_path) if telemetry_path else None
    telemetry: dict[str, Any] = {}
    stop: list[str] = []
    restore = install_stop_handlers(stop.append)
    console = Console(stderr=True, force_terminal=force_terminal)
    title = f"dadhil monitor: -i {interface} -c {channel}"
    end = math.inf if duration_s is None else time.monotonic() + duration_s
    try:
        with Live(render(view, telemetry, title), console=console, auto_refresh=False) as live:
            next_draw = time.monotonic() + REFRESH_S
            while not stop and time.monotonic() < end:
                msg = bus.recv(0.02)
                while msg is not None:
                    view.update(msg.arbitration_id, msg.data, msg.timestamp)
                    msg = bus.recv(0) if time.monotonic() < next_draw else None
                if sock is not None:
                    with contextlib.suppress(BlockingIOError, ValueError, OSError):
                        while True:
                            telemetry.update(json.loads(sock.recv(65536)))
                if time.monotonic() >= next_draw:
                    live.update(render(view, telemetry, title), refresh=True)
                    next_draw = time.monotonic() + REFRESH_S
    except can.CanError as exc:
        console.print(f"dadhil monitor: bus failure: {exc}")
        return 1
    finally:
        restore()
        bus.shutdown()
        if sock is not None:
            sock.close()
            with contextlib.suppress(OSError):
                os.unlink(telemetry_path or "")
    return 0
