"""Benchmark: a sweep serially in this process and on a local Dask cluster, in the same run.

    python tools/bench_sweep.py [--samples 400] [--workers N] [--json OUT.json]

The sweep is ``--samples`` draws of the default spec on the 10 s ``paper``
scenario, with the scenario's design only. ``serial_runs_per_s`` counts the
runs of :func:`dadhil.app.sweep.run_serial` (this process, numba warm);
``dask_runs_per_s`` those of :func:`dadhil.app.sweep.run_dask` from the call to
the last row, the LocalCluster's start and its workers' imports included.
``efficiency`` = dask / (serial x workers). The two give the same rows, which
is checked. It prints figures; it asserts no speed.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=400)
    parser.add_argument("--workers", type=int, help="LocalCluster workers (default: one a core)")
    parser.add_argument("--scenario", default="paper")
    parser.add_argument("--json", metavar="OUT.json", help="write the figures")
    args = parser.parse_args(argv)

    import dataclasses

    from dadhil.app.sweep import local_workers, plan_sweep, run_dask, run_serial
    from dadhil.config import load_scenario
    from dadhil.control.sweepspec import load_spec

    scenario = load_scenario(args.scenario)
    spec = dataclasses.replace(
        load_spec(None, scenario), samples=args.samples, designs=("scenario",)
    )
    plan = plan_sweep(scenario, spec)
    workers = args.workers or local_workers()

    t0 = time.perf_counter()
    serial = run_serial(plan)
    serial_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    dask = run_dask(plan, workers=workers)
    dask_s = time.perf_counter() - t0
    if dask.rows != serial.rows or dask.nominal != serial.nominal:
        print("bench_sweep: the Dask rows differ from the serial rows", file=sys.stderr)
        return 1
    runs = plan.runs
    figures = {
        "scenario": scenario.name,
        "duration_s": scenario.duration_s,
        "runs": runs,
        "workers": dask.workers,
        "batch_size": dask.batch_size,
        "serial_s": serial_s,
        "dask_s": dask_s,
        "serial_runs_per_s": runs / serial_s,
        "dask_runs_per_s": runs / dask_s,
        "efficiency": (runs / dask_s) / ((runs / serial_s) * dask.workers),
        "rows_identical": True,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
    print(json.dumps(figures, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
