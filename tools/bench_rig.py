"""Benchmark: the emulator's rig per 1 kHz period in a tight loop, no bus, no clock.

The ``paper`` rig (``release="start"``: the plant integrates every period) is driven
the way the realtime shell drives it: each period a command pair lands a few
sub-steps in (``advance_to``, ``receive``), then ``advance_to`` the boundary and
``boundary``; a heartbeat every 10 periods. Prints the mean cost per period, for a
compiled kernel of the rig where the tree has one (``Rig(kernel=...)``) and for the
reference, and the host factor; ``--json`` writes them. Where the tree has no kernel
(main today, 2e1dc39) only the reference is timed, as ``kernel``'s figure too
(``tools/bench_against.py --bench "bench_rig.py ..."``).

    python tools/bench_rig.py --periods 20000 --json out/bench_rig.json
"""

from __future__ import annotations

import argparse
import inspect
import time
from typing import Any

from benchlib import host_factor, write_json

from dadhil.config import load_scenario
from dadhil.protocol.codec import Codec

try:  # the trees since the emulator's split, and the older ones
    from firmware_sim.rig import Rig
except ImportError:  # pragma: no cover
    from firmware_sim.emulator import Rig  # type: ignore[attr-defined,no-redef]


def time_periods(periods: int, kernel: bool) -> float:
    """Mean seconds per period of the rig, after a warm-up of 500 periods."""
    scenario = load_scenario("paper")
    codec = Codec.load()
    extra: dict[str, Any] = {}
    if "kernel" in inspect.signature(Rig).parameters:
        extra["kernel"] = kernel
    rig = Rig(scenario, codec, lockstep=False, release="start", **extra)
    cmd1, cmd2 = codec.encoder("DRV1_CMD"), codec.encoder("DRV2_CMD")
    beat = codec.encoder("CTRL_HEARTBEAT")
    id1, id2, idh = (codec.frame_id(n) for n in ("DRV1_CMD", "DRV2_CMD", "CTRL_HEARTBEAT"))
    running = [2] * len(beat.fields)  # State RUNNING
    n_sub = rig.n_sub
    rig.boundary()
    t0 = 0.0
    for k in range(1, periods + 501):
        if k == 501:
            t0 = time.perf_counter()
        b = k * n_sub
        rig.advance_to(b - n_sub + 3)
        rig.receive(id1, cmd1.pack(0.01, 1))
        rig.receive(id2, cmd2.pack(0.01, 1))
        if k % 10 == 0:
            rig.receive(idh, beat.pack(*running))
        rig.next_send_j()
        rig.advance_to(b)
        rig.boundary()
    return (time.perf_counter() - t0) / periods


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--periods", type=int, default=20_000)
    parser.add_argument("--json", metavar="OUT.json")
    args = parser.parse_args()
    report: dict[str, Any] = {"host_factor": host_factor(), "periods": args.periods}
    for case, kernel in (("kernel", True), ("reference", False)):
        report[f"{case}_us_per_period"] = time_periods(args.periods, kernel) * 1e6
        print(f"{case:9s} rig per period: {report[f'{case}_us_per_period']:.2f} us")
    print(f"host factor {report['host_factor']:.2f}x (1.0 on a fast host)")
    write_json(args.json, report)


if __name__ == "__main__":
    main()
