"""``dadhil report FILE.mcap``: a recorded run's figures and summary, and the Foxglove layout.

The recordings are written as ``dadhil hil --record`` writes them
(:class:`~dadhil.bus.mcaplog.McapWriter`, the recorder's schemas, the ``dadhil``
metadata record, the ``scenario.toml`` attachment), with the cycles of an
offline simulation, so the figures are realistic and the expected metrics are
known: ``scenario_metrics`` of the same readings, computed here directly. The
summary's tables are parsed by markdown-it, the PNGs checked by their header.
The command-line test starts a real process (marked ``integration``).
"""

from __future__ import annotations

import json
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from markdown_it import MarkdownIt

from dadhil.app import logreport
from dadhil.app.logreport import FIGURES, main, read_recording, write_report
from dadhil.app.sim import SimResult, simulate
from dadhil.bus.mcaplog import McapWriter
from dadhil.config import Scenario, dump_scenario, load_scenario
from dadhil.control.metrics import rmse, scenario_metrics
from dadhil.node.recorder import CONTROLLER_SCHEMA, CONTROLLER_TOPIC, EVENTS_SCHEMA, EVENTS_TOPIC
from dadhil.protocol.encoder import counts_to_rad, quantize

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
LAYOUT = Path(__file__).resolve().parents[2] / "docs" / "foxglove-layout.json"
START_NS = 1_700_000_000_000_000_000
PREDICTED_EVERY = 41  # every 41st cycle has no reading (a lost ENC_POS)
HAT_LAG = 5  # theta_hat is theta 5 cycles late: a field the report must not take for theta
SAFE_CAUSE = "encoder: no valid ENC_POS for 3.0 ms"
FRAME_BITS_8 = 135  # an 8-byte base frame, worst-case stuffing, IFS included


def _frame(wall: float, frame_id: int, rx: bool) -> can.Message:
    return can.Message(
        timestamp=wall, arbitration_id=frame_id, is_extended_id=False, data=bytes(8),
        is_rx=rx, channel="bench0",
    )  # fmt: skip


def write_recording(
    path: Path,
    scenario: Scenario,
    result: SimResult,
    *,
    cycles: int | None = None,
    safe: bool = False,
    attach: bool = True,
) -> dict[str, np.ndarray]:
    """``result``'s first ``cycles`` cycles as a controller recording; the arrays written."""
    n = result.t.size if cycles is None else cycles
    cpr = scenario.encoder.counts_per_rev
    period = scenario.period_s
    latency = 60.0 + np.random.default_rng(7).gamma(2.0, 15.0, n)
    counts = np.array([quantize(float(th), cpr) for th in result.theta[:n]])
    theta = np.array([counts_to_rad(int(c), cpr) for c in counts])
    predicted = np.arange(n) % PREDICTED_EVERY == PREDICTED_EVERY - 1
    theta_hat = np.concatenate([np.full(HAT_LAG, result.theta[0]), result.theta[: n - HAT_LAG]])
    writer = McapWriter(str(path), decode=False)
    writer.write_metadata("dadhil", {"scenario": scenario.name, "git": "0123abc"})
    if attach:
        writer.attach("scenario.toml", "application/toml", dump_scenario(scenario).encode())

    def event(ns: int, old: str, new: str, cause: str | None = None) -> None:
        record = {"old": old, "new": new, "cause": cause}
        writer.write_json(EVENTS_TOPIC, EVENTS_SCHEMA["title"], EVENTS_SCHEMA, record, ns)

    event(START_NS - 300_000_000, "INIT", "READY")
    event(START_NS - 1000, "READY", "RUNNING")
    for k in range(n):
        wall = START_NS / 1e9 + k * period
        done = wall + latency[k] * 1e-6
        writer.on_message_received(_frame(wall, 0x181, rx=True))
        writer.on_message_received(_frame(done, 0x101, rx=False))
        writer.on_message_received(_frame(done, 0x102, rx=False))
        r = float(result.reference[k])
        th = None if predicted[k] else float(theta[k])
        record: dict[str, Any] = {
            "k": k,
            "t": k * period,
            "counts": None if th is None else int(counts[k]),
            "theta": th,
            "r": r,
            "e": None if th is None else th - r,
            "theta_hat": float(theta_hat[k]),
            "omega_hat": 0.0,
            "disturbance": float(result.disturbance[k]),
            "u": float(result.u[k]),
            "tau1": float(result.tau1[k]),
            "tau2": float(result.tau2[k]),
            "latency_us": float(latency[k]),
            "phase": "RUNNING",
        }
        ns = START_NS + round(k * period * 1e9 + latency[k] * 1e3)
        writer.write_json(
            CONTROLLER_TOPIC, CONTROLLER_SCHEMA["title"], CONTROLLER_SCHEMA, record, ns
        )
    if safe:
        event(START_NS + round(n * period * 1e9), "RUNNING", "SAFE", SAFE_CAUSE)
    writer.stop()
    valid = ~predicted
    return {
        "t": result.t[:n][valid],
        "e": theta[valid] - result.reference[:n][valid],
        "e_hat": theta_hat[valid] - result.reference[:n][valid],
        "latency_us": latency,
    }


