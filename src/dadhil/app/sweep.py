"""``dadhil sweep``: robustness studies on Dask, from one laptop to a cluster.

What it is for
    How a design holds up on rigs that are known only roughly. Each design of
    the spec (the scenario's controller, ``[best]``, PID) is designed once, on
    the client, for the scenario's nominal model; every sample of the spec
    (``dadhil.control.sweepspec``) is a truth plant that the same controller
    then runs on, through the offline simulation (:func:`dadhil.app.sim.simulate`).
    One row per (sample, design): the sample's values, every metric of
    ``dadhil.control.metrics``, the gap crossings of each mesh and the time the
    net command sat at its limit.

Engine
    One code path, Dask distributed: without a scheduler address a
    ``LocalCluster`` with one single-threaded worker process per core, with one
    (``tcp://HOST:8786``) the cluster of ``dask scheduler`` / ``dask worker``.
    Runs are batched (about four tasks per worker thread, at most 100 runs a
    task) so the per-task cost of the scheduler is lost in the run time. A
    worker plugin loads the numba plant step once per worker process, restarted
    ones included. A worker that dies mid-task is replaced by its nanny and its
    tasks are run again by the scheduler; rows are collected per task, so none
    is lost or counted twice. :func:`run_serial` runs the same batches in this
    process: the reference the engine is checked against.

Exactness
    A row is a function of (scenario, spec, sample index, design): the sample's
    values and seed come from its own ``SeedSequence`` and each run starts from
    a fresh copy of the designed controller, so the rows do not depend on the
    batching, the engine or the worker count. Rows are sorted by sample index.

Worst runs
    Each is written as a scenario file: the run's truth plant in its sections
    and, in ``[design.*]`` tables, the nominal values of the varied keys the
    controller was designed for (:meth:`~dadhil.config.Scenario.for_design`), so
    ``dadhil sim --scenario FILE`` re-runs it exactly, whatever was varied.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import csv
import dataclasses
import io
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from distributed import WorkerPlugin

from dadhil.app.sim import simulate
from dadhil.config import DriveConfig, PlantConfig, Scenario, dump_scenario, load_scenario
from dadhil.control.controller import build_controller
from dadhil.control.sweepspec import (
    Sample,
    SweepSpec,
    design_scenario,
    load_spec,
    nominal_value,
    percentiles,
    truth_scenario,
)
from dadhil.errors import DadhilError
from firmware_sim.plant import advance, initial_state, plant_params

NOMINAL = -1  # the index of a design's run on the nominal plant
MAX_BATCH = 100
TASKS_PER_WORKER = 4
STEADY_FACTOR = 2.0  # "within 2x the nominal steady-state error"
STEADY_GOAL = 0.95
NO_GAP_GOAL = 0.99
Progress = Callable[[int, int], None]  # (runs done, runs in all)


@dataclass(frozen=True)
class SweepRow:
    """One run: a design on one truth plant (``index`` = -1: the nominal plant).

    ``values`` follow the spec's keys; ``metrics`` is the dict of
    :func:`dadhil.control.metrics.scenario_metrics` as it computed it.
    """

    index: int
    design: str
    seed: int
    values: tuple[float, ...]
    metrics: dict[str, Any]
    gap_crossings_mesh: tuple[int, int]
    saturation_s: float


@dataclass(frozen=True)
class Batch:
    """One Dask task: runs of one design (its controller designed once, on the client)."""

    design: str
    controller: Any  # a designed Controller; every run starts from a copy of it
    samples: tuple[Sample, ...]
    truths: tuple[Scenario, ...]


def warm_up() -> None:
    """Compile (or load from numba's cache) the plant step in this process."""
    plant, drive = PlantConfig(), DriveConfig()
    advance(initial_state(plant, drive, 0.0), plant_params(plant, drive), 0.0, 0.0, 0.0, 1)


class NumbaWarmUp(WorkerPlugin):
    """Runs :func:`warm_up` once in every worker, before its first task."""

    def setup(self, worker: Any) -> None:
        warm_up()


def run_batch(batch: Batch) -> list[SweepRow]:
    """Run every sample of the batch with a fresh copy of the batch's controller."""
    rows = []
    for sample, truth in zip(batch.samples, batch.truths, strict=True):
        ctrl = copy.deepcopy(batch.controller)
        result = simulate(truth, controller=ctrl)
        u_max = ctrl.allocation.u_max
        at_limit = np.count_nonzero(np.abs(result.u) >= u_max * (1.0 - 1e-12))
        rows.append(
            SweepRow(
                index=sample.index,
                design=batch.design,
                seed=sample.seed,
                values=sample.values,
                metrics=result.metrics,
                gap_crossings_mesh=result.gap_crossings,
                saturation_s=float(at_limit * truth.period_s),
            )
        )
    return rows


@dataclass(frozen=True)
class SweepPlan:
    """Everything the engine runs, decided on the client before any run."""

    scenario: Scenario  # nominal
    spec: SweepSpec
    designs: dict[str, Scenario]  # the nominal scenario of each design
    controllers: dict[str, Any]  # designed once, for the nominal model
    samples: tuple[Sample, ...]
    truths: dict[str, tuple[Scenario, ...]]  # per design, in sample order

    @property
    def runs(self) -> int:
        return len(self.designs) * (len(self.samples) + 1)


def plan_sweep(scenario: Scenario, spec: SweepSpec) -> SweepPlan:
    """Design each controller once and build (and so validate) every truth scenario."""
    from dadhil.control.sweepspec import draw_samples

    designs = {d: design_scenario(scenario, d) for d in spec.designs}
    controllers = {d: build_controller(s) for d, s in designs.items()}
    samples = tuple(draw_samples(spec, scenario))
    truths = {
        d: tuple(truth_scenario(s, spec, sample) for sample in samples) for d, s in designs.items()
    }
    return SweepPlan(scenario, spec, designs, controllers, samples, truths)


def auto_batch_size(runs: int, workers: int) -> int:
    """About four tasks per worker thread (balances the tail), at most 100 runs a task."""
    return max(1, min(MAX_BATCH, math.ceil(runs / (TASKS_PER_WORKER * max(1, workers)))))


def make_batches(plan: SweepPlan, batch_size: int) -> list[Batch]:
    """The nominal runs first (one batch), then each design's samples in index order."""
    nominal = [
        Batch(
            d,
            plan.controllers[d],
            (Sample(NOMINAL, s.seed, _nominal_values(plan)),),
            (s,),
        )
        for d, s in plan.designs.items()
    ]
    out = list(nominal)
    for d in plan.designs:
        for lo in range(0, len(plan.samples), batch_size):
            hi = lo + batch_size
            out.append(Batch(d, plan.controllers[d], plan.samples[lo:hi], plan.truths[d][lo:hi]))
    return out


def _nominal_values(plan: SweepPlan) -> tuple[float, ...]:
    return tuple(nominal_value(plan.scenario, k) for k in plan.spec.keys)


@dataclass(frozen=True)
class SweepResult:
    plan: SweepPlan
    rows: tuple[SweepRow, ...]  # sorted by (sample index, design order)
    nominal: dict[str, SweepRow]
    engine: str  # "serial", "LocalCluster" or the scheduler address
    workers: int
    batch_size: int
    wall_s: float

    def design_rows(self, design: str) -> list[SweepRow]:
        return [r for r in self.rows if r.design == design]


def _collect(
    plan: SweepPlan, batches_rows: Sequence[list[SweepRow]]
) -> tuple[tuple[SweepRow, ...], dict[str, SweepRow]]:
    """Sorted rows and the nominal rows; every (index, design) exactly once, or an error."""
    order = {d: i for i, d in enumerate(plan.designs)}
    rows = [r for batch in batches_rows for r in batch]
    seen = {(r.index, r.design) for r in rows}
    expected = {(i, d) for d in plan.designs for i in [NOMINAL, *range(len(plan.samples))]}
    if len(rows) != len(expected) or seen != expected:
        raise DadhilError(
            f"sweep: {len(rows)} rows for {len(expected)} runs ({len(expected - seen)} missing)"
        )
    nominal = {r.design: r for r in rows if r.index == NOMINAL}
    body = sorted((r for r in rows if r.index != NOMINAL), key=lambda r: (r.index, order[r.design]))
    return tuple(body), nominal


def run_serial(
    plan: SweepPlan, batch_size: int = 25, progress: Progress | None = None
) -> SweepResult:
    """The sweep in this process, batch after batch: the engine's reference."""
    start = time.perf_counter()
    warm_up()
    done, out = 0, []
    for batch in make_batches(plan, batch_size):
        out.append(run_batch(batch))
        done += len(batch.samples)
        if progress is not None:
            progress(done, plan.runs)
    rows, nominal = _collect(plan, out)
    return SweepResult(plan, rows, nominal, "serial", 1, batch_size, time.perf_counter() - start)


def local_workers() -> int:
    """One worker per core this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


_LOCAL_CLUSTER_CONFIG = {
    "distributed.worker.profile.enabled": False,
    **({"distributed.worker.multiprocessing-method": "fork"} if sys.platform == "linux" else {}),
}


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None) -> Iterator[Engine]:
    """A Dask client: on a fresh ``LocalCluster`` (``scheduler`` None) or a running cluster.

    The LocalCluster has ``workers`` single-threaded worker processes (default:
    one per core), each with a nanny that restarts it if it dies. Every worker,
    restarted ones too, loads the numba plant step once (:class:`NumbaWarmUp`).
    """
    import dask
    from distributed import Client, LocalCluster

    with contextlib.ExitStack() as stack:
        # The scheduler of a LocalCluster runs in this process and talks at INFO.
        engine_log = logging.getLogger("distributed")
        stack.callback(engine_log.setLevel, engine_log.level)
        engine_log.setLevel(max(engine_log.getEffectiveLevel(), logging.WARNING))
        if scheduler is None:
            # Workers forked from this process start in ~0.2 s with everything imported
            # and the plant step compiled (spawned ones re-import for ~3.7 s: a tenth of
            # a 400-run study on 2 cores); the task profiler's 10 ms stack sampling costs
            # a worker ~3 % of its run time and tells a sweep nothing.
            stack.enter_context(dask.config.set(_LOCAL_CLUSTER_CONFIG))
            cluster = stack.enter_context(
                LocalCluster(
                    n_workers=workers or local_workers(),
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=":0",  # a free port: never a clash with another cluster
                )
            )
            client = stack.enter_context(Client(cluster))
            name = "LocalCluster"
        else:
            try:
                client = stack.enter_context(Client(scheduler, timeout="10s"))
            except (OSError, TimeoutError) as exc:
                raise DadhilError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
            name = scheduler
        client.register_plugin(NumbaWarmUp(), name="dadhil-numba-warm-up")
        threads = sum(w["nthreads"] for w in client.scheduler_info()["workers"].values())
        if threads == 0:
            raise DadhilError(f"{name}: the cluster has no workers")
        yield Engine(client, name, threads)


@dataclass(frozen=True)
class Engine:
    client: Any  # distributed.Client
    name: str
    threads: int

    def map_completed(
        self, func: Callable[[Any], Any], items: Sequence[Any]
    ) -> Iterator[tuple[int, Any]]:
        """``(position, func(item))`` for every item, as tasks complete (any order).

        A task lost with its worker is run again by the scheduler; each
        position is yielded exactly once.
        """
        from distributed import as_completed

        futures = self.client.map(func, items, pure=False)
        position = {f.key: i for i, f in enumerate(futures)}
        for future, value in as_completed(futures, with_results=True):
            yield position[future.key], value


def run_dask(
    plan: SweepPlan,
    scheduler: str | None = None,
    *,
    workers: int | None = None,
    batch_size: int | None = None,
    progress: Progress | None = None,
) -> SweepResult:
    """The sweep on Dask (see :func:`dask_client` for ``scheduler`` and ``workers``).

    ``batch_size``: runs per task (default :func:`auto_batch_size` of the cluster's
    worker threads, known once connected).
    """
    start = time.perf_counter()
    with dask_client(scheduler, workers) as engine:
        size = batch_size or auto_batch_size(len(plan.samples) * len(plan.designs), engine.threads)
        batches = make_batches(plan, size)
        out: list[list[SweepRow]] = [[] for _ in batches]
        done = 0
        for i, rows in engine.map_completed(run_batch, batches):
            out[i] = rows
            done += len(rows)
            if progress is not None:
                progress(done, plan.runs)
    rows_sorted, nominal = _collect(plan, out)
    wall = time.perf_counter() - start
    return SweepResult(plan, rows_sorted, nominal, engine.name, engine.threads, size, wall)


# ------------------------------------------------------------------ analysis (pure)


@dataclass(frozen=True)
class Breaker:
    """How often a design misses its goals in the low, middle and high third of a key."""

    key: str
    edges: tuple[float, float]  # the tercile edges of the sampled values
    fail: tuple[float, float, float]  # fraction of runs failing in each third

    @property
    def spread(self) -> float:
        return max(self.fail) - min(self.fail)


@dataclass(frozen=True)
class Robustness:
    design: str
    runs: int
    nominal_steady_rad: float
    within_steady: float  # fraction with rmse_steady_rad <= 2 x nominal
    no_gap_crossing: float
    breakers: tuple[Breaker, ...]  # most telling first

    @property
    def meets_goals(self) -> bool:
        return self.within_steady >= STEADY_GOAL and self.no_gap_crossing >= NO_GAP_GOAL


def _fails(row: SweepRow, limit: float) -> bool:
    return bool(row.metrics["rmse_steady_rad"] > limit or row.metrics["gap_crossings"] > 0)


def robustness(result: SweepResult, design: str) -> Robustness:
    """The study's two fractions for a design, and which keys its failures follow."""
    rows = result.design_rows(design)
    nominal = float(result.nominal[design].metrics["rmse_steady_rad"])
    limit = STEADY_FACTOR * nominal
    within = sum(r.metrics["rmse_steady_rad"] <= limit for r in rows) / len(rows)
    no_gap = sum(r.metrics["gap_crossings"] == 0 for r in rows) / len(rows)
    breakers = []
    for j, key in enumerate(result.plan.spec.keys):
        values = np.array([r.values[j] for r in rows])
        lo, hi = (float(v) for v in np.quantile(values, [1 / 3, 2 / 3]))
        thirds: list[list[bool]] = [[], [], []]
        for r, v in zip(rows, values, strict=True):
            thirds[0 if v <= lo else 2 if v > hi else 1].append(_fails(r, limit))
        fail = tuple(sum(t) / len(t) if t else 0.0 for t in thirds)
        breakers.append(Breaker(key, (lo, hi), (fail[0], fail[1], fail[2])))
    breakers.sort(key=lambda b: -b.spread)
    return Robustness(design, len(rows), nominal, within, no_gap, tuple(breakers))


def worst_rows(result: SweepResult, design: str, count: int) -> list[SweepRow]:
    """The ``count`` worst runs: those missing a goal first, most gap crossings first,
    then the largest steady-state error (ties: lower index first)."""
    limit = STEADY_FACTOR * float(result.nominal[design].metrics["rmse_steady_rad"])

    def badness(r: SweepRow) -> tuple[int, int, float, int]:
        m = r.metrics
        return (-_fails(r, limit), -int(m["gap_crossings"]), -m["rmse_steady_rad"], r.index)

    return sorted(result.design_rows(design), key=badness)[:count]


# ------------------------------------------------------------------ files


def row_columns(spec: SweepSpec, metric_keys: Sequence[str]) -> list[str]:
    return [
        "index",
        "design",
        "seed",
        *spec.keys,
        *metric_keys,
        "gap_crossings_mesh1",
        "gap_crossings_mesh2",
        "saturation_s",
    ]


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)  # exact: the row reads back bit for bit
    return str(value)


