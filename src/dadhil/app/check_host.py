"""``dadhil check --host``: this computer as a loop's host, as cyclictest would measure it.

What it measures (about ``--seconds`` plus two, on no bus but a private one):

* **wake-up latency** (first, alone): a thread with the real-time settings a run would get
  (:func:`dadhil.bus.realtime.apply_realtime`: SCHED_FIFO where permitted, the memory
  locked; the emulator's 1 ns timer slack) sleeps to absolute deadlines at ``--rate``
  for ``--seconds`` (:func:`dadhil.app.hostcal.wake_latency`): p50, p99, max, and
  the wake-ups later than :data:`LATE_SHARE` of the period;
* **the nodes' own cycles** and the host factor: hostcal's calibration
  (:func:`dadhil.app.hostcal.calibrate`), one 1 kHz period of each node's core, the
  emulator's ``Rig`` and the controller's ``Supervisor`` in lockstep over a unixcan
  bus, wall and thread CPU time per cycle (at normal priority: the lockstep never
  sleeps, and a FIFO thread must; ``tools/bench_cycle.py`` times
  ``Supervisor.on_frame`` alone);
* **the host's settings**: PREEMPT_RT or not, the CPU frequency governors, isolated
  CPUs, RT throttling, and the steal time over the measurement (``/proc/stat``).

Then which of :data:`HOST_RATES_HZ` both nodes hold with margin by hostcal's rule
(:func:`~dadhil.app.hostcal.rate_reasons`; the 1 kHz cycle stands for every rate,
which is conservative at 2 kHz, where the plant has half the sub-steps), and
:func:`advise`: what to change, one line each, from the figures alone (pure, so the
rules are tested by hand-fed figures). Exit 0 when the ``--rate`` asked is held, 1
when not. Limits: seconds of measurement on a host whose weather changes; the
shells around the cores cost 2-3x them, which the rule's margins are for
(docs/design.md §5.3).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import threading
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from dadhil.app import hostcal
from dadhil.app.hostcal import CycleCost
from dadhil.bus.realtime import Scheduling, apply_realtime, permission_fix
from dadhil.bus.shell import lower_timer_slack
from dadhil.config import Scenario
from dadhil.errors import ConfigError
from dadhil.options import DEFAULT_RT_PRIORITY, EXIT_FAULT, EXIT_OK

HOST_RATES_HZ = (2000.0, 1000.0, 500.0, 250.0)
"""The loop rates judged, fastest first (hostcal's, and 2 kHz)."""
LATE_SHARE = 0.1
"""A wake-up later than this share of the period is late (the emulator's rule at 1 kHz)."""
STEAL_LIMIT = 0.02
"""A virtual machine whose hypervisor takes more than this share of its CPU time."""
NODE_SECONDS = 1.0
"""RUNNING time of each node's cycle measurement (hostcal's)."""


@dataclass(frozen=True)
class WakeStats:
    """How late the real-time thread woke at its deadlines, microseconds."""

    rate_hz: float
    samples: int
    p50_us: float
    p99_us: float
    max_us: float
    late: int  # wake-ups later than late_threshold_us
    late_threshold_us: float

    @classmethod
    def of(cls, late_s: np.ndarray, rate_hz: float) -> WakeStats:
        if len(late_s) == 0:
            raise ValueError("no wake-ups measured")
        late_us = np.asarray(late_s) * 1e6
        threshold = LATE_SHARE * 1e6 / rate_hz
        return cls(
            rate_hz,
            len(late_us),
            float(np.percentile(late_us, 50)),
            float(np.percentile(late_us, 99)),
            float(np.max(late_us)),
            int(np.sum(late_us > threshold)),
            threshold,
        )


@dataclass(frozen=True)
class HostFacts:
    """The host's settings that decide its latency (read from /sys and /proc)."""

    kernel: str  # uname release
    preemption: str  # the preemption model uname's version names (PREEMPT_DYNAMIC, ...)
    preempt_rt: bool
    governors: dict[str, str]  # CPU -> cpufreq governor (empty: no cpufreq, e.g. a VM)
    isolated: str  # the kernel's isolated CPUs, "" for none
    rt_throttle: str  # "95 %", "off"
    steal_share: float | None  # of all CPU time during the measurement (None: unknown)
    cpus: int


@dataclass(frozen=True)
class RateHeld:
    rate_hz: float
    held: bool
    reasons: tuple[str, ...]  # why not, one per node (empty when held)


@dataclass(frozen=True)
class HostCheck:
    """Everything ``dadhil check --host`` measured and concluded; :meth:`to_dict` its JSON."""

    rate_hz: float
    seconds: float
    host_factor: float
    scheduling: Scheduling  # what the wake-up thread got
    warnings: tuple[str, ...]  # what it was refused, as a run would say it
    wake: WakeStats
    emulator: CycleCost
    controller: CycleCost
    facts: HostFacts
    rates: tuple[RateHeld, ...]
    advice: tuple[str, ...] = field(default=())

    @property
    def held(self) -> bool:
        """Is the rate asked held with margin?"""
        return any(r.held for r in self.rates if r.rate_hz == self.rate_hz)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["scheduling"] = self.scheduling.to_dict()
        out["held"] = self.held
        return out


def judge_rates(
    emulator: CycleCost,
    controller: CycleCost,
    wake_p99_us: float,
    rates: tuple[float, ...] = HOST_RATES_HZ,
) -> tuple[RateHeld, ...]:
    """Each rate, held or not by hostcal's rule, with the reasons."""
    out = []
    for rate in rates:
        why = hostcal.rate_reasons(emulator, controller, wake_p99_us, rate)
        out.append(RateHeld(rate, not why, why))
    return tuple(out)


def advise(
    rate_hz: float,
    scheduling: Scheduling,
    wake: WakeStats,
    rates: tuple[RateHeld, ...],
    facts: HostFacts,
    host_factor: float,
) -> tuple[str, ...]:
    """What to change on this host, one line each, most useful first (empty: nothing).

    Always: a refused SCHED_FIFO or memory lock, a governor other than
    ``performance``, steal above :data:`STEAL_LIMIT`. Where ``rate_hz`` is not
    held or a wake-up was late: isolated CPUs (none yet), a PREEMPT_RT kernel
    (a wake-up cause), a faster CPU or a lower rate (a cycle cause).
    """
    out: list[str] = []
    asked = next((r for r in rates if r.rate_hz == rate_hz), None)
    limited = asked is None or not asked.held or wake.late > 0
    if not scheduling.realtime:
        out.append(f"SCHED_FIFO was refused: {permission_fix(DEFAULT_RT_PRIORITY)}")
    elif not scheduling.memory_locked:
        out.append(
            "the memory lock was refused: `ulimit -l unlimited` (memlock in "
            "/etc/security/limits.conf), systemd's LimitMEMLOCK=infinity, or cap_ipc_lock"
        )
    slow = sorted({g for g in facts.governors.values() if g != "performance"})
    if slow:
        cpus = ",".join(c for c, g in facts.governors.items() if g != "performance")
        out.append(
            f"CPU frequency governor {'/'.join(slow)} on CPU {cpus}: set performance "
            "(`cpupower frequency-set -g performance`, or write it to "
            "/sys/devices/system/cpu/cpu*/cpufreq/scaling_governor)"
        )
    if facts.steal_share is not None and facts.steal_share > STEAL_LIMIT:
        out.append(
            f"the hypervisor took {100 * facts.steal_share:.1f} % of this machine's CPU time "
            "(steal): give the VM dedicated cores (pinned vCPUs, no overcommit) or use bare metal"
        )
    if not limited:
        return tuple(out)
    if not facts.isolated:
        cpu = max(facts.cpus - 1, 0)
        out.append(
            f"no isolated CPU: boot with `isolcpus={cpu} nohz_full={cpu} rcu_nocbs={cpu}` and "
            f"run the controller with --cpu {cpu}, so that nothing else runs there"
        )
    wake_bound = wake.late > 0 or any("wake-up" in why for r in rates for why in r.reasons)
    if wake_bound and not facts.preempt_rt:
        out.append(
            f"a PREEMPT_RT kernel bounds the wake-up latency (max {wake.max_us:.0f} us here, "
            f"{wake.late} late of {wake.samples}): e.g. Debian's linux-image-rt-amd64"
        )
    if asked is not None and any("cycle p50" in why for why in asked.reasons):
        lower = next((r.rate_hz for r in rates if r.held and r.rate_hz < rate_hz), None)
        choice = f"--rate {lower:g} (held here)" if lower else "a lower rate"
        out.append(
            f"the nodes' own cycles are the limit at {rate_hz:g} Hz (host factor "
            f"{host_factor:.1f}x, 1.0 on a fast host): a faster CPU, or {choice}"
        )
    return tuple(out)


# ---------------------------------------------------------------- the host's files


def cpu_stat(text: str) -> tuple[int, int]:
    """(steal, total) jiffies of the ``cpu`` line of ``/proc/stat``."""
    for line in text.splitlines():
        if line.startswith("cpu "):
            values = [int(v) for v in line.split()[1:]]
            # user nice system idle iowait irq softirq steal [guest guest_nice]: the
            # guest times are already counted in user and nice.
            counted = values[:8]
            return (counted[7] if len(counted) > 7 else 0), sum(counted)
    raise ValueError("/proc/stat: no cpu line")


def steal_share(before: tuple[int, int], after: tuple[int, int]) -> float | None:
    total = after[1] - before[1]
    return (after[0] - before[0]) / total if total > 0 else None


def _read(path: str) -> str | None:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return None


def _rt_throttle() -> str:
    runtime, period = (
        _read("/proc/sys/kernel/sched_rt_runtime_us"),
        _read("/proc/sys/kernel/sched_rt_period_us"),
    )
    if runtime is None or period is None:
        return "unknown"
    if int(runtime) < 0 or int(runtime) >= int(period):
        return "off"
    return f"{100 * int(runtime) / int(period):g} %"


def read_facts(steal: float | None) -> HostFacts:
    uname = os.uname()
    governors = {}
    for path in sorted(glob.glob("/sys/devices/system/cpu/cpu[0-9]*/cpufreq/scaling_governor")):
        text = _read(path)
        if text:
            governors[Path(path).parts[-3].removeprefix("cpu")] = text
    isolated = _read("/sys/devices/system/cpu/isolated") or ""
    preempt_rt = _read("/sys/kernel/realtime") == "1" or "PREEMPT_RT" in uname.version
    models = [w for w in uname.version.split() if w.startswith("PREEMPT")]
    return HostFacts(
        kernel=uname.release,
        preemption=" ".join(models) or "none",
        preempt_rt=preempt_rt,
        governors=governors,
        isolated=isolated,
        rt_throttle=_rt_throttle(),
        steal_share=steal,
        cpus=os.cpu_count() or 1,
    )


# ---------------------------------------------------------------- the measurement


def wake_test(rate_hz: float, seconds: float) -> tuple[np.ndarray, Scheduling, tuple[str, ...]]:
    """How late a thread with a run's real-time settings woke, ``seconds`` at ``rate_hz``.

    The thread asks what a node asks by default and gives it back at its end.
    """
    result: list[Any] = []

    def run() -> None:
        granted = apply_realtime(None, None)
        lower_timer_slack()
        try:
            late = hostcal.wake_latency(1.0 / rate_hz, max(1, round(seconds * rate_hz)))
        finally:
            granted.restore()
        result.append((late, granted.scheduling, granted.warnings))

    thread = threading.Thread(target=run, name="dadhil-wake-test")
    thread.start()
    thread.join()
    if not result:
        raise RuntimeError("the wake-up test thread failed")
    late, scheduling, warnings = result[0]
    return late, scheduling, warnings


def check_host(rate_hz: float, seconds: float, scenario: Scenario) -> HostCheck:
    """Measure this host (``seconds`` of wake-ups, then hostcal's calibration) and judge it."""
    stat0 = _read("/proc/stat")
    late, scheduling, warnings = wake_test(rate_hz, seconds)
    stat1 = _read("/proc/stat")
    steal = None
    if stat0 and stat1:
        steal = steal_share(cpu_stat(stat0), cpu_stat(stat1))
    # hostcal's calibration: the host factor, each node's cycle (measured again, the
    # better of two, when a stall during the first keeps it from 1 kHz).
    cal = hostcal.calibrate(NODE_SECONDS, scenario)
    emulator, controller = cal.emulator, cal.controller
    wake = WakeStats.of(late, rate_hz)
    facts = read_facts(steal)
    rates = judge_rates(
        emulator, controller, wake.p99_us, tuple(sorted({*HOST_RATES_HZ, rate_hz}, reverse=True))
    )
    factor = cal.host_factor
    advice = advise(rate_hz, scheduling, wake, rates, facts, factor)
    return HostCheck(
        rate_hz, seconds, factor, scheduling, warnings, wake, emulator, controller, facts,
        rates, advice,
    )  # fmt: skip


# ---------------------------------------------------------------- the report


def render(check: HostCheck, console: Console | None = None) -> None:
    """One table of the figures and the rates held, then what to change."""
    console = console or Console()
    f, w = check.facts, check.wake
    table = Table(title=f"dadhil check --host: {w.samples} wake-ups at {check.rate_hz:g} Hz")
    table.add_column("figure")
    table.add_column("value", justify="right")
    table.add_column("note", style="dim")
    table.add_row("host factor", f"{check.host_factor:.1f}x", "1.0 on a fast host")
    rt = "PREEMPT_RT" if f.preempt_rt else "not PREEMPT_RT"
    table.add_row("kernel", rt, escape(f"{f.kernel}, {f.preemption}"))
    table.add_row("scheduling", escape(check.scheduling.describe()), "as a run gets by default")
    table.add_row("RT throttling", f.rt_throttle, "sched_rt_runtime_us / sched_rt_period_us")
    governors = ", ".join(sorted(set(f.governors.values()))) or "none (no cpufreq)"
    table.add_row("CPU governor", escape(governors), "")
    table.add_row("isolated CPUs", f.isolated or "none", "")
    steal = "unknown" if f.steal_share is None else f"{100 * f.steal_share:.1f} %"
    table.add_row("steal time", steal, "of CPU time, during the wake-ups")
    table.add_row(
        "wake-up p50 / p99 / max [us]", f"{w.p50_us:.0f} / {w.p99_us:.0f} / {w.max_us:.0f}", ""
    )
    table.add_row("late wake-ups", f"{w.late} of {w.samples}", f"> {w.late_threshold_us:.0f} us")
    for name, cost in (("controller", check.controller), ("emulator", check.emulator)):
        table.add_row(
            escape(f"{name} cycle p50 / p99 [us]"),
            f"{cost.p50_us:.0f} / {cost.p99_us:.0f}",
            f"CPU p50 {cost.cpu_p50_us:.0f} us, core only, 1 kHz",
        )
    table.add_section()
    for r in check.rates:
        verdict = "held" if r.held else "not held"
        table.add_row(f"{r.rate_hz:g} Hz", verdict, escape("; ".join(r.reasons)))
    console.print(table)
    for warning in check.warnings:
        console.print(f"dadhil: warning: {escape(warning)}", soft_wrap=True)
    if check.advice:
        console.print("to change:")
        for line in check.advice:
            console.print(f"  - {escape(line)}", soft_wrap=True)
    else:
        console.print("nothing to change")
    held = "held" if check.held else "NOT held"
    console.print(f"{check.rate_hz:g} Hz: {held} with margin on this host")


def run_host_check(args: argparse.Namespace, scenario: Scenario) -> int:
    """``dadhil check --host``: measure, print, ``--json``; exit 0 when ``--rate`` is held."""
    check = check_host(scenario.loop.rate_hz, args.seconds, scenario)
    probe = Console()
    render(check, probe if probe.is_terminal else Console(width=150))
    if args.json is not None:
        try:
            args.json.write_text(json.dumps(check.to_dict(), indent=2) + "\n")
        except OSError as exc:
            raise ConfigError(f"cannot write {args.json}: {exc.strerror}") from None
    return EXIT_OK if check.held else EXIT_FAULT
