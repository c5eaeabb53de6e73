"""Per-call CPU of a frame's receive and send: python-can's API against the frame port.

For each bus the same frames go through ``bus.send`` / ``bus.recv`` (a
``can.Message`` each) and through :func:`dadhil.bus.port.frame_port`'s ``send_frame``
/ ``recv_frame`` (no message object), side by side in one run:

* ``unixcan``: two buses of one process on a temporary channel (``--peers`` more
  receivers on it: a send costs one ``sendto`` per peer); ``raw`` beside it is the
  floor, one ``sendto`` and one ``recv`` of the same 40-byte datagram on plain Unix
  sockets. ``wait_empty_*`` is the CPU of a 2 ms wait that no frame ends: ``recv``
  spins its ``busy_poll_us`` (100 us) first, the port blocks at once.
* ``virtual``: python-can's virtual bus through the generic adapter (the adapter's
  cost over the API it wraps).

Figures are thread CPU (``time.thread_time``) per call in microseconds, the median
over ``--repeat`` rounds of ``--count`` calls, the garbage collector off, with the
host factor (the 10^6-loop, 1.0 on a fast host). On a tree without
``dadhil.bus.port`` (2e1dc39) only the API columns are measured, so
``tools/bench_against.py --rev 2e1dc39 --bench bench_port.py --this-scripts``
compares those. Usage::

    python tools/bench_port.py --json out/bench_port.json

Limits: one process, one thread (no wake-ups between processes: ``bench_transport.py``
has those); a busy host inflates every figure, the ratios within one run hold better.
"""

from __future__ import annotations

import argparse
import gc
import os
import socket
import statistics
import struct
import tempfile
import time
from collections.abc import Callable
from typing import Any

import can
from benchlib import host_factor, write_json

try:
    from dadhil.bus.port import frame_port
except ImportError:  # a tree before the frame port
    frame_port = None  # type: ignore[assignment]

BATCH = 8
"""Frames in flight at once: below a Unix socket's queue of 11, so no send drops."""
DATA = bytes(range(8))
ID = 0x101


def per_call_us(
    send: Callable[[], None], recv: Callable[[], object], count: int, repeat: int
) -> tuple[float, float]:
    """Median thread-CPU microseconds of one ``send()`` and of one ``recv()`` that finds
    a frame waiting, in batches of :data:`BATCH`."""
    clock = time.thread_time_ns
    sends, recvs = [], []
    batches = max(1, count // BATCH)
    for round_ in range(repeat + 1):  # round 0 warms up
        t_send = t_recv = 0
        for _ in range(batches):
            t0 = clock()
            for _ in range(BATCH):
                send()
            t1 = clock()
            for _ in range(BATCH):
                if recv() is None:
                    raise SystemExit("bench_port: a frame sent was not received")
            t_send += t1 - t0
            t_recv += clock() - t1
        if round_:
            sends.append(t_send / (batches * BATCH) / 1000.0)
            recvs.append(t_recv / (batches * BATCH) / 1000.0)
    return statistics.median(sends), statistics.median(recvs)


def wait_us(wait: Callable[[], object], count: int) -> float:
    """Median thread-CPU microseconds of one wait that times out."""
    clock = time.thread_time_ns
    samples = []
    for _ in range(count):
        t0 = clock()
        if wait() is not None:
            raise SystemExit("bench_port: a frame came during an empty wait")
        samples.append((clock() - t0) / 1000.0)
    return statistics.median(samples)


def bench_unixcan(count: int, repeat: int, peers: int) -> dict[str, float]:
    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="bench-port-") as base:
        tx = can.Bus(interface="unixcan", channel="bench", base_dir=base)
        rx = can.Bus(interface="unixcan", channel="bench", base_dir=base)
        others = [
            can.Bus(interface="unixcan", channel="bench", base_dir=base) for _ in range(peers)
        ]
        try:
            msg = can.Message(arbitration_id=ID, is_extended_id=False, data=DATA)

            def drain_others() -> None:
                for bus in others:
                    while bus.recv(0) is not None:
                        pass

            def api_send() -> None:
                tx.send(msg)

            def api_recv() -> object:
                drain_others()
                return rx.recv(0)

            out["send_api_us"], out["recv_api_us"] = per_call_us(api_send, api_recv, count, repeat)
            out["wait_empty_api_us"] = wait_us(lambda: rx.recv(0.002), 200)
            if frame_port is not None:
                tx_port, rx_port = frame_port(tx), frame_port(rx)

                def port_send() -> None:
                    tx_port.send_frame(ID, DATA)

                def port_recv() -> object:
                    drain_others()
                    return rx_port.recv_frame(0)

                out["send_port_us"], out["recv_port_us"] = per_call_us(
                    port_send, port_recv, count, repeat
                )
                out["wait_empty_port_us"] = wait_us(lambda: rx_port.recv_frame(0.002), 200)
        finally:
            for bus in (tx, rx, *others):
                bus.shutdown()
    return out


