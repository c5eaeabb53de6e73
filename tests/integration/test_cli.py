"""The command line as a user runs it: installed console script, files, one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.integration

DADHIL = [sys.executable, "-m", "dadhil"]


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*DADHIL, *args], capture_output=True, text=True, timeout=300)


def test_sim_writes_json_and_plot(tmp_path):
    out, png = tmp_path / "r.json", tmp_path / "r.png"
    p = run(
        "sim", "--scenario", "paper", "--drive", "dual", "--observer", "luenberger",
        "--json", str(out), "--plot", str(png),
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    data = json.loads(out.read_text())
    for key in (
        "rmse_rad",
        "rmse_steady_rad",
        "settling_time_s",
        "recovery_time_s",
        "max_abs_error_rad",
        "gap_crossings",
        "realtime_factor",
    ):
        assert key in data
    assert data["rmse_rad"] <= 0.008
    assert png.stat().st_size > 10_000
    assert "RMSE" in p.stdout


def test_compare_writes_table_json_plot(tmp_path):
    p = run("compare", "--scenario", "paper", "--out", str(tmp_path / "cmp"), "--quiet")
    assert p.returncode == 0, p.stderr
    md = (tmp_path / "cmp" / "compare.md").read_text()
    for label in ("single motor, no observer", "single motor, observer", "dual drive, no observer",
                  "the paper's method", "PID", "best design", "0.18", "2.4"):  # fmt: skip
        assert label in md
    data = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    assert set(data["variants"]) == {
        "single_none", "single_observer", "dual_none", "dual_observer", "dual_pid", "best",
    }  # fmt: skip
    assert (tmp_path / "cmp" / "compare.png").stat().st_size > 10_000


def test_scenario_from_file(tmp_path):
    f = tmp_path / "wide.toml"
    f.write_text('base = "paper"\nduration_s = 1.0\n[plant]\nbacklash_half_gap_rad = 0.03\n')
    out = tmp_path / "o.json"
    p = run("sim", "--scenario", str(f), "--json", str(out), "--quiet")
    assert p.returncode == 0, p.stderr
    assert json.loads(out.read_text())["duration_s"] == 1.0


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("sim", "--scenario", "nosuch"), "unknown scenario 'nosuch'"),
        (("sim", "--drive", "triple"), "invalid choice: 'triple'"),
        (("compare",), "--out"),
        (("sim", "--scenario", "/nonexistent.toml"), "cannot read scenario file"),
    ],
)
def test_bad_input_is_one_line(args, needle):
    p = run(*args)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert needle in lines[0]


def test_bad_scenario_value_is_one_line(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('base = "paper"\n[plant]\nmesh_stiffness_nm_rad = "stiff"\n')
    p = run("sim", "--scenario", str(f))
    assert p.returncode == 2
    assert p.stderr.count("\n") == 1
    assert "mesh_stiffness_nm_rad" in p.stderr and str(f) in p.stderr


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("hil", "--duration", "-1"), "--duration -1"),
        (("hil", "--rate", "5"), "--rate 5.0: out of range"),
        (("hil", "--fault", "bogus:x=1"), "unknown kind 'bogus'"),
        (("hil", "-i", "unixcan"), "give both -i and -c"),
        (("run", "-i", "nosuchif", "-c", "x"), "cannot open CAN bus -i nosuchif -c x"),
        (("emulate", "--scenario", "nosuch"), "unknown scenario 'nosuch'"),
    ],
)
def test_bad_realtime_input_is_one_line_before_anything_starts(args, needle):
    p = run(*args, "--quiet") if args[0] != "emulate" else run(*args)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert needle in lines[0]