def _tables(text: str) -> dict[str, str]:
    """Every two-column table row of ``text`` as {first cell: second cell} (markdown-it)."""
    tokens = MarkdownIt("commonmark").enable("table").parse(text)
    cells: list[str] = []
    rows: dict[str, str] = {}
    inside = False
    for tok in tokens:
        if tok.type in ("td_open", "th_open"):
            inside = True
        elif tok.type in ("td_close", "th_close"):
            inside = False
        elif tok.type == "inline" and inside:
            cells.append(tok.content)
        elif tok.type == "tr_close":
            if len(cells) == 2:
                rows[cells[0]] = cells[1]
            cells = []
    return rows


def _check_png(path: Path) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, path
    assert data[12:16] == b"IHDR", path
    width, height = struct.unpack(">II", data[16:24])
    assert width >= 600 and height >= 200, (path, width, height)
    assert len(data) > 10_000, path  # a figure with data, not an empty canvas


@pytest.fixture(scope="module")
def step_run() -> tuple[Scenario, SimResult]:
    scenario = load_scenario("step")
    return scenario, simulate(scenario)


@pytest.fixture(scope="module")
def full_report(
    step_run: tuple[Scenario, SimResult], tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, Path, dict[str, np.ndarray]]:
    scenario, result = step_run
    tmp = tmp_path_factory.mktemp("full")
    path = tmp / "run.mcap"
    written = write_recording(path, scenario, result)
    out = tmp / "nested" / "report"
    assert main([str(path), "--out", str(out), "--quiet"]) == 0
    return path, out, written


# ------------------------------------------------------------------ figures and summary


def test_every_figure_is_a_png(full_report: tuple[Path, Path, Any]) -> None:
    _, out, _ = full_report
    assert len(FIGURES) == 6
    for name in FIGURES:
        _check_png(out / f"{name}.png")


def test_summary_metrics_are_scenario_metrics_of_the_readings(
    step_run: tuple[Scenario, SimResult], full_report: tuple[Path, Path, dict[str, np.ndarray]]
) -> None:
    scenario, result = step_run
    _, out, written = full_report
    expected = scenario_metrics(scenario, written["t"], written["e"])
    decoy = rmse(written["e_hat"])  # what reading theta_hat instead of theta would give
    assert abs(decoy - expected["rmse_rad"]) > 1e-3, "or this test checks nothing"
    # The readings are the simulation's angle to one encoder count: the same run.
    assert expected["rmse_rad"] == pytest.approx(result.metrics["rmse_rad"], rel=1e-2)

    facts = json.loads((out / "summary.json").read_text())
    for key in ("rmse_rad", "rmse_steady_rad", "max_abs_error_rad", "band_rad"):
        assert facts["metrics"][key] == pytest.approx(expected[key], rel=1e-12, abs=1e-15), key
    for key in ("settling_time_s", "recovery_time_s", "load_steps"):
        assert facts["metrics"][key] == expected[key], key
    assert facts["metrics"]["load_steps"] == 1, "or the recovery check checks nothing"

    rows = _tables((out / "summary.md").read_text())
    assert float(rows["RMSE [rad]"]) == pytest.approx(expected["rmse_rad"], abs=6e-6)
    assert float(rows["max |e| [rad]"]) == pytest.approx(expected["max_abs_error_rad"], abs=6e-5)
    assert rows["scenario"] == "`step`"  # inline content: the code span as written
    assert rows["ended in SAFE"] == "no"


