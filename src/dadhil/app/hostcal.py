"""Host calibration: how fast this computer runs the two nodes, and the loop rate it holds.

A bench rig's controller often runs on a small computer, and CI runs on whatever
machine submits: a host where plain Python runs 6x slower than a desktop cannot
hold a 1 kHz emulator (it skipped 40-65 % of its periods there). This module
measures, in about a second and in this process:

* the **host factor**: the wall time of :data:`LOOP_N` additions in a Python
  loop, over the same loop's :data:`REFERENCE_LOOP_S` on a fast host of this
  workplace (``for i in range(10**7): s += i``: 0.6 s on a good day);
* the **wake-up latency** of a sleep to an absolute deadline (how late the
  timer wakes a node: what every period of both nodes starts with);
* each **node's cycle** at 1 kHz: the emulator's core (:class:`~firmware_sim.rig.Rig`)
  and the controller's (:class:`~dadhil.node.supervisor.Supervisor`) in lockstep
  over a real unixcan bus, one period each: receive, decide, encode, send. Wall
  time per cycle, because a CPU quota (``tools/slow-host.sh``) shows only there;
  thread CPU time beside it;

and :func:`choose_rate` picks the highest of :data:`RATES_HZ` that both nodes
hold with margin (:data:`CYCLE_SHARE`, :data:`PEAK_SHARE`). The real shells
around these cores cost more than the cores (waits, records, the bus reader
thread: 735 us against 270 us per emulator period on a slow host), which is
what the margins are for. Limits: one second of measurement on a shared VM; a
stall during it raises the p99 figures (the p50 ones decide first). The
integration tests run their realtime nodes at the rate chosen here
(``tests/conftest.py``); ``python -m dadhil.app.hostcal`` prints it.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass
from typing import Any

import can
import numpy as np

from dadhil.config import Scenario, load_scenario
from dadhil.node.events import Phase, SupervisorOptions
from dadhil.node.supervisor import Supervisor
from dadhil.protocol.codec import Codec
from firmware_sim.rig import Rig

RATES_HZ = (1000.0, 500.0, 250.0)
"""The loop rates a host is tried at, fastest first."""
LOOP_N = 10**6
REFERENCE_LOOP_S = 0.06
"""Wall time of :data:`LOOP_N` additions on a fast host here (10**7 in 0.6 s)."""
CYCLE_SHARE = 0.2
"""A node holds a rate when its median cycle is at most this share of the period:
the real shell costs 2-3x its core's cycle, and the two nodes share the host with
whatever else runs (a test runner, a recorder)."""
PEAK_SHARE = 0.75
"""... and its p99 cycle plus the p99 wake-up latency at most this share."""
WAKE_PERIOD_S = 0.001
WAKE_SAMPLES = 300
START_LIMIT_S = 2.0
"""Plant time the drives may take to boot and the preload to ramp in (INIT, READY)
before RUNNING: only the cycles of RUNNING are measured, they are what a run is."""


@dataclass(frozen=True)
class CycleCost:
    """Per-cycle cost of one node, microseconds: wall time (p50, p99) and thread CPU (p50)."""

    p50_us: float
    p99_us: float
    cpu_p50_us: float
    cycles: int

    @classmethod
    def of(cls, wall_s: np.ndarray, cpu_s: np.ndarray) -> CycleCost:
        if len(wall_s) == 0:
            raise ValueError("no cycles measured")
        return cls(
            float(np.percentile(wall_s, 50) * 1e6),
            float(np.percentile(wall_s, 99) * 1e6),
            float(np.percentile(cpu_s, 50) * 1e6),
            len(wall_s),
        )


@dataclass(frozen=True)
class RateChoice:
    rate_hz: float
    held: bool  # False: not even the lowest rate is held with margin (it is chosen anyway)
    reasons: tuple[str, ...]  # why each faster rate was not chosen, one line each

    @property
    def reason(self) -> str:
        return "; ".join(self.reasons) if self.reasons else "held at the fastest rate"


@dataclass(frozen=True)
class HostCalibration:
    host_factor: float  # this host's loop time over the reference's (1.0: a fast host)
    loop_s: float  # wall time of LOOP_N additions, best of three
    loop_cpu_s: float
    wake_p50_us: float
    wake_p99_us: float
    emulator: CycleCost
    controller: CycleCost
    choice: RateChoice
    measured_s: float  # how long the calibration took

    @property
    def rate_hz(self) -> float:
        return self.choice.rate_hz

    def header(self) -> str:
        """One line for a test run's header or a log."""
        return (
            f"host factor {self.host_factor:.1f}x (10^6-loop {self.loop_s * 1e3:.0f} ms, "
            f"{REFERENCE_LOOP_S * 1e3:.0f} ms on a fast host); wake-up p99 "
            f"{self.wake_p99_us:.0f} us; cycle p50/p99 emulator "
            f"{self.emulator.p50_us:.0f}/{self.emulator.p99_us:.0f} us, controller "
            f"{self.controller.p50_us:.0f}/{self.controller.p99_us:.0f} us; "
            f"rate {self.rate_hz:g} Hz" + ("" if self.choice.held else " (not held with margin)")
        )

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["rate_hz"] = self.rate_hz
        out["choice"]["reason"] = self.choice.reason
        return out


