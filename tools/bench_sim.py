"""Benchmark: offline simulation speed of a scenario (default: the 10 s `paper` run).

Measures the real-time factor (simulated seconds per wall second) of the
closed loop as `dadhil sim` runs it: numba-compiled plant step, float fast-path
controller. Side by side, in a subprocess with NUMBA_DISABLE_JIT=1, the same
step function interpreted by CPython, so the choice of a compiled step is
justified by a measured ratio. Prints a table; --json writes the figures.

    python tools/bench_sim.py --json out/bench_sim.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time


def measure(scenario: str, repeats: int, observer: str | None) -> dict[str, float]:
    from dadhil.app.sim import simulate
    from dadhil.config import load_scenario

    sc = load_scenario(scenario)
    if observer:
        sc = sc.with_controller(observer=observer)
    simulate(sc)  # warm-up: JIT cache load, imports
    factors = []
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = simulate(sc)
        walls.append(time.perf_counter() - t0)
        factors.append(r.realtime_factor)
    return {
        "realtime_factor": statistics.median(factors),
        "realtime_factor_min": min(factors),
        "wall_s_median": statistics.median(walls),
        "loop_wall_s_median": sc.duration_s / statistics.median(factors),
        "duration_s": sc.duration_s,
        "rmse_rad": r.metrics["rmse_rad"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--observer", choices=("luenberger", "kalman", "none"))
    ap.add_argument("--json", metavar="OUT.json")
    ap.add_argument("--no-peer", action="store_true", help="skip the interpreted-step run")
    ap.add_argument("--_child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._child:
        print(json.dumps(measure(args.scenario, args.repeats, args.observer)))
        return 0
    compiled = measure(args.scenario, args.repeats, args.observer)
    result: dict[str, object] = {"scenario": args.scenario, "compiled": compiled}
    if not args.no_peer:
        cmd = [sys.executable, __file__, "--_child", "--scenario", args.scenario, "--repeats", "1"]
        if args.observer:
            cmd += ["--observer", args.observer]
        env = {**os.environ, "NUMBA_DISABLE_JIT": "1"}
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        interpreted = json.loads(out.stdout)
        result["interpreted"] = interpreted
        result["speedup_compiled_vs_interpreted"] = (
            compiled["realtime_factor"] / interpreted["realtime_factor"]
        )
    result["realtime_factor"] = compiled["realtime_factor"]
    sim_s, rtf = compiled["duration_s"], compiled["realtime_factor"]
    print(f"scenario {args.scenario}: {sim_s:g} s simulated, median of {args.repeats}")
    print(
        f"  compiled step (numba):   {rtf:8.1f}x real time "
        f"(min {compiled['realtime_factor_min']:.1f}x, "
        f"whole call {compiled['wall_s_median']:.3f} s)"
    )
    if "interpreted" in result:
        it = result["interpreted"]
        assert isinstance(it, dict)
        print(f"  interpreted step (CPython): {it['realtime_factor']:5.1f}x real time")
        print(f"  speed-up of the compiled step: {result['speedup_compiled_vs_interpreted']:.0f}x")
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(result, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
