"""Round-trip latency of the cross-process CAN transports a kernel without CAN can use.

Measures, through the python-can API, the time for a frame to go out and come
back from an echo peer:

* ``unixcan``: dadhil's Unix-datagram interface, echo in another process, with
  its default busy polling (``recv`` polls ~100 us before it sleeps);
* ``unixcan_no_busy_poll``: the same with ``busy_poll_us=0`` (for information:
  it shows the cost of waking a sleeping process on this host);
* ``remote``: python-can-remote (a websocket hub, ``python -m can_remote``
  serving a virtual bus on 127.0.0.1), echo in another process, both peers
  clients of the hub;
* ``virtual``: python-can's in-process virtual bus, echo in another thread
  (a floor: no process boundary at all).

Prints a table and the unixcan speed-up over remote at the median; with
``--json OUT`` also writes ``{"unixcan": {"rtt_p50_us": ..., "rtt_p99_us": ...},
"remote": {...}, "virtual": {...}, "unixcan_no_busy_poll": {...}}``. The garbage
collector is paused during the timed loops of every transport alike.
Subprocesses, the hub and the socket directory are removed on exit, also on
error.

Limits: a single pair of peers, one frame in flight; numbers depend on the load
of the host (run it twice on a shared machine).
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from typing import Any

import can

ECHO_STOP_ID = 0x7FF
READY = "ready"


def percentile(sorted_values: list[float], q: float) -> float:
    """Nearest-rank percentile of an ascending list (``q`` in 0..100)."""
    index = min(len(sorted_values) - 1, max(0, round(q / 100 * len(sorted_values)) - 1))
    return sorted_values[index]


def round_trips(bus: can.BusABC, count: int, warmup: int) -> list[float]:
    """Send ``warmup + count`` frames one at a time and time each echo, in us."""
    rtts: list[float] = []
    gc.collect()
    gc.disable()
    try:
        for i in range(warmup + count):
            msg = can.Message(
                arbitration_id=0x181, is_extended_id=False, data=i.to_bytes(4, "little") * 2
            )
            t0 = time.perf_counter_ns()
            bus.send(msg, timeout=5.0)
            while True:
                reply = bus.recv(timeout=5.0)
                if reply is None:
                    raise RuntimeError(f"no echo for frame {i} within 5 s")
                if reply.data == msg.data:
                    break
            t1 = time.perf_counter_ns()
            if i >= warmup:
                rtts.append((t1 - t0) / 1000.0)
    finally:
        gc.enable()
    return rtts


def summary(rtts: list[float]) -> dict[str, float]:
    ordered = sorted(rtts)
    return {
        "rtt_p50_us": round(percentile(ordered, 50), 1),
        "rtt_p99_us": round(percentile(ordered, 99), 1),
        "rtt_max_us": round(ordered[-1], 1),
        "n": len(ordered),
    }


def echo(bus: can.BusABC, stop: threading.Event | None = None) -> None:
    """Send back every frame received until the stop frame (or ``stop`` is set)."""
    gc.disable()
    while stop is None or not stop.is_set():
        msg = bus.recv(timeout=0.2)
        if msg is None:
            continue
        if msg.arbitration_id == ECHO_STOP_ID:
            return
        bus.send(msg, timeout=5.0)


def run_echo_process(
    interface: str, channel: str, base_dir: str | None, busy_poll_us: float | None
) -> None:
    """Entry point of the echo subprocess (``--echo``)."""
    kwargs: dict[str, Any] = {"interface": interface, "channel": channel}
    if base_dir:
        kwargs["base_dir"] = base_dir
    if busy_poll_us is not None:
        kwargs["busy_poll_us"] = busy_poll_us
    with can.Bus(**kwargs) as bus:
        print(READY, flush=True)
        echo(bus)


@contextlib.contextmanager
def echo_process(
    interface: str, channel: str, base_dir: str | None = None, busy_poll_us: float | None = None
) -> Iterator[None]:
    """Run an echo peer in a subprocess for the duration of the block."""
    cmd = [sys.executable, os.path.abspath(__file__), "--echo", interface, "--channel", channel]
    if base_dir:
        cmd += ["--base-dir", base_dir]
    if busy_poll_us is not None:
        cmd += ["--busy-poll-us", str(busy_poll_us)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline().strip()
        if line != READY:
            raise RuntimeError(f"echo process for {interface} did not start (got {line!r})")
        yield
    finally:
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=5)
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def stop_echo(bus: can.BusABC) -> None:
    bus.send(can.Message(arbitration_id=ECHO_STOP_ID, is_extended_id=False, data=b"STOP"))


def bench_unixcan(count: int, warmup: int, busy_poll_us: float | None = None) -> dict[str, float]:
    base = tempfile.mkdtemp(prefix="uc-bench-")
    kwargs: dict[str, Any] = {} if busy_poll_us is None else {"busy_poll_us": busy_poll_us}
    try:
        with (
            can.Bus(interface="unixcan", channel="bench", base_dir=base, **kwargs) as bus,
            echo_process("unixcan", "bench", base, busy_poll_us),
        ):
            rtts = round_trips(bus, count, warmup)
            stop_echo(bus)
        return summary(rtts)
    finally:
        shutil.rmtree(base, ignore_errors=True)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def wait_for_port(port: int, proc: subprocess.Popen[bytes], timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"can_remote server exited with code {proc.returncode}")
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.2):
            return
        time.sleep(0.05)
    raise RuntimeError(f"can_remote server did not listen on port {port} within {timeout} s")


def bench_remote(count: int, warmup: int) -> dict[str, float]:
    port = free_port()
    server = subprocess.Popen(
        [
            *(sys.executable, "-m", "can_remote", "-i", "virtual", "-c", "bench"),
            *("-H", "127.0.0.1", "-p", str(port)),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        wait_for_port(port, server)
        url = f"ws://127.0.0.1:{port}/"
        with can.Bus(interface="remote", channel=url) as bus, echo_process("remote", url):
            rtts = round_trips(bus, count, warmup)
            stop_echo(bus)
        return summary(rtts)
    finally:
        server.terminate()
        try:
            server.wait(timeout=5)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()


def bench_virtual(count: int, warmup: int) -> dict[str, float]:
    channel = f"bench-{os.getpid()}"
    stop = threading.Event()
    with (
        can.Bus(interface="virtual", channel=channel) as bus,
        can.Bus(interface="virtual", channel=channel) as peer,
    ):
        thread = threading.Thread(target=echo, args=(peer, stop), daemon=True)
        thread.start()
        try:
            rtts = round_trips(bus, count, warmup)
        finally:
            stop.set()
            thread.join(timeout=5)
    return summary(rtts)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--json", metavar="OUT", help="write the results to this JSON file")
    parser.add_argument("-n", "--count", type=int, default=3000, help="timed round trips")
    parser.add_argument("--warmup", type=int, default=300, help="untimed round trips first")
    parser.add_argument("--echo", help=argparse.SUPPRESS)
    parser.add_argument("--channel", help=argparse.SUPPRESS)
    parser.add_argument("--base-dir", help=argparse.SUPPRESS)
    parser.add_argument("--busy-poll-us", type=float, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.echo:
        run_echo_process(args.echo, args.channel, args.base_dir, args.busy_poll_us)
        return 0

    results = {
        "unixcan": bench_unixcan(args.count, args.warmup),
        "remote": bench_remote(args.count, args.warmup),
        "virtual": bench_virtual(args.count, args.warmup),
        "unixcan_no_busy_poll": bench_unixcan(args.count, args.warmup, busy_poll_us=0),
    }
    ratio = results["remote"]["rtt_p50_us"] / results["unixcan"]["rtt_p50_us"]
    results["unixcan"]["speedup_vs_remote_p50"] = round(ratio, 1)

    print(f"{'transport':<22} {'p50 us':>9} {'p99 us':>9} {'max us':>9} {'n':>6}")
    for name, r in results.items():
        print(
            f"{name:<22} {r['rtt_p50_us']:>9.1f} {r['rtt_p99_us']:>9.1f} "
            f"{r['rtt_max_us']:>9.1f} {r['n']:>6}"
        )
    u = results["unixcan"]
    verdict = "PASS" if u["rtt_p50_us"] <= 60 and u["rtt_p99_us"] <= 300 and ratio >= 5 else "FAIL"
    print(
        f"unixcan is {ratio:.1f}x faster than remote at the median "
        f"(targets: p50 <= 60 us, p99 <= 300 us, >= 5x): {verdict}"
    )
    if args.json:
        with open(args.json, "w", encoding="utf-8") as out:
            json.dump(results, out, indent=2)
            out.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
