"""Sweeps and batch re-runs on a real Dask cluster: exact, complete, reproducible.

A LocalCluster of worker processes (each with its nanny) gives the serial
rows bit for bit; a worker killed with SIGKILL mid-sweep costs no row and
duplicates none; a worst run's scenario file gives its row again in
``dadhil sim``; ``dadhil rerun A B`` tabulates each log as ``dadhil rerun A``.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from distributed import Client, LocalCluster

from dadhil.app.sweep import plan_sweep, run_dask, run_serial
from dadhil.config import load_scenario
from dadhil.control.sweepspec import parse_spec

pytestmark = pytest.mark.integration

DADHIL = [sys.executable, "-m", "dadhil"]

SHORT = """
base = "paper"
name = "short"
duration_s = 1.5
[[disturbance]]
kind = "load_step"
time_s = 0.75
torque_nm = 0.2
"""

# Keys the design reads (inertia, command delay) and keys it does not: a worst run's
# file is reproduced exactly by dadhil sim either way (its [design.*] tables).
SPEC = """
samples = 12
seed = 5
designs = ["scenario", "best"]
worst = 2
[vary."plant.load_inertia_kg_m2"]
dist = "uniform"
relative = [0.7, 1.3]
[vary."loop.command_delay_s"]
dist = "uniform"
relative = [0.5, 1.0]
[vary."plant.backlash_half_gap_rad"]
dist = "log_uniform"
relative = [0.5, 2.0]
[vary."plant.mesh_stiffness_nm_rad"]
dist = "log_uniform"
relative = [0.25, 1.0]
[vary."drive.current_lag_s"]
dist = "uniform"
relative = [0.5, 2.0]
[vary."encoder.noise_rad"]
dist = "uniform"
absolute = [0.0, 0.0003]
[vary."disturbance[0].torque_nm"]
dist = "normal"
relative_sd = 0.25
"""


def dadhil(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*DADHIL, *args], capture_output=True, text=True, timeout=timeout, check=False
    )


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("sweep")
    (tmp / "short.toml").write_text(SHORT)
    (tmp / "spec.toml").write_text(SPEC)
    return tmp / "short.toml", tmp / "spec.toml"


@pytest.fixture(scope="module")
def plan(files):
    scenario = load_scenario(str(files[0]))
    return plan_sweep(scenario, parse_spec(files[1].read_text(), str(files[1]), scenario))


@pytest.fixture(scope="module")
def serial(plan):
    return run_serial(plan)


@pytest.fixture(scope="module")
def cluster():
    with (
        LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
        ) as cluster,
        Client(cluster) as spy,
    ):
        yield cluster, spy


def test_dask_gives_the_serial_rows_whatever_the_batching(plan, serial, cluster) -> None:
    address = cluster[0].scheduler_address
    for batch in (1, 5):
        result = run_dask(plan, address, batch_size=batch)
        assert result.workers == 2 and result.batch_size == batch
        assert result.rows == serial.rows
        assert result.nominal == serial.nominal
    assert len({r.metrics["rmse_steady_rad"] for r in serial.rows}) == len(serial.rows)


def test_a_worker_killed_mid_sweep_loses_no_row_and_doubles_none(plan, serial, cluster) -> None:
    cluster_, spy = cluster
    killed: list[tuple[str, int, int]] = []  # (worker, pid, tasks it held)

    def kill_a_busy_worker(done: int, total: int) -> None:
        if killed or done >= total:
            return
        pids = spy.run(os.getpid)
        busy = {w: keys for w, keys in spy.processing().items() if keys}
        worker = next(iter(busy))
        os.kill(pids[worker], signal.SIGKILL)
        killed.append((worker, pids[worker], len(busy[worker])))

    result = run_dask(plan, cluster_.scheduler_address, batch_size=1, progress=kill_a_busy_worker)
    assert killed and killed[0][2] >= 1  # a worker holding a task died before it finished
    with pytest.raises(ProcessLookupError):
        os.kill(killed[0][1], 0)
    keys = [(r.index, r.design) for r in result.rows]
    assert len(keys) == len(set(keys)) == len(plan.samples) * len(plan.designs)
    assert result.rows == serial.rows and result.nominal == serial.nominal


def test_dadhil_sweep_writes_results_and_worst_runs_dadhil_sim_reproduces(
    files, serial, tmp_path: Path
) -> None:
    scenario, spec = files
    out = tmp_path / "out"
    res = dadhil(
        "sweep", "--scenario", str(scenario), "--spec", str(spec), "--out", str(out),
        "--workers", "2",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "within 2x nominal steady-state error" in res.stdout
    for name in ("sweep.csv", "summary.md", "sweep.png", "spec.toml"):
        assert (out / name).stat().st_size > 0, name
    table = list(csv.DictReader((out / "sweep.csv").open()))
    assert [(int(r["index"]), r["design"]) for r in table] == [
        (r.index, r.design) for r in serial.rows
    ]
    assert [float(r["rmse_steady_rad"]) for r in table] == [
        r.metrics["rmse_steady_rad"] for r in serial.rows
    ]
    summary = (out / "summary.md").read_text()
    assert "| scenario |" in summary and "| best |" in summary
    worst = sorted((out / "worst").glob("*.toml"))
    assert len(worst) == 4  # 2 per design
    for path in (worst[0], worst[-1]):  # one of each design
        design, _, sample = path.stem.split("-")
        row = next(
            r
            for r in table
            if r["design"] == design and r["index"] == sample.removeprefix("sample")
        )
        sim_json = tmp_path / f"{path.stem}.json"
        res = dadhil("sim", "--scenario", str(path), "--json", str(sim_json), "--quiet")
        assert res.returncode == 0, res.stderr
        metrics = json.loads(sim_json.read_text())
        for key in ("rmse_rad", "rmse_steady_rad", "max_abs_error_rad"):
            assert metrics[key] == float(row[key]), key
        assert metrics["gap_crossings"] == int(row["gap_crossings"])
        assert metrics["gap_crossings_per_mesh"] == [
            int(row["gap_crossings_mesh1"]),
            int(row["gap_crossings_mesh2"]),
        ]


def test_dadhil_rerun_of_several_logs_tabulates_each(tmp_path: Path) -> None:
    a = tmp_path / "a.mcap"
    res = dadhil("hil", "--quiet", "--timing", "lockstep", "--duration", "1.0", "--record", str(a))
    assert res.returncode == 0, res.stderr
    b = tmp_path / "b.mcap"
    shutil.copy(a, b)
    single = tmp_path / "single.json"
    assert dadhil("rerun", str(a), "--json", str(single), "--quiet").returncode == 0
    out = tmp_path / "batch.json"
    res = dadhil("rerun", str(a), str(b), "--workers", "2", "--json", str(out))
    assert res.returncode == 0, res.stderr
    rows = json.loads(out.read_text())
    want = json.loads(single.read_text())
    assert [r["file"] for r in rows] == [str(a), str(b)]
    for row in rows:
        assert row["error"] is None and row["max_torque_diff"] == 0.0
        assert row["cycles_compared"] == want["cycles_compared"] > 500
        assert row["metrics"]["rmse_rad"] > 0
    assert rows[0]["metrics"] == rows[1]["metrics"]
    assert "max |dtau|" in res.stdout
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    res = dadhil("rerun", str(a), str(bad), "--workers", "1")
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and "1 of 2 logs could not be re-run" in res.stderr
    assert str(bad) in res.stderr