def test_summary_facts(full_report: tuple[Path, Path, dict[str, np.ndarray]]) -> None:
    _, out, written = full_report
    facts = json.loads((out / "summary.json").read_text())
    n = written["latency_us"].size
    assert facts["cycles"] == n
    assert facts["predicted_cycles"] == n // PREDICTED_EVERY
    assert facts["duration_s"] == pytest.approx(5.0)
    assert facts["latency_p50_us"] == pytest.approx(np.percentile(written["latency_us"], 50))
    assert facts["latency_p99_us"] == pytest.approx(np.percentile(written["latency_us"], 99))
    assert facts["frames"] == {"bench0": 3 * n}
    # 3 frames of 135 bits per 1 ms cycle at 1 Mbit/s: 40.5 % (a window may catch one more).
    assert facts["peak_bus_load"] == pytest.approx(3 * FRAME_BITS_8 * 1e-6 / 1e-3, abs=0.003)
    assert [(e["old"], e["new"]) for e in facts["phase_changes"]] == [
        ("INIT", "READY"),
        ("READY", "RUNNING"),
    ]
    assert facts["phase_changes"][0]["t"] == pytest.approx(-0.3, abs=1e-3)
    assert facts["metadata"]["git"] == "0123abc"


def test_bitrate_option_scales_the_bus_load(
    full_report: tuple[Path, Path, dict[str, np.ndarray]],
) -> None:
    path, _, _ = full_report
    default = read_recording(path)
    slower = read_recording(path, bitrate=500_000)
    assert default.bitrate == 1_000_000
    assert slower.bus[0].load.max() == pytest.approx(2 * default.bus[0].load.max())


def test_a_run_that_ended_in_safe(step_run: tuple[Scenario, SimResult], tmp_path: Path) -> None:
    scenario, result = step_run
    cycles = 4000  # cut at 4 s: the load step at 3 s is inside, the scenario's end is not
    path = tmp_path / "safe.mcap"
    written = write_recording(path, scenario, result, cycles=cycles, safe=True)
    rec = read_recording(path)
    assert rec.safe_cause == SAFE_CAUSE
    assert rec.end_s == pytest.approx(4.0)
    files = write_report(rec, tmp_path / "out")
    assert {p.name for p in files} >= {f"{name}.png" for name in FIGURES} | {"summary.md"}
    rows = _tables((tmp_path / "out" / "summary.md").read_text())
    assert rows["ended in SAFE"] == SAFE_CAUSE
    expected = scenario_metrics(scenario, written["t"], written["e"], until_s=4.0)
    facts = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert facts["metrics"]["rmse_rad"] == pytest.approx(expected["rmse_rad"], rel=1e-12)
    assert facts["duration_s"] == pytest.approx(4.0)


def test_load_torque_estimate_follows_the_load_step(step_run: tuple[Scenario, SimResult]) -> None:
    """The observer's d, turned into N m, sees the 0.15 N m step (what the figure draws)."""
    scenario, result = step_run
    est = logreport.load_torque_estimate(scenario, result.theta, result.disturbance)
    before = est[(result.t > 2.5) & (result.t < 3.0)].mean()
    after = est[(result.t > 4.0) & (result.t < 5.0)].mean()
    step = scenario.disturbances[0].torque_nm
    assert step > 0.1, "or this test checks nothing"
    assert after - before == pytest.approx(step, rel=0.1)


def test_scenario_from_metadata_without_attachment(
    step_run: tuple[Scenario, SimResult], tmp_path: Path
) -> None:
    scenario, result = step_run
    path = tmp_path / "noattach.mcap"
    write_recording(path, scenario, result, cycles=500, attach=False)
    rec = read_recording(path)
    assert rec.scenario.name == "step"
    assert rec.scenario_note is not None and "may differ" in rec.scenario_note


# ------------------------------------------------------------------ bad input


def _one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str], *words: str) -> str:
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("dadhil: error: "), lines[0]
    for word in words:
        assert word in lines[0], lines[0]
    assert captured.out == ""
    return lines[0]


def test_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _one_line_error(capsys, [str(tmp_path / "nope.mcap"), "--out", str(tmp_path)], "nope.mcap")