def choose_rate(
    emulator: CycleCost,
    controller: CycleCost,
    wake_p99_us: float,
    rates: tuple[float, ...] = RATES_HZ,
) -> RateChoice:
    """The fastest of ``rates`` at which both nodes' cycles fit their period with margin.

    A node holds period T when ``p50 <= CYCLE_SHARE T`` and ``p99 + wake_p99 <=
    PEAK_SHARE T``. When none is held, the slowest rate is returned with
    ``held=False``: a test still runs (and says so), it never skips for a slow host.
    """
    if not rates:
        raise ValueError("no rates to choose from")
    reasons: list[str] = []
    for rate in rates:
        why = rate_reasons(emulator, controller, wake_p99_us, rate)
        if not why:
            return RateChoice(rate, True, tuple(reasons))
        reasons.append(f"{rate:g} Hz: " + ", ".join(why))
    return RateChoice(rates[-1], False, tuple(reasons))


def rate_reasons(
    emulator: CycleCost, controller: CycleCost, wake_p99_us: float, rate_hz: float
) -> tuple[str, ...]:
    """Why the nodes do not hold ``rate_hz`` with margin, one reason per node (empty: held).

    The rule of :func:`choose_rate`: ``p50 <= CYCLE_SHARE T`` and ``p99 + wake_p99 <=
    PEAK_SHARE T`` for both nodes.
    """
    period_us = 1e6 / rate_hz
    why = []
    for name, cost in (("emulator", emulator), ("controller", controller)):
        if cost.p50_us > CYCLE_SHARE * period_us:
            why.append(
                f"{name} cycle p50 {cost.p50_us:.0f} us > {CYCLE_SHARE:.0%} of {period_us:.0f} us"
            )
        elif cost.p99_us + wake_p99_us > PEAK_SHARE * period_us:
            why.append(
                f"{name} cycle p99 {cost.p99_us:.0f} us + wake-up p99 {wake_p99_us:.0f} us "
                f"> {PEAK_SHARE:.0%} of {period_us:.0f} us"
            )
    return tuple(why)


_LOOP = compile(f"s = 0\nfor i in range({LOOP_N}):\n    s += i\n", "<host loop>", "exec")


def loop_time(repeat: int = 3) -> tuple[float, float]:
    """(wall, CPU) seconds of :data:`LOOP_N` additions, the best of ``repeat``.

    The loop runs at module level, with global names, exactly as the reference
    ``python -c`` command does (in a function, with fast locals, it runs 2-3x
    faster, and the factor would not compare with the reference's).
    """
    best = (float("inf"), float("inf"))
    for _ in range(repeat):
        wall0, cpu0 = time.perf_counter(), time.process_time()
        exec(_LOOP, {})  # the reference statement itself, not generated code
        best = min(best, (time.perf_counter() - wall0, time.process_time() - cpu0))
    return best


def wake_latency(period_s: float = WAKE_PERIOD_S, samples: int = WAKE_SAMPLES) -> np.ndarray:
    """How late (seconds) a sleep to each of ``samples`` absolute deadlines woke."""
    late = np.empty(samples)
    clock = time.perf_counter
    deadline = clock() + period_s
    for i in range(samples):
        wait = deadline - clock()
        if wait > 0:
            time.sleep(wait)
        late[i] = clock() - deadline
        deadline = max(deadline + period_s, clock() + period_s / 2)
    return late


def node_cycles(
    scenario: Scenario, codec: Codec, seconds: float = 1.0
) -> tuple[CycleCost, CycleCost]:
    """(emulator, controller) cost per 1 kHz cycle over ``seconds`` of RUNNING.

    Both cores in lockstep in this thread over a private unixcan bus: each side's
    turn is one period of its node (the frames are already queued, so nothing
    in it waits). The supervisor's clock is the plant's (a synthetic time), so
    the run is the same on any host.
    """
    scenario = scenario.with_loop(rate_hz=1000.0)
    period = scenario.period_s
    base = tempfile.mkdtemp(prefix="dhc")
    try:
        emu_bus = can.Bus(interface="unixcan", channel="cal", base_dir=base)
        ctl_bus = can.Bus(interface="unixcan", channel="cal", base_dir=base, busy_poll_us=0)
        try:
            return _lockstep(scenario, codec, emu_bus, ctl_bus, period, seconds)
        finally:
            emu_bus.shutdown()
            ctl_bus.shutdown()
    finally:
        shutil.rmtree(base, ignore_errors=True)


