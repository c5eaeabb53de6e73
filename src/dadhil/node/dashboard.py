"""A live terminal view of a running controller, drawn at 4 Hz from its own thread.

It only reads what the loop already keeps (the cycle records, the supervisor's
phase and drive states) and never runs inside a cycle; it draws on stderr.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

from dadhil.bus.timing import percentile

if TYPE_CHECKING:
    from rich.table import Table

    from dadhil.node.loop import ControlLoop


def _us(value: float | None) -> str:
    return "-" if value is None else f"{value:6.0f}"


def render(loop: ControlLoop) -> Table:
    """One frame of the view."""
    from rich.table import Table

    sup = loop.supervisor
    lg = loop.log
    n = lg.n
    p50 = p99 = None
    rate = tau1 = tau2 = dist = 0.0
    if n > 10:
        lat = (lg.sent[max(0, n - 2000) : n] - lg.rx[max(0, n - 2000) : n]) * 1e6
        p50, p99 = percentile(lat, 50), percentile(lat, 99)
        span = lg.rx[n - 1] - lg.rx[max(0, n - 1000)]
        rate = (min(n, 1000) - 1) / span if span > 0 else 0.0
        tau1, tau2 = float(lg.tau1[n - 1]), float(lg.tau2[n - 1])
        dist = float(lg.disturbance[n - 1])
    drives = "  ".join(f"DRV{i + 1} {s.name}" for i, s in enumerate(sup.drive_state))
    table = Table(title=f"dadhil run: {loop.scenario.name}", show_header=False)
    table.add_row("phase", sup.phase.value)
    table.add_row("drives", drives)
    table.add_row("cycles / rate", f"{n}  {rate:7.1f} Hz")
    table.add_row("latency p50 / p99", f"{_us(p50)} / {_us(p99)} us")
    table.add_row("rejected frames", str(sup.rx.stats.rejected))
    table.add_row("tracking error (est.)", f"{sup.controller.error * 1e3:8.3f} mrad")
    table.add_row("disturbance estimate", f"{dist:8.3f} rad/s^2")
    table.add_row("torques", f"{tau1:7.4f}  {tau2:7.4f} N m")
    return table


def start_dashboard(loop: ControlLoop, stop: threading.Event) -> threading.Thread:
    """Draw ``loop`` until ``stop`` is set; returns the (daemon) drawing thread."""
    from rich.console import Console
    from rich.live import Live

    console = Console(stderr=True)

    def body() -> None:
        with Live(render(loop), console=console, refresh_per_second=4, transient=True) as live:
            while not stop.wait(0.25):
                live.update(render(loop))

    thread = threading.Thread(target=body, name="dashboard", daemon=True)
    thread.start()
    return thread
