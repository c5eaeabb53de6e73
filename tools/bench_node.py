"""Benchmark: CPU per RUNNING cycle of the controller node and per period of the emulator.

Real ``dadhil hil`` runs (``paper``, 1 kHz, unixcan, realtime timing) in this process
through :func:`dadhil.app.hil.run_hil`: the controller's loop runs in this thread, the
emulator in its child process. Each case runs twice, ``--short-s`` and ``--short-s +
--long-s`` of RUNNING, and the figures are the differences over the difference in
cycles, so start-up (imports, the design, numba's cache, arming) cancels out:

* ``node_cpu_per_cycle_us``: this thread's CPU time (``time.thread_time``) per RUNNING
  cycle; the busy-poll is off in both trees (``busy_poll_us=0``, and ``spin_us=0``
  where the tree has it), so this is the cycle's own work: receive, decide, send, record.
* ``wake_floor_us``: one blocking ``select`` woken by a peer's datagram, the least a
  cycle that sleeps until its frame costs on this host (each node has one per cycle).
* ``emulator_cpu_per_period_us``: the emulator's own CPU figure (its summary's
  ``cpu_s``) per plant period, its spin before each deadline off too (``--spin-us 0``).

Runs on older trees too (``tools/bench_against.py --rev 2e1dc39 --bench bench_node.py
--this-scripts``). Prints the host factor beside every figure.

    python tools/bench_node.py --long-s 10 --json out/bench_node.json
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from typing import Any

from benchlib import host_factor, write_json

from dadhil.app.hil import HilOptions, run_hil
from dadhil.config import load_scenario


def wake_floor_us(n: int = 2000) -> float:
    """Thread CPU of one blocking wait that a peer process's datagram ends (1 kHz).

    The least a node's cycle costs on this host when it sleeps until its frame: on a
    VM the wake-up itself (the timer, the scheduler, an inter-processor interrupt)
    is tens of microseconds of CPU that no code of ours can save.
    """
    import os
    import select
    import socket

    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    pid = os.fork()
    if pid == 0:  # the peer: one datagram a millisecond
        for _ in range(n + 10):
            time.sleep(0.001)
            b.send(b"12345678")
        os._exit(0)
    try:
        for _ in range(10):  # settle
            select.select([a], [], [], 1.0)
            a.recv(64)
        cpu0 = time.thread_time()
        for _ in range(n):
            select.select([a], [], [], 1.0)
            a.recv(64)
        return (time.thread_time() - cpu0) / n * 1e6
    finally:
        os.waitpid(pid, 0)
        a.close()
        b.close()


def one_run(duration_s: float) -> tuple[float, int, float, float]:
    """(controller thread CPU [s], cycles, emulator CPU [s], emulator wall [s]) of one run."""
    fields = {f.name for f in dataclasses.fields(HilOptions)}
    extra: dict[str, Any] = {}
    if "spin_us" in fields:
        extra["spin_us"] = 0.0
    opts = HilOptions(
        scenario=load_scenario("paper"),
        duration_s=duration_s,
        encoder_timeout_ms=25.0,
        bus_kwargs={"busy_poll_us": 0},
        emulator_args=("--spin-us", "0"),
        **extra,
    )
    for _attempt in range(3):  # a run a host stall ended SAFE says nothing of the cycle
        cpu0 = time.thread_time()
        summary = run_hil(opts).summary.to_dict()
        cpu = time.thread_time() - cpu0
        if summary.get("phase") == "STOPPED":
            break
        print(
            f"run of {duration_s:g} s ended {summary.get('phase')} ({summary.get('cause')}): again"
        )
    else:
        raise SystemExit(f"bench_node: three runs of {duration_s:g} s did not end STOPPED")
    emu = summary.get("emulator") or {}
    return cpu, int(summary["cycles"]), float(emu["cpu_s"]), float(emu["wall_s"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--short-s", type=float, default=2.0)
    parser.add_argument("--long-s", type=float, default=8.0, help="the extra RUNNING time")
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--json", metavar="OUT.json")
    args = parser.parse_args()
    factor = host_factor()
    node: list[float] = []
    emulator: list[float] = []
    period_s = load_scenario("paper").period_s
    for _ in range(args.rounds):
        c1, n1, e1, _w1 = one_run(args.short_s)
        c2, n2, e2, _w2 = one_run(args.short_s + args.long_s)
        node.append((c2 - c1) / max(1, n2 - n1) * 1e6)
        emulator.append((e2 - e1) / (args.long_s / period_s) * 1e6)
    floor = wake_floor_us()
    report = {
        "host_factor": factor,
        "wake_floor_us": floor,
        "host_factor_after": host_factor(),
        "node_cpu_per_cycle_us": statistics.median(node),
        "emulator_cpu_per_period_us": statistics.median(emulator),
    }
    print(
        f"one blocking wait woken by a frame  {floor:7.1f} us (the floor of a cycle here)\n"
        f"controller node CPU per RUNNING cycle {report['node_cpu_per_cycle_us']:7.1f} us\n"
        f"emulator CPU per 1 kHz period       {report['emulator_cpu_per_period_us']:7.1f} us\n"
        f"host factor {factor:.2f}x before, {report['host_factor_after']:.2f}x after "
        "(1.0 on a fast host)"
    )
    write_json(args.json, report)


if __name__ == "__main__":
    main()
