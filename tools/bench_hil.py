"""Benchmark: the HIL loop in real time, controller and emulator as two processes.

Three runs of `dadhil hil` on a private unixcan bus, realtime timing:

1. 1 kHz for --long-s seconds (default 60): latency p50/p99 (encoder frame
   received -> both commands handed to the bus), missed cycles, jitter; once
   with the default busy-poll (100 us either side of the moment the next ENC_POS
   is due, blocking otherwise) and once with the controller spinning through the
   whole period (--spin-us 500: a core busy, at normal
   priority: under SCHED_FIFO, both nodes' default, a loop must sleep every
   period), side by side.
2. The `paper` scenario (10 s) at 1 kHz: tracking metrics beside the offline
   simulation of the same scenario, and their ratio.
3. 2 kHz for 10 s (the bus limit at 1 Mbit/s is near 3 kHz).
4. The live view's cost: 1 kHz runs of --view-s seconds with the monitor
   (``dadhil monitor`` in its own process, drawing on a pseudo-terminal, as on a
   person's screen) and with ``--quiet``, alternating, --view-pairs times.
5. The recording's cost: the same with ``--record FILE.mcap`` (the recorder
   thread in the controller's process) and without, alternating; and with
   ``--foxglove`` (the live WebSocket server, no client) and without.

Prints a table; --json writes every figure.

    python tools/bench_hil.py --json out/bench_hil.json
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import pty
import sys
import tempfile
import threading
from typing import Any

from dadhil.app.hil import HilOptions, run_hil
from dadhil.app.recording import RecordOptions
from dadhil.app.sim import simulate
from dadhil.config import load_scenario

TIMING_KEYS = (
    "cycles",
    "latency_p50_us",
    "latency_p99_us",
    "latency_max_us",
    "missed_cycles",
    "missed_fraction",
    "enc_jitter_p99_us",
    "cmd_jitter_p99_us",
    "lost_encoder_frames",
    "enc_interval_max_us",
    "enc_gaps_over_3_periods",
    "latency_from_bus_p50_us",
    "latency_from_bus_p99_us",
)
TRACK_KEYS = ("rmse_rad", "rmse_steady_rad", "settling_time_s", "recovery_time_s")


def hil(
    scenario: str,
    duration: float | None,
    rate: float | None,
    timeout_ms: float | None,
    spin_us: float | None = None,
    monitor: bool = False,
    record: RecordOptions | None = None,
) -> dict[str, Any]:
    screen = None
    if monitor:  # a terminal for the monitor to draw on, read and discarded
        master, screen = pty.openpty()
        drain = threading.Thread(target=_discard, args=(master,), daemon=True)
        drain.start()
    opts = HilOptions(
        scenario=load_scenario(scenario).with_loop(rate_hz=rate),
        duration_s=duration,
        encoder_timeout_ms=timeout_ms,
        bus_kwargs={} if spin_us is None else {"busy_poll_us": spin_us},
        spin_us=spin_us,
        # A spin through the whole period never sleeps: at normal priority only (a FIFO
        # loop must sleep every period, docs/design.md §5.4).
        rt_priority=0 if spin_us is not None and 2 * spin_us > 0.5e6 / (rate or 1000.0) else None,
        monitor=monitor,
        monitor_stderr=screen,
        record=record or RecordOptions(),
    )
    try:
        summary = run_hil(opts).summary.to_dict()
    finally:
        if screen is not None:
            os.close(screen)
    keys = (*TIMING_KEYS, *TRACK_KEYS, "cause", "record_dropped_frames", "recorded_frames")
    out = {k: summary.get(k) for k in keys}
    emu = summary.get("emulator") or {}
    out["emulator"] = {k: v for k, v in emu.items() if not isinstance(v, dict | list)}
    return out


def _discard(fd: int) -> None:
    with contextlib.suppress(OSError):
        while os.read(fd, 65536):
            pass


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--long-s", type=float, default=60.0, help="length of the 1 kHz timing run")
    ap.add_argument(
        "--encoder-timeout-ms",
        type=float,
        default=25.0,
        help="SAFE threshold; 25 ms so host stalls are counted (enc_gaps_over_3_periods), "
        "not fatal; 0: the rig default of 3 periods",
    )
    ap.add_argument("--view-s", type=float, default=20.0, help="length of each live-view run")
    ap.add_argument("--view-pairs", type=int, default=2, help="monitor/quiet pairs")
    ap.add_argument("--record-pairs", type=int, default=2, help="record/no-record pairs")
    ap.add_argument("--foxglove-pairs", type=int, default=1, help="foxglove/no-foxglove pairs")
    ap.add_argument("--json", metavar="OUT.json")
    args = ap.parse_args()
    tmo = args.encoder_timeout_ms or None

    result: dict[str, Any] = {}
    print(f"1) {args.long_s:g} s at 1 kHz ...", flush=True)
    result["long_1khz"] = hil(args.scenario, args.long_s, 1000.0, tmo)
    print(f"1b) {args.long_s:g} s at 1 kHz, controller spinning all period (--spin-us 500) ...")
    result["long_1khz_spin"] = hil(args.scenario, args.long_s, 1000.0, tmo, 500.0)
    print("2) tracking at the scenario's rate, beside the offline simulation ...", flush=True)
    run = hil(args.scenario, None, None, tmo)
    sim = simulate(load_scenario(args.scenario)).metrics
    ratio = {
        k: (run[k] / sim[k]) if run.get(k) is not None and sim.get(k) else None
        for k in ("rmse_rad", "rmse_steady_rad")
    }
    result["tracking"] = {"hil": run, "sim": {k: sim[k] for k in TRACK_KEYS}, "ratio": ratio}
    print("3) 10 s at 2 kHz ...", flush=True)
    result["fast_2khz"] = hil(args.scenario, 10.0, 2000.0, tmo)

    n, s = args.view_pairs, args.view_s
    print(f"4) the live view: {n} x ({s:g} s with, {s:g} s without)", flush=True)
    for i in range(args.view_pairs):
        result[f"view_on_{i}"] = hil(args.scenario, args.view_s, 1000.0, tmo, monitor=True)
        result[f"view_off_{i}"] = hil(args.scenario, args.view_s, 1000.0, tmo)
    view_keys = [f"view_{w}_{i}" for i in range(args.view_pairs) for w in ("on", "off")]
    print(f"5) the recording: {args.record_pairs} x ({s:g} s with, {s:g} s without)", flush=True)
    with tempfile.TemporaryDirectory(prefix="bench-hil-") as tmp:
        for i in range(args.record_pairs):
            rec = RecordOptions(path=os.path.join(tmp, f"run{i}.mcap"))
            result[f"record_on_{i}"] = hil(args.scenario, s, 1000.0, tmo, record=rec)
            result[f"record_off_{i}"] = hil(args.scenario, s, 1000.0, tmo)
            size = os.path.getsize(rec.path or "")
            result[f"record_on_{i}"]["file_bytes"] = size
            os.unlink(rec.path or "")
    for i in range(args.foxglove_pairs):
        live = RecordOptions(foxglove="127.0.0.1:0")
        result[f"foxglove_on_{i}"] = hil(args.scenario, s, 1000.0, tmo, record=live)
        result[f"foxglove_off_{i}"] = hil(args.scenario, s, 1000.0, tmo)
    pair_keys = [
        f"{kind}_{w}_{i}"
        for kind, n_pairs in (("record", args.record_pairs), ("foxglove", args.foxglove_pairs))
        for i in range(n_pairs)
        for w in ("on", "off")
    ]

    print()
    print(
        f"{'run':15s} {'cycles':>7s} {'lat p50':>8s} {'lat p99':>8s} {'missed':>8s} "
        f"{'gaps>3T':>8s} {'max gap':>8s} {'cause'}"
    )
    for key in ("long_1khz", "long_1khz_spin", "fast_2khz", *view_keys, *pair_keys):
        r = result[key]
        print(
            f"{key:15s} {r['cycles']:7d} {r['latency_p50_us']:7.0f}u {r['latency_p99_us']:7.0f}u "
            f"{100 * r['missed_fraction']:7.3f}% {r['enc_gaps_over_3_periods']:8d} "
            f"{r['enc_interval_max_us'] / 1e3:6.1f}ms {r['cause'] or ''}"
        )
    t = result["tracking"]
    print()
    print(f"{'tracking':24s} {'hil':>10s} {'sim':>10s} {'hil/sim':>8s}")
    for k in TRACK_KEYS:
        h, s = t["hil"].get(k), t["sim"].get(k)
        rt = t["ratio"].get(k)
        hs = "never" if h is None else f"{h:.6f}"
        ss = "never" if s is None else f"{s:.6f}"
        print(f"{k:24s} {hs:>10s} {ss:>10s} {'' if rt is None else f'{rt:8.3f}'}")
    # Flatten the headline figures for scripts.
    result["latency_p50_us"] = result["long_1khz"]["latency_p50_us"]
    result["latency_p99_us"] = result["long_1khz"]["latency_p99_us"]
    result["missed_fraction"] = result["long_1khz"]["missed_fraction"]
    result["rmse_rad"] = t["hil"]["rmse_rad"]
    result["rmse_steady_rad"] = t["hil"]["rmse_steady_rad"]
    for kind, n_pairs, label in (
        ("view", args.view_pairs, "live view (dadhil monitor)"),
        ("record", args.record_pairs, "--record FILE.mcap"),
        ("foxglove", args.foxglove_pairs, "--foxglove"),
    ):
        if not n_pairs:
            continue
        for w in ("on", "off"):
            runs = [result[f"{kind}_{w}_{i}"] for i in range(n_pairs)]
            result[f"{kind}_{w}_missed_fraction"] = sum(r["missed_cycles"] for r in runs) / max(
                1, sum(r["cycles"] for r in runs)
            )
            result[f"{kind}_{w}_latency_p99_us"] = max(r["latency_p99_us"] or 0.0 for r in runs)
            result[f"{kind}_{w}_latency_p50_us"] = max(r["latency_p50_us"] or 0.0 for r in runs)
        on, off = result[f"{kind}_on_latency_p99_us"], result[f"{kind}_off_latency_p99_us"]
        result[f"{kind}_p99_ratio"] = on / off if off else None
        print(
            f"{label} on: missed {100 * result[f'{kind}_on_missed_fraction']:.3f} %, "
            f"latency p50/p99 (worst run) {result[f'{kind}_on_latency_p50_us']:.0f}/{on:.0f} us; "
            f"off: {100 * result[f'{kind}_off_missed_fraction']:.3f} %, "
            f"{result[f'{kind}_off_latency_p50_us']:.0f}/{off:.0f} us"
        )
    if args.record_pairs:
        dropped = sum(
            result[f"record_on_{i}"]["record_dropped_frames"] or 0 for i in range(args.record_pairs)
        )
        result["record_dropped_frames"] = dropped
        print(f"recording: {dropped} frames dropped by the recorder's queue")
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(result, fh, indent=2)
    causes = [result[k].get("cause") for k in ("long_1khz", "long_1khz_spin", "fast_2khz")]
    failed = [c for c in (*causes, t["hil"].get("cause")) if c]
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
