"""How well ``dadhil replay`` keeps a recording's time on this host.

Writes an MCAP log of ``--seconds`` (default 10) of traffic at ``--rate``
(default 1 kHz, one frame per period, IDs cycling over the DBC's periodic
messages), replays it at 1x with ``python -m dadhil.app.replay`` onto a private
unixcan channel (its own socket directory, removed at the end) while this
process receives, and prints:

* the replayer's timing error (``send`` called minus the scheduled instant)
  p50/p99/max in us, from its ``--json`` report;
* the receiver's view: frames received of those sent, and the error of each
  frame's arrival interval against the recorded one (p50/p99/max of the
  absolute difference, us; it includes the transport and the receiver's own
  wake-ups, so it is an upper bound of what a peer sees).

``--json OUT`` also writes both as JSON. Figures only, no assertions: run it
twice on a shared machine (stalls of a few ms show in p99/max).
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

from dadhil.bus.mcaplog import McapWriter
from dadhil.bus.timing import summary_us
from dadhil.bus.unixcan import ENV_BASE_DIR

IDS = (0x101, 0x102, 0x181, 0x201, 0x202)


def write_log(path: Path, seconds: float, rate_hz: float, channel: str) -> int:
    """A log of ``seconds`` at ``rate_hz``; frame k carries k. Returns the frame count."""
    n = round(seconds * rate_hz)
    t0 = 1_765_000_000.0
    writer = McapWriter(str(path), decode=False)
    try:
        for k in range(n):
            writer.on_message_received(
                can.Message(
                    timestamp=t0 + k / rate_hz,
                    arbitration_id=IDS[k % len(IDS)],
                    is_extended_id=False,
                    data=struct.pack("<Q", k),
                    channel=channel,
                )
            )
    finally:
        writer.stop()
    return n


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rate", type=float, default=1000.0, help="frames per second")
    parser.add_argument("--spin-us", type=float, help="passed to dadhil replay (default: its own)")
    parser.add_argument("--json", metavar="OUT.json")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="bench-replay-") as tmp:
        work = Path(tmp)
        base = work / "u"
        base.mkdir(mode=0o700)
        env = {**os.environ, ENV_BASE_DIR: str(base)}
        log = work / "bench.mcap"
        sent = write_log(log, args.seconds, args.rate, "bench0")
        report_path = work / "replay.json"

        arrivals: list[float] = []
        payloads: list[int] = []
        stop = threading.Event()
        rx = can.Bus(interface="unixcan", channel="out", base_dir=str(base))

        def receive() -> None:
            while not stop.is_set():
                msg = rx.recv(0.05)
                if msg is not None:
                    arrivals.append(time.perf_counter())
                    payloads.append(struct.unpack("<Q", bytes(msg.data))[0])

        thread = threading.Thread(target=receive, daemon=True)
        thread.start()
        try:
            run = subprocess.run(
                [sys.executable, "-m", "dadhil.app.replay", str(log), "-i", "unixcan",
                 "-c", "out", "--quiet", "--json", str(report_path),
                 *([] if args.spin_us is None else ["--spin-us", str(args.spin_us)])],
                env=env, capture_output=True, text=True, timeout=args.seconds * 3 + 60,
            )  # fmt: skip
            time.sleep(0.2)  # the last frames in flight
        finally:
            stop.set()
            thread.join()
            rx.shutdown()
        if run.returncode != 0:
            print(run.stderr, file=sys.stderr)
            return 1
        replay: dict[str, Any] = json.loads(report_path.read_text())

    err = replay["timing_error_us"]
    got = np.asarray(payloads, dtype=np.int64)
    at = np.asarray(arrivals)
    # Interval error only between frames received back to back (a lost frame breaks a pair).
    pairs = np.diff(got) == 1
    interval_err = np.abs(np.diff(at)[pairs] - 1.0 / args.rate)
    rx_summary = summary_us(interval_err)
    print(
        f"dadhil replay, {args.seconds:g} s at {args.rate:g} Hz on unixcan, "
        f"spin {'default' if args.spin_us is None else f'{args.spin_us:g} us'} "
        f"({replay['frames_sent']} of {sent} frames sent, {replay['late_frames']} > 1 ms late)"
    )
    print(
        f"  send timing error [us]:       p50 {err['p50_us']:8.1f}  p99 {err['p99_us']:8.1f}  "
        f"max {err['max_us']:8.1f}"
    )
    print(
        f"  receiver: {len(got)} of {sent} frames; |arrival interval - recorded| [us]: "
        f"p50 {rx_summary['p50_us']:.1f}  p99 {rx_summary['p99_us']:.1f}  "
        f"max {rx_summary['max_us']:.1f}"
    )
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "seconds": args.seconds,
                    "rate_hz": args.rate,
                    "spin_us": args.spin_us,
                    "frames": sent,
                    "replay": replay,
                    "received": len(got),
                    "arrival_interval_error_us": rx_summary,
                },
                indent=2,
            )
            + "\n"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