def rows_csv(result: SweepResult) -> str:
    """The rows as CSV (floats exact, ``None`` as an empty cell)."""
    metric_keys = list(result.rows[0].metrics) if result.rows else []
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(row_columns(result.plan.spec, metric_keys))
    for r in result.rows:
        writer.writerow(
            [
                _cell(v)
                for v in (
                    r.index,
                    r.design,
                    r.seed,
                    *r.values,
                    *(r.metrics[k] for k in metric_keys),
                    *r.gap_crossings_mesh,
                    r.saturation_s,
                )
            ]
        )
    return buf.getvalue()


def worst_scenario(plan: SweepPlan, row: SweepRow, rank: int) -> Scenario:
    """The truth scenario of a row, with its design's controller: what ``dadhil sim`` runs."""
    base = plan.designs[row.design]
    sample = plan.samples[row.index]
    truth = truth_scenario(base, plan.spec, sample)
    return dataclasses.replace(
        truth,
        name=f"{plan.scenario.name}-{row.design}-worst{rank}-sample{row.index}",
        description=f"dadhil sweep: worst run {rank} of design {row.design!r}, sample "
        f"{row.index} of {plan.spec.source} (seed {plan.spec.seed}) on {plan.scenario.name}",
        best={},
    )


def worst_file_text(plan: SweepPlan, row: SweepRow, rank: int) -> str:
    head = [
        f"# dadhil sweep: worst run {rank} of design {row.design}: sample {row.index}, "
        f"rmse_steady_rad {row.metrics['rmse_steady_rad']!r}, "
        f"gap_crossings {row.metrics['gap_crossings']}",
        "# Reproduce: dadhil sim --scenario THIS_FILE ([design.*]: the nominal model the",
        "# controller was designed for; the other sections: this run's truth plant)",
    ]
    return "\n".join(head) + "\n" + dump_scenario(worst_scenario(plan, row, rank))


