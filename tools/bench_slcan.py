"""Round-trip latency through the emulated USB-CAN (slcan) adapter versus straight unixcan.

In one run, against the same kind of echo peer (a unixcan process that sends
back every frame, from ``tools/bench_transport.py``):

* ``unixcan``: the pinger on unixcan, straight to the echo peer;
* ``slcan_pty``: the pinger on python-can's stock ``slcan`` interface, through
  the pseudo-terminal of ``python -m dadhil.bus.slcan_adapter`` (its own
  process, bridged to the echo peer's unixcan channel), as a bench controller
  would reach a USB-CAN adapter.

Prints p50/p99/max in microseconds side by side and the latency the adapter
path adds at the median; with ``--json OUT`` also writes ``{"unixcan":
{"rtt_p50_us": ..., ...}, "slcan_pty": {...}, "added_p50_us": ...}``. No
assertions: numbers for the README.

Limits: one frame in flight; the slcan path includes python-can's byte-at-a-time
serial reader and two extra process hops (host -> adapter -> bus and back), but
no USB: a real adapter adds its USB polling (~125 us to 1 ms per direction) and
the CAN bit time. Numbers depend on the host's load (run it twice on a shared
machine).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import select
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from typing import Any

import can

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_transport import ECHO_STOP_ID, echo_process, round_trips, summary

ENV_BASE_DIR = "DADHIL_UNIXCAN_DIR"


@contextlib.contextmanager
def adapter_process(channel: str, env: dict[str, str]) -> Iterator[str]:
    """``python -m dadhil.bus.slcan_adapter`` on ``channel``; yields its pty path."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "dadhil.bus.slcan_adapter", "-i", "unixcan", "-c", channel],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], 30.0)
        path = proc.stdout.readline().strip() if ready else ""
        if not path.startswith("/dev/"):
            raise RuntimeError(f"the slcan adapter did not start (printed {path!r})")
        yield path
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def measure(bus: can.BusABC, count: int, warmup: int) -> dict[str, float]:
    try:
        return summary(round_trips(bus, count, warmup))
    finally:
        bus.send(can.Message(arbitration_id=ECHO_STOP_ID, is_extended_id=False))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=2000, help="timed round trips per path")
    parser.add_argument("--warmup", type=int, default=200, help="untimed round trips first")
    parser.add_argument("--json", metavar="OUT.json", help="also write the results here")
    args = parser.parse_args()

    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="bench-slcan-") as base:
        os.chmod(base, 0o700)
        env = {**os.environ, ENV_BASE_DIR: base}
        with echo_process("unixcan", "direct", base):
            bus = can.Bus(interface="unixcan", channel="direct", base_dir=base)
            try:
                results["unixcan"] = measure(bus, args.count, args.warmup)
            finally:
                bus.shutdown()
        with echo_process("unixcan", "via_pty", base), adapter_process("via_pty", env) as path:
            host = can.Bus(interface="slcan", channel=path, bitrate=1_000_000, sleep_after_open=0)
            try:
                results["slcan_pty"] = measure(host, args.count, args.warmup)
            finally:
                host.shutdown()
    results["added_p50_us"] = round(
        results["slcan_pty"]["rtt_p50_us"] - results["unixcan"]["rtt_p50_us"], 1
    )

    print(f"{'path':<12} {'p50 us':>9} {'p99 us':>9} {'max us':>9} {'n':>6}")
    for name in ("unixcan", "slcan_pty"):
        r = results[name]
        print(
            f"{name:<12} {r['rtt_p50_us']:9.1f} {r['rtt_p99_us']:9.1f} "
            f"{r['rtt_max_us']:9.1f} {r['n']:6d}"
        )
    print(f"the pty adapter adds {results['added_p50_us']:.1f} us to a round trip at the median")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(results, fh, indent=2)
            fh.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
