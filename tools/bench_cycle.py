"""Benchmark: the controller node's core per RUNNING cycle, in a tight loop, no bus.

The emulator's rig (``paper``) and the supervisor exchange frames in process, in
lockstep, and each ``Supervisor.on_frame`` of a RUNNING ENC_POS is timed
(``time.perf_counter``): the decide step the loop's latency is made of, without the
bus and the clock. Two cases: ``lockstep`` (frames without bus times) and ``slots``
(bus times on the plant's clock and ``encoder_may_skip``, as ``dadhil hil`` runs on
unixcan: the slot rule of docs/design.md §3.10 on every cycle). Prints p50 / p90 /
mean per cycle and the host factor (1.0 on a fast host); ``--json`` writes them.
Runs on older trees too (``tools/bench_against.py --bench bench_cycle.py``).

    python tools/bench_cycle.py --cycles 20000 --json out/bench_cycle.json
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

from benchlib import host_factor, write_json

from dadhil.config import load_scenario
from dadhil.node.supervisor import Supervisor
from dadhil.protocol.codec import Codec

try:  # the trees since the emulator's split, and the older ones
    from firmware_sim.rig import Rig
except ImportError:  # pragma: no cover
    from firmware_sim.emulator import Rig  # type: ignore[attr-defined,no-redef]
try:
    from dadhil.node.events import Phase, SupervisorOptions
except ImportError:  # pragma: no cover
    from dadhil.node.supervisor import Phase, SupervisorOptions  # type: ignore[attr-defined,no-redef]


def _id(frame: Any) -> int:
    """A frame's ID under either spelling (``arbitration_id`` now, ``frame_id`` before)."""
    return int(frame.arbitration_id if hasattr(frame, "arbitration_id") else frame.frame_id)


def time_cycles(cycles: int, slots: bool) -> list[float]:
    """Seconds of each RUNNING ENC_POS ``on_frame``, ``cycles`` of them."""
    scenario = load_scenario("paper")
    codec = Codec.load()
    rig = Rig(scenario, codec, lockstep=True, release="running")
    options = SupervisorOptions(
        duration_s=cycles * scenario.period_s + 5.0,
        bus_time_is_plant_time=slots,
        encoder_may_skip=slots,
    )
    sup = Supervisor(scenario, options, codec=codec)
    enc_id = codec.frame_id("ENC_POS")
    t = 0.0
    for f in sup.start(t).frames:
        rig.receive(_id(f), f.data)
    pending = rig.boundary()
    times: list[float] = []
    clock = time.perf_counter
    while len(times) < cycles and not sup.done:
        for f in pending:
            fid = _id(f)
            running = sup.phase is Phase.RUNNING and fid == enc_id
            t0 = clock()
            out = sup.on_frame(t, fid, f.data, 1000.0 + t if slots else None)
            dt = clock() - t0
            if running:
                times.append(dt)
            for c in (*(out.commands or ()), *out.frames):
                rig.receive(_id(c), c.data)
        t += scenario.period_s
        pending = rig.step_period() if rig.pair_complete else rig.boundary()
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cycles", type=int, default=20_000)
    parser.add_argument("--json", metavar="OUT.json")
    args = parser.parse_args()
    report: dict[str, Any] = {"host_factor": host_factor(), "cycles": args.cycles}
    for case, slots in (("lockstep", False), ("slots", True)):
        times = sorted(time_cycles(args.cycles, slots))
        figures = {
            "p50_us": times[len(times) // 2] * 1e6,
            "p90_us": times[int(len(times) * 0.9)] * 1e6,
            "mean_us": statistics.fmean(times) * 1e6,
        }
        report[case] = figures
        print(
            f"{case:9s} on_frame per RUNNING cycle: p50 {figures['p50_us']:.2f} us, "
            f"p90 {figures['p90_us']:.2f} us, mean {figures['mean_us']:.2f} us"
        )
    print(f"host factor {report['host_factor']:.2f}x (1.0 on a fast host)")
    write_json(args.json, report)


if __name__ == "__main__":
    main()
