"""Benchmark the live view's sink: what one ``frame()`` and one ``json()`` call cost.

What it measures. The recorder's thread feeds its sinks every 20 ms with what
the loop did since; this feeds a sink the same way, in real time, for
``--seconds`` of a 1 kHz run: per millisecond ENC_POS received and DRV1_CMD,
DRV2_CMD sent, per 10 ms the two drives' status, per 100 ms a heartbeat
(3.3 frames a millisecond), one ``/dadhil/controller`` record (the
recorder's 14 fields, built outside the timing) and, per batch, one
``/dadhil/events`` record. Only the calls are timed. Cases:

* ``idle``: :class:`dadhil.node.live.FoxgloveSink`, no client connected;
* ``watched``: the same, one WebSocket client subscribed to every channel
  (the ``websockets`` package in a process of its own, as the Foxglove app
  is, counting what it receives: ``received``), default decimation
  (frames 50 Hz per ID and direction, controller 50 Hz);
* ``watched_all``: the same with ``frames_hz=None`` (every frame);
* ``mcap``: for scale, :class:`~dadhil.node.recorder.McapSink` into an MCAP
  file in memory (``decode=False``, raw frames as the view has).

Figures, the median over ``--repeat`` runs (interleaved): microseconds per
``frame()``, per controller ``json()``, per event ``json()``, and
``busy_ms_per_s``: milliseconds of the recorder's thread per second of run.
Usage::

    python tools/bench_live.py [--seconds 2] [--repeat 3] [--json out.json]

Limits: a shared machine (figures move by 10-20 % between runs); only the
caller's time is counted, not the SDK's Rust threads that send to the
client (they do not hold the interpreter lock); one client.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import statistics
import subprocess
import sys
import time
from typing import Any

import can
from websockets.typing import Subprotocol

from dadhil.bus.mcaplog import McapWriter
from dadhil.node.live import FoxgloveSink
from dadhil.node.recorder import (
    CONTROLLER_SCHEMA,
    CONTROLLER_TOPIC,
    EVENTS_SCHEMA,
    EVENTS_TOPIC,
    McapSink,
)

CHANNEL = "bench0"
BATCH_MS = 20
SUBPROTOCOLS = [Subprotocol("foxglove.sdk.v1"), Subprotocol("foxglove.websocket.v1")]
CASES = ("idle", "watched", "watched_all", "mcap")


def frames_of_ms(t: float, k: int) -> list[can.Message]:
    """The frames of millisecond ``k`` of the run (at time ``t``)."""
    out = [
        can.Message(timestamp=t, arbitration_id=0x101, data=bytes(8), is_extended_id=False,
                    channel=CHANNEL),
        can.Message(timestamp=t + 1e-4, arbitration_id=0x111, data=bytes(4),
                    is_extended_id=False, channel=CHANNEL, is_rx=False),
        can.Message(timestamp=t + 1e-4, arbitration_id=0x112, data=bytes(4),
                    is_extended_id=False, channel=CHANNEL, is_rx=False),
    ]  # fmt: skip
    if k % 10 == 0:
        for i in (0x121, 0x122):
            out.append(can.Message(timestamp=t + 2e-4, arbitration_id=i, data=bytes(6),
                                   is_extended_id=False, channel=CHANNEL))  # fmt: skip
    if k % 100 == 0:
        out.append(can.Message(timestamp=t + 3e-4, arbitration_id=0x700, data=bytes(1),
                               is_extended_id=False, channel=CHANNEL))  # fmt: skip
    return out


def record(k: int) -> dict[str, Any]:
    return {
        "k": k, "t": k * 1e-3, "counts": 1000 + k, "theta": 0.1 + k * 1e-6, "r": 0.1,
        "e": k * 1e-6, "theta_hat": 0.1, "omega_hat": 0.01, "disturbance": 0.002,
        "u": 0.05, "tau1": 0.03, "tau2": -0.02, "latency_us": 87.5, "phase": "RUNNING",
    }  # fmt: skip


async def client(port: int) -> int:
    """Subscribe to every channel of the server on ``port``; count messages until stdin closes."""
    import websockets

    uri = f"ws://127.0.0.1:{port}"
    received = 0
    async with websockets.connect(uri, subprotocols=SUBPROTOCOLS, compression=None) as ws:
        channels: list[int] = []
        while not channels:
            msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
            if msg.get("op") == "advertise":
                channels = [c["id"] for c in msg["channels"]]
        subs = [{"id": i, "channelId": c} for i, c in enumerate(channels)]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        print("subscribed", flush=True)
        done = asyncio.ensure_future(asyncio.to_thread(sys.stdin.read))
        while not done.done():
            try:
                data = await asyncio.wait_for(ws.recv(), 0.1)
            except TimeoutError:
                continue
            except websockets.ConnectionClosed:
                break
            if isinstance(data, bytes) and data[:1] == b"\x01":
                received += 1
        await done
    return received


class Client:
    """:func:`client` in a process of its own, as the Foxglove app is."""

    def __init__(self, port: int) -> None:
        self._proc = subprocess.Popen(
            [sys.executable, __file__, "--client", str(port)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self._proc.stdout is not None
        if self._proc.stdout.readline().strip() != "subscribed":
            self._proc.kill()
            raise RuntimeError("the client could not subscribe")
        time.sleep(0.3)  # the server takes the subscriptions in

    def stop(self) -> int:
        """The number of messages the client received."""
        out, _ = self._proc.communicate(timeout=20)
        return int(out.split()[-1])


def run(case: str, seconds: float) -> dict[str, float]:
    """One case: the timed calls of ``seconds`` of a 1 kHz run, fed in 20 ms batches."""
    c: Client | None = None
    if case == "mcap":
        sink: Any = McapSink(McapWriter(io.BytesIO(), decode=False))
    else:
        frames_hz = None if case == "watched_all" else 50.0
        sink = FoxgloveSink("127.0.0.1", 0, channel_name=CHANNEL, frames_hz=frames_hz)
        if case != "idle":
            c = Client(sink.port)
    clock = time.perf_counter
    t_frames = t_cycles = t_events = 0.0
    n_frames = n_cycles = n_events = 0
    t0 = time.time()
    start = clock()
    for b in range(round(seconds * 1000 / BATCH_MS)):
        ks = range(b * BATCH_MS, (b + 1) * BATCH_MS)
        frames = [m for k in ks for m in frames_of_ms(t0 + k * 1e-3, k)]
        records = [(record(k), int((t0 + k * 1e-3) * 1e9) + 500_000) for k in ks]
        event = {"old": "RUNNING", "new": "RUNNING", "cause": None}
        t = clock()
        for m in frames:
            sink.frame(m)
        t_frames += clock() - t
        t = clock()
        for r, ns in records:
            sink.json(CONTROLLER_TOPIC, CONTROLLER_SCHEMA, r, ns)
        t_cycles += clock() - t
        t = clock()
        sink.json(EVENTS_TOPIC, EVENTS_SCHEMA, event, records[-1][1] + 1)
        t_events += clock() - t
        n_frames += len(frames)
        n_cycles += len(records)
        n_events += 1
        time.sleep(max(0.0, start + (b + 1) * BATCH_MS / 1000 - clock()))
    sink.close()
    out = {
        "frame_us": t_frames / n_frames * 1e6,
        "controller_us": t_cycles / n_cycles * 1e6,
        "event_us": t_events / n_events * 1e6,
        "busy_ms_per_s": (t_frames + t_cycles + t_events) / seconds * 1e3,
        "offered": n_frames + n_cycles + n_events,
    }
    if c is not None:
        out["received"] = c.stop()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--json", help="write the figures to this file too")
    parser.add_argument("--client", type=int, metavar="PORT", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.client is not None:
        print(asyncio.run(client(args.client)))
        return 0
    runs: dict[str, list[dict[str, float]]] = {case: [] for case in CASES}
    for _ in range(args.repeat):
        for case, got in runs.items():  # interleaved: a slow moment spreads over the cases
            got.append(run(case, args.seconds))
    results = {
        case: {key: statistics.median(r[key] for r in got) for key in got[0]}
        for case, got in runs.items()
    }
    print(
        f"{'case':12} {'frame us':>9} {'controller us':>14} {'event us':>9} "
        f"{'busy ms/s':>10} {'received/offered':>17}"
    )
    for case, r in results.items():
        rec = f"{r['received']:.0f}/{r['offered']:.0f}" if "received" in r else "-"
        print(
            f"{case:12} {r['frame_us']:9.2f} {r['controller_us']:14.2f} {r['event_us']:9.2f} "
            f"{r['busy_ms_per_s']:10.2f} {rec:>17}"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"seconds": args.seconds, "python": sys.version.split()[0], **results}, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
