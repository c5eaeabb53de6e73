"""Benchmark: does ``dadhil hil`` hold its rate on this host? Missed cycles and skipped periods.

Real ``dadhil hil`` runs (``paper``, realtime timing, both nodes with their default
real-time settings) as a user starts them, one subprocess each, and per run: the
controller's missed cycles (the next ENC_POS on the bus before the commands of the
previous one went out) and the emulator's skipped periods, each as a share, the
latency p50/p99, both nodes' CPU per cycle, what scheduling they got, and the host
factor (``python -m dadhil.app.hostcal``'s, 1.0 on a fast host) before and after.
Cases: ``1k30`` (1 kHz for 30 s), ``2k10`` (2 kHz for 10 s), ``1k10`` (1 kHz for
10 s, for a run under ``tools/slow-host.sh``).

    python tools/bench_hold.py --case 1k30 --case 2k10 --json out/bench_hold.json
    tools/slow-host.sh --factor 4 python tools/bench_hold.py --case 1k10
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from benchlib import write_json

CASES = {"1k30": (1000.0, 30.0), "2k10": (2000.0, 10.0), "1k10": (1000.0, 10.0)}


def host_factor() -> float:
    out = subprocess.run(
        [sys.executable, "-m", "dadhil.app.hostcal", "--json"],
        capture_output=True,
        text=True,
        check=True,
    )
    return float(json.loads(out.stdout)["host_factor"])


def one_case(rate_hz: float, duration_s: float) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "hil.json"
        cmd = [sys.executable, "-m", "dadhil", "hil", "--rate", f"{rate_hz:g}"]
        cmd += ["--duration", f"{duration_s:g}", "--quiet", "--json", str(path)]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if not path.exists():
            raise SystemExit(f"bench_hold: dadhil hil wrote no summary: {done.stderr.strip()}")
        s = json.loads(path.read_text())
    emu = s.get("emulator") or {}
    periods = round(duration_s * rate_hz)
    skipped = (emu.get("realtime") or {}).get("skipped_periods")
    return {
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "phase": s["phase"],
        "cause": s.get("cause"),
        "cycles": s["cycles"],
        "missed_cycles": s.get("missed_cycles"),
        "missed_fraction": s.get("missed_fraction"),
        "emulator_skipped_periods": skipped,
        "emulator_skipped_fraction": None if skipped is None else skipped / periods,
        "latency_p50_us": s.get("latency_p50_us"),
        "latency_p99_us": s.get("latency_p99_us"),
        "controller_cpu_per_cycle_us": s.get("cpu_per_cycle_us"),
        "emulator_cpu_per_period_us": emu.get("cpu_per_period_us"),
        "kernel_cycles": s.get("kernel_cycles"),
        "scheduling": (s.get("scheduling") or {}).get("policy"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--case", action="append", choices=sorted(CASES))
    parser.add_argument("--json", metavar="OUT.json")
    args = parser.parse_args()
    cases = args.case or ["1k30", "2k10"]
    report: dict[str, Any] = {"host_factor_before": host_factor(), "cases": {}}
    for name in cases:
        got = one_case(*CASES[name])
        report["cases"][name] = got
        skipped = got["emulator_skipped_fraction"]
        print(
            f"{name}: {got['phase']}, {got['cycles']} cycles, missed "
            f"{got['missed_cycles']} ({100 * (got['missed_fraction'] or 0):.3f} %), emulator "
            f"skipped {got['emulator_skipped_periods']} "
            f"({'-' if skipped is None else f'{100 * skipped:.3f}'} %), latency p50/p99 "
            f"{got['latency_p50_us']:.0f}/{got['latency_p99_us']:.0f} us, CPU per cycle "
            f"controller {got['controller_cpu_per_cycle_us']:.0f} us, emulator "
            f"{got['emulator_cpu_per_period_us']:.0f} us, {got['scheduling']}"
        )
    report["host_factor_after"] = host_factor()
    print(
        f"host factor {report['host_factor_before']:.2f}x before, "
        f"{report['host_factor_after']:.2f}x after (1.0 on a fast host)"
    )
    write_json(args.json, report)


if __name__ == "__main__":
    main()