def test_garbage_and_empty_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an MCAP file at all\n" * 10)
    _one_line_error(capsys, [str(junk), "--out", str(tmp_path / "o")], "not an MCAP file")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    _one_line_error(capsys, [str(empty), "--out", str(tmp_path / "o")], "empty")
    assert not (tmp_path / "o").exists()


def test_truncated_file(
    full_report: tuple[Path, Path, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, _, _ = full_report
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    _one_line_error(capsys, [str(cut), "--out", str(tmp_path / "o")], "dadhil log recover")


def test_bus_only_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bus.mcap"
    writer = McapWriter(str(path), decode=False)
    for k in range(10):
        writer.on_message_received(_frame(START_NS / 1e9 + k * 1e-3, 0x181, rx=True))
    writer.stop()
    _one_line_error(
        capsys, [str(path), "--out", str(tmp_path / "o")], "bus-only", "--record", "log info"
    )


def test_garbage_controller_record(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.mcap"
    writer = McapWriter(str(path), decode=False)
    writer.attach(
        "scenario.toml", "application/toml", dump_scenario(load_scenario("step")).encode()
    )
    writer.write_json(CONTROLLER_TOPIC, "dadhil.ControllerCycle", {}, {"k": 0, "theta": "x"}, 1)
    writer.stop()
    _one_line_error(capsys, [str(path), "--out", str(tmp_path / "o")], "record 0", "theta")


def test_out_is_a_file(
    full_report: tuple[Path, Path, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, _, _ = full_report
    target = tmp_path / "file"
    target.write_text("x")
    _one_line_error(capsys, [str(path), "--out", str(target)], "not a directory")


@pytest.mark.integration
def test_command_line_process(full_report: tuple[Path, Path, Any], tmp_path: Path) -> None:
    path, _, _ = full_report
    out = tmp_path / "cli"
    ok = subprocess.run(
        [sys.executable, "-m", "dadhil.app.logreport", str(path), "--out", str(out)],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert ok.returncode == 0, ok.stderr
    assert "scenario step" in ok.stdout and "RMSE" in ok.stdout
    assert all((out / f"{name}.png").is_file() for name in FIGURES)
    bad = subprocess.run(
        [sys.executable, "-m", "dadhil.app.logreport", str(tmp_path / "x.mcap"), "--out", str(out)],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert bad.returncode == 2
    assert len(bad.stderr.splitlines()) == 1 and bad.stderr.startswith("dadhil: error: ")


# ------------------------------------------------------------------ Foxglove layout


def _message_paths(node: Any) -> list[str]:
    """Every message path (``/topic.field``) named anywhere in a layout's panel configs."""
    found: list[str] = []
    if isinstance(node, dict):
        for key, value in node.items():
            if key in ("value", "topicPath") and isinstance(value, str) and value.startswith("/"):
                found.append(value)
            else:
                found += _message_paths(value)
    elif isinstance(node, list):
        for item in node:
            found += _message_paths(item)
    return found


def _panel_ids(node: Any) -> list[str]:
    if isinstance(node, str):
        return [node]
    if isinstance(node, dict):
        return _panel_ids(node["first"]) + _panel_ids(node["second"])
    raise AssertionError(f"not a mosaic node: {node!r}")


def test_foxglove_layout_names_only_recorded_fields() -> None:
    layout = json.loads(LAYOUT.read_text(encoding="utf-8"))
    fields = {
        CONTROLLER_TOPIC: set(CONTROLLER_SCHEMA["properties"]),
        EVENTS_TOPIC: set(EVENTS_SCHEMA["properties"]),
    }
    paths = _message_paths(layout["configById"])
    wanted = {"theta", "r", "e", "disturbance", "tau1", "tau2", "latency_us"}
    plotted = {p.split(".", 1)[1] for p in paths if p.startswith(CONTROLLER_TOPIC + ".")}
    assert plotted >= wanted, wanted - plotted
    assert any(p.startswith(EVENTS_TOPIC) for p in paths)
    for path in paths:
        topic, _, field = path.partition(".")
        assert topic in fields, path
        if field:  # a bare topic (Raw Messages) names no field
            assert field.split(".")[0].split("[")[0] in fields[topic], path
    ids = _panel_ids(layout["layout"])
    assert sorted(ids) == sorted(layout["configById"]), "every panel placed, none missing"
    assert any(i.startswith("Plot!") for i in ids)