def _lockstep(
    scenario: Scenario,
    codec: Codec,
    emu_bus: can.BusABC,
    ctl_bus: can.BusABC,
    period: float,
    seconds: float,
) -> tuple[CycleCost, CycleCost]:
    rig = Rig(scenario, codec, lockstep=True)
    sup = Supervisor(
        scenario,
        SupervisorOptions(duration_s=seconds + 1.0, bus_time_is_plant_time=False),
        codec=codec,
    )
    wall, cpu = time.perf_counter, time.thread_time

    def send(bus: can.BusABC, frame_id: int, data: bytes | bytearray) -> None:
        bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))

    def controller_turn(t: float) -> None:
        msg = ctl_bus.recv(1.0)
        while msg is not None:
            out = sup.on_frame(t, msg.arbitration_id, msg.data)
            if out.commands is not None:
                for frame in out.commands:
                    send(ctl_bus, frame.arbitration_id, frame.data)
            for frame in out.frames:
                send(ctl_bus, frame.arbitration_id, frame.data)
            msg = ctl_bus.recv(0)

    def emulator_turn() -> None:
        msg = emu_bus.recv(1.0)
        while msg is not None:
            rig.receive(msg.arbitration_id, msg.data)
            msg = emu_bus.recv(0)
        if rig.pair_complete:
            for f in rig.step_period():
                send(emu_bus, f.arbitration_id, f.data)

    # As the lockstep emulator starts: the controller's first frame (its INIT
    # heartbeat), then the frames of period 0.
    for frame in sup.start(0.0).frames:
        send(ctl_bus, frame.arbitration_id, frame.data)
    first = emu_bus.recv(1.0)
    if first is None:
        raise RuntimeError("the calibration's bus lost the controller's first frame")
    rig.receive(first.arbitration_id, first.data)
    for f in rig.boundary():
        send(emu_bus, f.arbitration_id, f.data)
    n = max(1, round(seconds / period))
    emu = np.zeros((n, 2))
    ctl = np.zeros((n, 2))
    i = k = 0
    limit = round((START_LIMIT_S + seconds) / period)
    while i < n and k < limit:
        k += 1
        running = sup.phase is Phase.RUNNING
        w0, c0 = wall(), cpu()
        controller_turn(k * period)
        w1, c1 = wall(), cpu()
        emulator_turn()
        if running:
            ctl[i] = (w1 - w0, c1 - c0)
            emu[i] = (wall() - w1, cpu() - c1)
            i += 1
    if i == 0:
        raise RuntimeError(f"the calibration's controller never ran (phase {sup.phase.name})")
    return CycleCost.of(emu[:i, 0], emu[:i, 1]), CycleCost.of(ctl[:i, 0], ctl[:i, 1])


def _best(a: CycleCost, b: CycleCost) -> CycleCost:
    return CycleCost(
        min(a.p50_us, b.p50_us), min(a.p99_us, b.p99_us), min(a.cpu_p50_us, b.cpu_p50_us), a.cycles
    )


def calibrate(
    seconds: float = 1.0, scenario: Scenario | None = None, attempts: int = 2
) -> HostCalibration:
    """Measure this host (about ``seconds`` plus half a second) and choose its rate.

    When a measurement does not hold the fastest rate it is taken again, up to
    ``attempts`` in all, and each figure is the best of them: a stall during one
    second is the host's weather, a slow CPU its climate, and only the climate
    should lower the rate of a whole test run.
    """
    t0 = time.perf_counter()
    codec = Codec.load()
    sc = scenario or load_scenario("paper")
    loop_s, loop_cpu_s = loop_time()
    late = wake_latency()
    emulator, controller = node_cycles(sc, codec, seconds)
    wake = (float(np.percentile(late, 50) * 1e6), float(np.percentile(late, 99) * 1e6))
    choice = choose_rate(emulator, controller, wake[1])
    for _ in range(attempts - 1):
        if choice.rate_hz == RATES_HZ[0]:
            break
        again = wake_latency()
        wake = (
            min(wake[0], float(np.percentile(again, 50) * 1e6)),
            min(wake[1], float(np.percentile(again, 99) * 1e6)),
        )
        emulator2, controller2 = node_cycles(sc, codec, seconds)
        emulator, controller = _best(emulator, emulator2), _best(controller, controller2)
        choice = choose_rate(emulator, controller, wake[1])
    return HostCalibration(
        host_factor=loop_s / REFERENCE_LOOP_S,
        loop_s=loop_s,
        loop_cpu_s=loop_cpu_s,
        wake_p50_us=wake[0],
        wake_p99_us=wake[1],
        emulator=emulator,
        controller=controller,
        choice=choice,
        measured_s=time.perf_counter() - t0,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m dadhil.app.hostcal",
        description="measure this host and print the loop rate both nodes hold here",
    )
    parser.add_argument("--seconds", type=float, default=1.0, help="RUNNING cycles measured")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args(argv)
    cal = calibrate(args.seconds)
    if args.json:
        print(json.dumps(cal.to_dict(), indent=2))
    else:
        print(cal.header())
        for line in cal.choice.reasons:
            print(f"  not {line}")
        print(f"  measured in {cal.measured_s:.1f} s (pid {os.getpid()})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
