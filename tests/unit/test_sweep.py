"""The sweep's serial core and analysis: rows independent of batching, exact CSV, fractions."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import pytest

from dadhil.app.sweep import (
    NOMINAL,
    SweepResult,
    SweepRow,
    auto_batch_size,
    plan_sweep,
    robustness,
    rows_csv,
    run_serial,
    worst_rows,
)
from dadhil.config import load_scenario
from dadhil.control.sweepspec import parse_spec

SHORT = """
base = "paper"
name = "short"
duration_s = 1.0
[[disturbance]]
kind = "load_step"
time_s = 0.5
torque_nm = 0.2
"""

SPEC = """
samples = 5
seed = 11
designs = ["scenario", "pid"]
[vary."plant.backlash_half_gap_rad"]
dist = "log_uniform"
relative = [0.5, 2.0]
[vary."plant.load_inertia_kg_m2"]
dist = "uniform"
relative = [0.7, 1.3]
"""


@pytest.fixture(scope="module")
def short(tmp_path_factory: pytest.TempPathFactory):
    path = tmp_path_factory.mktemp("sweep") / "short.toml"
    path.write_text(SHORT)
    return load_scenario(str(path))


@pytest.fixture(scope="module")
def plan(short):
    return plan_sweep(short, parse_spec(SPEC, "spec.toml", short))


@pytest.fixture(scope="module")
def result(plan):
    return run_serial(plan, batch_size=2)


def test_rows_do_not_depend_on_the_batching(plan, result) -> None:
    other = run_serial(plan, batch_size=5)
    assert other.rows == result.rows and other.nominal == result.nominal
    assert [(r.index, r.design) for r in result.rows] == [
        (i, d) for i in range(5) for d in ("scenario", "pid")
    ]
    # or the rows are all the same run and the comparison shows nothing
    assert len({r.metrics["rmse_steady_rad"] for r in result.rows}) == 10


def test_a_row_is_the_nominal_design_on_the_truth_plant(plan, result, short) -> None:
    from dadhil.app.sim import simulate
    from dadhil.control.controller import build_controller
    from dadhil.control.sweepspec import truth_scenario

    row = result.rows[2]  # sample 1, design "scenario"
    truth = truth_scenario(short, plan.spec, plan.samples[1])
    assert simulate(truth, build_controller(short)).metrics == row.metrics
    # the truth scenario says so itself ([design]): dadhil sim of it is the row
    assert simulate(truth).metrics == row.metrics
    # designed for the truth instead, the same plant gives another figure: the design is fixed
    import dataclasses

    assert simulate(dataclasses.replace(truth, design={})).metrics != row.metrics
    assert result.nominal["scenario"].metrics == simulate(short).metrics
    assert result.nominal["scenario"].index == NOMINAL


def test_the_csv_reads_back_exactly(result) -> None:
    table = list(csv.DictReader(io.StringIO(rows_csv(result))))
    assert len(table) == len(result.rows)
    for line, row in zip(table, result.rows, strict=True):
        assert int(line["index"]) == row.index and line["design"] == row.design
        assert float(line["plant.backlash_half_gap_rad"]) == row.values[0]
        assert float(line["rmse_steady_rad"]) == row.metrics["rmse_steady_rad"]
        assert int(line["gap_crossings_mesh1"]) == row.gap_crossings_mesh[0]
        assert float(line["saturation_s"]) == row.saturation_s


def test_a_truth_scenario_keeps_the_nominal_design_in_its_design_tables(plan) -> None:
    """Written and read back (dump_scenario, load_scenario), a run's truth scenario
    designs the controller the sweep ran: the nominal one, whatever was varied."""
    import pickle

    from dadhil.config import dump_scenario
    from dadhil.control.controller import build_controller

    truth = plan.truths["scenario"][0]
    nominal = plan.designs["scenario"]
    varied = truth.plant.load_inertia_kg_m2
    assert varied != nominal.plant.load_inertia_kg_m2  # or this checks nothing
    assert truth.design == {"plant": {k.split(".")[1]: getattr(nominal.plant, k.split(".")[1])
                                      for k in plan.spec.keys}}  # fmt: skip
    assert truth.for_design().plant == nominal.plant
    path = Path(plan.scenario.source).parent / "truth.toml"
    path.write_text(dump_scenario(truth))
    again = load_scenario(str(path))
    assert again.plant.load_inertia_kg_m2 == varied
    base = pickle.dumps(plan.controllers["scenario"])
    assert pickle.dumps(build_controller(again)) == base
    # Without the table the file would design for its own truth: a different controller.
    import dataclasses

    assert pickle.dumps(build_controller(dataclasses.replace(again, design={}))) != base


def _row(index: int, steady: float, crossings: int, values: tuple[float, float]) -> SweepRow:
    metrics = {"rmse_steady_rad": steady, "gap_crossings": crossings}
    return SweepRow(index, "scenario", 0, values, metrics, (crossings, 0), 0.0)


def test_fractions_worst_runs_and_what_breaks_it(plan) -> None:
    # 9 runs: the gap's top third fails (steady error 3x nominal, or a crossing), nothing else
    rows = [_row(i, 1.0, 0, (0.01 + 0.001 * i, 0.02)) for i in range(6)]
    rows += [_row(6, 3.0, 0, (0.03, 0.02)), _row(7, 1.5, 2, (0.031, 0.02))]
    rows += [_row(8, 2.0, 0, (0.032, 0.02))]
    result = SweepResult(
        plan,
        tuple(rows),
        {"scenario": _row(NOMINAL, 1.0, 0, (0.02, 0.02))},
        "test",
        1,
        1,
        1.0,
    )
    rb = robustness(result, "scenario")
    assert rb.within_steady == pytest.approx(8 / 9)  # 2.0 is within 2x, 3.0 is not
    assert rb.no_gap_crossing == pytest.approx(8 / 9)
    assert not rb.meets_goals
    assert rb.breakers[0].key == "plant.backlash_half_gap_rad"
    assert rb.breakers[0].fail == (0.0, 0.0, pytest.approx(2 / 3))
    # the misses first, a gap crossing before a larger steady error; then the largest error
    assert [r.index for r in worst_rows(result, "scenario", 3)] == [7, 6, 8]


def test_batches_are_about_four_a_worker_and_at_most_100_runs() -> None:
    assert auto_batch_size(800, 2) == 100
    assert auto_batch_size(400, 2) == 50
    assert auto_batch_size(10, 8) == 1
    assert auto_batch_size(100_000, 64) == 100


def test_sweep_refuses_an_output_directory_that_holds_a_sweep(tmp_path: Path, capsys) -> None:
    from dadhil.app.cli import main

    (tmp_path / "sweep.csv").write_text("old")
    code = main(["sweep", "--out", str(tmp_path), "--quiet"])
    assert code == 2
    assert "holds a sweep already" in capsys.readouterr().err
    assert (tmp_path / "sweep.csv").read_text() == "old"
