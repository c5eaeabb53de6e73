"""Timing benchmark of the firmware emulator in realtime mode: ENC_POS jitter and CPU share.

Starts ``python -m firmware_sim`` as a subprocess on a private unixcan channel
(``--release start``, so the plant integrates every period: 1 kHz encoder,
10 kHz plant with the ``paper`` scenario), listens with a python-can bus for
``--seconds`` after a warm-up, and reports:

* jitter of the ENC_POS period, ``|interval - period|`` between consecutive
  frames, from the unixcan frame timestamps (the sender's clock at the moment
  of sending, so the listener's own scheduling does not count): p50, p99, max;
  intervals across a frame the listener lost (alive counter gap) are left out
  and counted;
* ``cpu_fraction``: the emulator's CPU time (user + system, from
  ``/proc/<pid>/stat``) over the wall time of the same window;
* the emulator's own report (lag behind deadlines, late sends, skipped periods).

``--spin-us`` takes several values to measure the trade-off of the hybrid wait
(sleep until that long before the deadline, then spin). ``--client`` also
answers every ENC_POS with DRV1_CMD and DRV2_CMD (DISABLE) from the listener
process, so the receive path is loaded too. ``--json OUT`` writes the numbers
of the first ``--spin-us`` value at the top level (``enc_period_jitter_p99_us``,
``cpu_fraction``, ...) and every run under ``runs``.

Limits: numbers are for this host at this moment (run it twice on a shared
machine); Linux only (/proc, unixcan).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

from dadhil.config import load_scenario
from dadhil.protocol.codec import Codec
from dadhil.protocol.values import DriveMode
from firmware_sim.summary import EmulatorSummary

CHANNEL = "bench"


def cpu_ticks(pid: int) -> int:
    """utime + stime of a process, in clock ticks (/proc/<pid>/stat fields 14 and 15)."""
    text = Path(f"/proc/{pid}/stat").read_text()
    fields = text[text.rindex(")") + 2 :].split()
    return int(fields[11]) + int(fields[12])


class Listener:
    """Records ENC_POS timestamps and counters in a thread; optionally answers with commands."""

    def __init__(self, bus: can.BusABC, codec: Codec, answer: bool) -> None:
        self.bus = bus
        self.enc_id = codec.frame_id("ENC_POS")
        self.counter_byte = codec.message("ENC_POS").counter.start // 8
        self.counter_shift = codec.message("ENC_POS").counter.start % 8
        self.cmd = [codec.encoder("DRV1_CMD"), codec.encoder("DRV2_CMD")]
        self.answer = answer
        self.recording = False
        self.stamps: list[float] = []
        self.counters: list[int] = []
        self.first = threading.Event()
        self.stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop:
            msg = self.bus.recv(0.2)
            if msg is None or msg.arbitration_id != self.enc_id:
                continue
            self.first.set()
            if self.recording:
                self.stamps.append(msg.timestamp)
                self.counters.append((msg.data[self.counter_byte] >> self.counter_shift) & 15)
            if self.answer:
                for enc in self.cmd:
                    data = enc.pack(0.0, int(DriveMode.DISABLE))
                    frame = can.Message(
                        arbitration_id=enc.frame_id, data=data, is_extended_id=False
                    )
                    with contextlib.suppress(can.CanError):
                        self.bus.send(frame, timeout=0.01)


def jitter_stats(stamps: list[float], counters: list[int], period: float) -> dict[str, Any]:
    t = np.asarray(stamps)
    c = np.asarray(counters)
    if len(t) < 3:
        raise RuntimeError("fewer than 3 ENC_POS frames recorded")
    consecutive = ((c[1:] - c[:-1]) & 15) == 1
    intervals = np.diff(t)[consecutive]
    jitter = np.abs(intervals - period) * 1e6
    return {
        "frames": len(t),
        "intervals": len(intervals),
        "listener_gaps": int((~consecutive).sum()),
        "enc_period_mean_us": float(intervals.mean() * 1e6),
        "enc_period_jitter_p50_us": float(np.percentile(jitter, 50)),
        "enc_period_jitter_p99_us": float(np.percentile(jitter, 99)),
        "enc_period_jitter_max_us": float(jitter.max()),
    }


def run_once(args: argparse.Namespace, spin_us: float, period: float, codec: Codec) -> dict:
    base = tempfile.mkdtemp(prefix="dhb")
    env = {**os.environ, "DADHIL_UNIXCAN_DIR": base}
    summary_path = Path(base) / "summary.json"
    cmd = [
        sys.executable,
        "-m",
        "firmware_sim",
        "-i",
        "unixcan",
        "-c",
        CHANNEL,
        "--scenario",
        args.scenario,
        "--timing",
        "realtime",
        "--release",
        "start",
        "--spin-us",
        str(spin_us),
        "--log-level",
        "WARNING",
        "--json",
        str(summary_path),
    ]
    if args.rt_priority is not None:
        cmd += ["--rt-priority", str(args.rt_priority)]
    if args.cpu is not None:
        cmd += ["--cpu", str(args.cpu)]
    bus = can.Bus(interface="unixcan", channel=CHANNEL, base_dir=base)
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    listener = Listener(bus, codec, args.client)
    try:
        if not listener.first.wait(30):
            raise RuntimeError("the emulator sent no ENC_POS within 30 s")
        time.sleep(args.warmup)
        ticks0, wall0 = cpu_ticks(proc.pid), time.monotonic()
        listener.recording = True
        time.sleep(args.seconds)
        listener.recording = False
        ticks1, wall1 = cpu_ticks(proc.pid), time.monotonic()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        if proc.returncode != 0:
            raise RuntimeError(f"emulator exit {proc.returncode}: {err.decode()[-500:]}")
        emulator = EmulatorSummary.from_dict(json.loads(summary_path.read_text()))
    finally:
        listener.stop = True
        listener.thread.join(2)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        bus.shutdown()
        shutil.rmtree(base, ignore_errors=True)
    result = {"spin_us": spin_us, "client": args.client}
    result.update(jitter_stats(listener.stamps, listener.counters, period))
    result["cpu_fraction"] = (ticks1 - ticks0) / os.sysconf("SC_CLK_TCK") / (wall1 - wall0)
    rt = emulator.realtime
    if rt is None:
        raise RuntimeError("the emulator's summary has no realtime part")
    result["emulator_lag_p50_us"] = rt.lag.p50_us
    result["emulator_lag_p99_us"] = rt.lag.p99_us
    result["emulator_lag_max_us"] = rt.lag.max_us
    result["emulator_late_sends"] = rt.late_sends
    result["emulator_skipped_periods"] = rt.skipped_periods
    result["emulator_send_errors"] = sum(emulator.send_errors.values())
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper")
    parser.add_argument("--seconds", type=float, default=10.0, help="measured window (s)")
    parser.add_argument("--warmup", type=float, default=1.0, help="ignored start (s)")
    parser.add_argument(
        "--spin-us", type=float, nargs="+", default=[150.0], help="hybrid-wait spin margins"
    )
    parser.add_argument("--client", action="store_true", help="answer ENC_POS with commands")
    parser.add_argument(
        "--rt-priority", type=int, help="the emulator's --rt-priority (default: the emulator's)"
    )
    parser.add_argument("--cpu", type=int, help="the emulator's --cpu")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args(argv)
    codec = Codec.load()
    period = load_scenario(args.scenario).period_s
    runs = [run_once(args, spin, period, codec) for spin in args.spin_us]
    print(
        f"{'spin us':>8} {'frames':>7} {'p50 us':>7} {'p99 us':>7} {'max us':>8} "
        f"{'cpu %':>6} {'late':>5} {'skip':>5} {'gaps':>5}"
    )
    for r in runs:
        print(
            f"{r['spin_us']:8.0f} {r['frames']:7d} {r['enc_period_jitter_p50_us']:7.1f} "
            f"{r['enc_period_jitter_p99_us']:7.1f} {r['enc_period_jitter_max_us']:8.0f} "
            f"{100 * r['cpu_fraction']:6.1f} {r['emulator_late_sends']:5d} "
            f"{r['emulator_skipped_periods']:5d} {r['listener_gaps']:5d}"
        )
    if args.json is not None:
        out = {**runs[0], "runs": runs, "period_us": period * 1e6}
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