def bench_raw(count: int, repeat: int) -> dict[str, float]:
    """One ``sendto`` and one ``recv`` of a unixcan-sized datagram: the floor."""
    with tempfile.TemporaryDirectory(prefix="bench-port-") as base:
        path = os.path.join(base, "rx.sock")
        rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        rx.bind(path)
        tx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        datagram = struct.pack("=2sBBIQdIB3x", b"uC", 1, 0, 1, 1, time.time(), ID, 8) + DATA
        try:
            send, recv = tx.sendto, rx.recv
            flags = socket.MSG_DONTWAIT
            s, r = per_call_us(
                lambda: send(datagram, flags, path), lambda: recv(97, flags), count, repeat
            )
        finally:
            tx.close()
            rx.close()
    return {"sendto_us": s, "recv_us": r}


def bench_virtual(count: int, repeat: int) -> dict[str, float]:
    out: dict[str, float] = {}
    channel = f"bench-port-{os.getpid()}"
    tx = can.Bus(interface="virtual", channel=channel)
    rx = can.Bus(interface="virtual", channel=channel)
    try:
        msg = can.Message(arbitration_id=ID, is_extended_id=False, data=DATA)
        out["send_api_us"], out["recv_api_us"] = per_call_us(
            lambda: tx.send(msg), lambda: rx.recv(0), count, repeat
        )
        if frame_port is not None:
            tx_port, rx_port = frame_port(tx), frame_port(rx)
            out["send_port_us"], out["recv_port_us"] = per_call_us(
                lambda: tx_port.send_frame(ID, DATA), lambda: rx_port.recv_frame(0), count, repeat
            )
    finally:
        tx.shutdown()
        rx.shutdown()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--count", type=int, default=20_000, help="calls per round")
    parser.add_argument("--repeat", type=int, default=5, help="rounds (the median is taken)")
    parser.add_argument("--peers", type=int, default=0, help="more unixcan receivers")
    parser.add_argument("--json", metavar="OUT", help="write the figures to this JSON file")
    args = parser.parse_args(argv)
    report: dict[str, Any] = {"host_factor": host_factor()}
    gc.disable()
    try:
        report["unixcan"] = bench_unixcan(args.count, args.repeat, args.peers)
        report["raw"] = bench_raw(args.count, args.repeat)
        report["virtual"] = bench_virtual(args.count, args.repeat)
    finally:
        gc.enable()
    report["host_factor_after"] = host_factor()
    _print(report, args.peers)
    write_json(args.json, report)
    return 0


def _print(report: dict[str, Any], peers: int) -> None:
    def cell(figures: dict[str, float], key: str) -> str:
        value = figures.get(key)
        return f"{value:8.2f}" if value is not None else "       -"

    print(f"thread CPU per call, us (unixcan with {1 + peers} peer(s) per send)")
    print(f"{'':28s} {'API':>8s} {'port':>8s} {'ratio':>6s}")
    rows = [
        ("unixcan send", report["unixcan"], "send"),
        ("unixcan recv (frame waiting)", report["unixcan"], "recv"),
        ("unixcan 2 ms wait, no frame", report["unixcan"], "wait_empty"),
        ("virtual send (generic port)", report["virtual"], "send"),
        ("virtual recv (generic port)", report["virtual"], "recv"),
    ]
    for name, figures, key in rows:
        api, port = figures.get(f"{key}_api_us"), figures.get(f"{key}_port_us")
        ratio = f"{port / api:6.2f}" if api and port is not None else "     -"
        print(
            f"{name:28s} {cell(figures, f'{key}_api_us')} {cell(figures, f'{key}_port_us')} {ratio}"
        )
    raw = report["raw"]
    print(f"{'raw sendto / recv (floor)':28s} {raw['sendto_us']:8.2f} {raw['recv_us']:8.2f}")
    print(
        f"host factor {report['host_factor']:.2f}x before, {report['host_factor_after']:.2f}x "
        "after (1.0 on a fast host)"
    )


if __name__ == "__main__":
    raise SystemExit(main())