def _fmt(value: Any, pattern: str = "{:.4g}") -> str:
    if value is None:
        return "never"
    if isinstance(value, float) and math.isnan(value):
        return "-"
    return pattern.format(value)


SUMMARY_METRICS = (
    "rmse_rad",
    "rmse_steady_rad",
    "settling_time_s",
    "recovery_time_s",
    "max_abs_error_rad",
    "gap_crossings",
    "saturation_s",
)


def _row_value(row: SweepRow, key: str) -> Any:
    return row.saturation_s if key == "saturation_s" else row.metrics.get(key)


def summary_markdown(result: SweepResult, files: dict[str, list[str]]) -> str:
    """``summary.md``: the fractions, percentiles, what breaks each design, its worst runs."""
    plan = result.plan
    spec = plan.spec
    lines = [
        f"# dadhil sweep: {plan.scenario.name}",
        "",
        f"{len(plan.samples)} samples ({spec.method}, seed {spec.seed}, spec `{spec.source}`, "
        f"copied to `spec.toml`) x {len(plan.designs)} designs. Each controller is designed "
        "once for the nominal model; only the truth plant varies.",
        f"Engine: {result.engine}, {result.workers} worker threads, {result.batch_size} runs a "
        f"task; {plan.runs} runs in {result.wall_s:.1f} s "
        f"({plan.runs / result.wall_s:.1f} runs/s).",
        "",
        "## Robustness",
        "",
        f"Goals: within {STEADY_FACTOR:g}x the nominal steady-state error (`rmse_steady_rad`) "
        f">= {STEADY_GOAL:.0%} of runs; no gap crossing >= {NO_GAP_GOAL:.0%}.",
        "",
        "| design | nominal rmse_steady_rad | within 2x nominal | no gap crossing | goals |",
        "| --- | ---: | ---: | ---: | --- |",
    ]
    studies = {d: robustness(result, d) for d in plan.designs}
    for d, rb in studies.items():
        lines.append(
            f"| {d} | {rb.nominal_steady_rad:.3g} | {rb.within_steady:.1%} | "
            f"{rb.no_gap_crossing:.1%} | {'met' if rb.meets_goals else 'missed'} |"
        )
    qs = (5, 50, 95, 100)
    for d, rb in studies.items():
        rows = result.design_rows(d)
        nominal = result.nominal[d]
        lines += [
            "",
            f"## Design {d}",
            "",
            "| metric | nominal | p5 | p50 | p95 | max | never |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for key in SUMMARY_METRICS:
            values = [_row_value(r, key) for r in rows]
            p = percentiles([float(v) for v in values if v is not None], qs)
            never = sum(v is None for v in values)
            lines.append(
                f"| {key} | {_fmt(_row_value(nominal, key))} | "
                + " | ".join(_fmt(v) for v in p)
                + f" | {never} |"
            )
        lines += [
            "",
            "What its misses follow: the fraction of runs missing a goal in the lowest, "
            "middle and highest third of each key's sampled values.",
            "",
            "| key | thirds split at | low | middle | high |",
            "| --- | --- | ---: | ---: | ---: |",
        ]
        for b in rb.breakers:
            lines.append(
                f"| {b.key} | {b.edges[0]:.4g}, {b.edges[1]:.4g} | "
                + " | ".join(f"{f:.1%}" for f in b.fail)
                + " |"
            )
        worst = worst_rows(result, d, spec.worst)
        if worst:
            lines += [
                "",
                "Worst runs (missing a goal first, then by gap crossings and rmse_steady_rad); "
                "`dadhil sim --scenario FILE` re-runs one exactly (its `[design.*]` tables "
                "hold the nominal model the controller was designed for).",
                "",
                "| rank | sample | rmse_steady_rad | gap crossings | saturated [s] | "
                + " | ".join(spec.keys)
                + " | file |",
                "| ---: | ---: | ---: | ---: | ---: | "
                + " | ".join("---:" for _ in spec.keys)
                + " | --- |",
            ]
            for rank, (r, name) in enumerate(zip(worst, files.get(d, []), strict=False), 1):
                lines.append(
                    f"| {rank} | {r.index} | {r.metrics['rmse_steady_rad']:.4g} | "
                    f"{r.metrics['gap_crossings']} | {r.saturation_s:.3g} | "
                    + " | ".join(f"{v:.4g}" for v in r.values)
                    + f" | `{name}` |"
                )
    return "\n".join(lines) + "\n"


def plot_sweep(result: SweepResult, path: Path) -> None:
    """Histograms of the main metrics and rmse_steady_rad against each varied key."""
    from matplotlib.figure import Figure

    from dadhil.app.report import save_figure

    plan = result.plan
    keys = plan.spec.keys
    panels = 3 + len(keys)
    cols = 4
    rows_n = math.ceil(panels / cols)
    fig = Figure(figsize=(4 * cols, 3.2 * rows_n), layout="constrained")
    axes = fig.subplots(rows_n, cols, squeeze=False).ravel()
    colours = ("#0072B2", "#D55E00", "#009E73")
    for c, d in zip(colours, plan.designs, strict=False):
        rows = result.design_rows(d)
        steady = np.array([r.metrics["rmse_steady_rad"] for r in rows])
        lo, hi = float(steady.min()), float(steady.max())
        bins = np.geomspace(lo, hi, 30) if lo > 0 and hi > lo else 30
        axes[0].hist(steady, bins=bins, alpha=0.6, color=c, label=d)
        axes[0].axvline(
            STEADY_FACTOR * result.nominal[d].metrics["rmse_steady_rad"], color=c, ls="--"
        )
        axes[1].hist(
            [r.metrics["gap_crossings"] for r in rows], bins=20, alpha=0.6, color=c, label=d
        )
        axes[2].hist([r.saturation_s for r in rows], bins=20, alpha=0.6, color=c, label=d)
        for j in range(len(keys)):
            axes[3 + j].scatter(
                [r.values[j] for r in rows], steady, s=6, alpha=0.6, color=c, label=d
            )
    axes[0].set(xscale="log", xlabel="rmse_steady_rad [rad] (dashed: 2x nominal)", ylabel="runs")
    axes[1].set(xlabel="gap crossings", ylabel="runs")
    axes[2].set(xlabel="net command saturated [s]", ylabel="runs")
    for j, key in enumerate(keys):
        axes[3 + j].set(xlabel=key, ylabel="rmse_steady_rad [rad]", yscale="log")
    for ax in axes[panels:]:
        ax.set_visible(False)
    axes[0].legend()
    fig.suptitle(f"dadhil sweep: {plan.scenario.name}, {len(plan.samples)} samples")
    save_figure(fig, path)


def write_outputs(result: SweepResult, out_dir: Path) -> dict[str, Path]:
    """sweep.csv, summary.md, sweep.png, spec.toml and worst/*.toml into ``out_dir``."""
    from dadhil.app.report import write_text

    plan = result.plan
    worst_dir = out_dir / "worst"
    worst_dir.mkdir(parents=True, exist_ok=True)
    files: dict[str, list[str]] = {}
    for d in plan.designs:
        for rank, row in enumerate(worst_rows(result, d, plan.spec.worst), 1):
            name = f"worst/{d}-{rank}-sample{row.index}.toml"
            write_text(out_dir / name, worst_file_text(plan, row, rank), "scenario")
            files.setdefault(d, []).append(name)
    write_text(out_dir / "sweep.csv", rows_csv(result), "CSV")
    write_text(out_dir / "spec.toml", plan.spec.text, "spec")
    write_text(out_dir / "summary.md", summary_markdown(result, files), "summary")
    plot_sweep(result, out_dir / "sweep.png")
    return {
        "csv": out_dir / "sweep.csv",
        "summary": out_dir / "summary.md",
        "plot": out_dir / "sweep.png",
    }


# ------------------------------------------------------------------ command line


def _check_out_dir(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise DadhilError(f"--out {out}: not a directory")
    if (out / "sweep.csv").exists() or (out / "worst").exists():
        raise DadhilError(
            f"--out {out}: holds a sweep already (nothing is overwritten): give a new one"
        )


def cmd_sweep(args: argparse.Namespace) -> int:
    from dadhil.app.cmdline import DelayedProgress

    out = Path(args.out)
    _check_out_dir(out)
    if args.scheduler and args.workers:
        raise DadhilError("--workers starts a LocalCluster: not with --scheduler")
    scenario = load_scenario(args.scenario)
    spec = load_spec(args.spec, scenario)
    plan = plan_sweep(scenario, spec)
    with DelayedProgress(not args.quiet, delay_s=0.0) as bar:
        result = run_dask(
            plan,
            args.scheduler,
            workers=args.workers,
            batch_size=args.batch,
            progress=lambda done, total: bar.update("sweep", done / total),
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DadhilError(f"--out {out}: cannot create it ({exc.strerror or exc})") from None
    write_outputs(result, out)
    if not args.quiet:
        for d in plan.designs:
            rb = robustness(result, d)
            verdict = "goals met" if rb.meets_goals else f"goals missed ({rb.breakers[0].key})"
            print(
                f"{d}: {rb.within_steady:.1%} within 2x nominal steady-state error "
                f"({rb.nominal_steady_rad:.3g} rad), {rb.no_gap_crossing:.1%} without a gap "
                f"crossing; {verdict}"
            )
        print(
            f"{plan.runs} runs in {result.wall_s:.1f} s on {result.engine} "
            f"({result.workers} workers); wrote {out}/summary.md, sweep.csv, sweep.png, worst/"
        )
    return 0


def add_sweep_command(subparsers: argparse._SubParsersAction) -> None:
    from dadhil.config import builtin_scenarios

    p = subparsers.add_parser(
        "sweep",
        help="robustness study: a Monte Carlo or grid of truth plants on Dask",
        description="Design each controller once for the scenario's nominal model and run it "
        "on every truth plant of the spec (load inertia, gap, stiffness, friction, drive lag, "
        "command delay, encoder noise, load steps...), on a local Dask cluster or the one at "
        "--scheduler. Writes DIR/sweep.csv (one row per run), summary.md, sweep.png and the "
        "worst runs as scenario files for dadhil sim.",
    )
    p.add_argument(
        "--scenario",
        default="paper",
        help=f"packaged scenario ({', '.join(builtin_scenarios())}) or a .toml path",
    )
    p.add_argument(
        "--spec", metavar="SWEEP.toml", help="the sweep spec (default: the packaged study)"
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created)")
    p.add_argument(
        "--scheduler",
        metavar="tcp://HOST:8786",
        help="a running Dask scheduler (dask scheduler / dask worker); default: a LocalCluster",
    )
    p.add_argument(
        "--workers",
        type=_positive_int,
        help="LocalCluster worker processes (default: one per core)",
    )
    p.add_argument(
        "--batch", type=_positive_int, help="runs per task (default: about 4 tasks a worker)"
    )
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(func=cmd_sweep)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a whole number >= 1")
    return value
