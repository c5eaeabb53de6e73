"""The emulator's command line (firmware_sim.__main__) in-process: options and one-line errors."""

from __future__ import annotations

import json

import pytest

from dadhil.config import load_scenario
from dadhil.options import bus_kwargs
from firmware_sim.__main__ import build_parser, main, resolve_drives
from firmware_sim.summary import EmulatorSummary


def test_parser_follows_python_can_bus_conventions():
    args = build_parser().parse_args(
        ["-i", "socketcan", "-c", "vcan0", "-b", "500000", "--timing", "lockstep"]
    )
    assert (args.interface, args.channel, args.bitrate) == ("socketcan", "vcan0", 500000)
    assert args.timing == "lockstep"
    assert args.scenario == "paper" and args.duration is None
    assert (args.rt_priority, args.cpu, args.json, args.bus_kwargs) == (None, None, None, [])
    # The drive options left out are the scenario's (read at start).
    assert (args.profile, args.odrive_nodes, args.release) == (None, None, None)
    paper = load_scenario("paper")
    drives = resolve_drives(args, paper.drive)
    assert (drives.profile, drives.odrive_nodes, drives.release) == ("dadhil", (1, 2), "running")
    rig = paper.with_drive(profile="odrive", odrive_node1=4, odrive_node2=6)
    drives = resolve_drives(args, rig.drive)
    assert (drives.profile, drives.odrive_nodes, drives.release) == ("odrive", (4, 6), "armed")
    given = build_parser().parse_args(["--profile", "dadhil", "--release", "start"])
    drives = resolve_drives(given, rig.drive)
    assert (drives.profile, drives.odrive_nodes, drives.release) == ("dadhil", (4, 6), "start")


def test_bus_kwargs_take_several_values_as_python_can_does_and_cast_them():
    args = build_parser().parse_args(
        ["--bus-kwargs", "fd=True", "receive_own_messages=0", "--bus-kwargs", "app_name=x1"]
    )
    assert args.bus_kwargs == ["fd=True", "receive_own_messages=0", "app_name=x1"]
    assert bus_kwargs(args.bus_kwargs) == {"fd": True, "receive_own_messages": 0, "app_name": "x1"}


def test_parser_collects_faults_and_prog_name():
    parser = build_parser("dadhil emulate")
    args = parser.parse_args(["--fault", "bus_silence", "--fault", "drop:message=ENC_POS"])
    assert args.fault == ["bus_silence", "drop:message=ENC_POS"]
    assert parser.prog == "dadhil emulate"


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--timing", "fast"], "invalid choice: 'fast'"),
        (["--duration", "soon"], "--duration: 'soon': expected a number"),
        (["--scenario", "nope"], "unknown scenario 'nope'"),
        (["--duration", "-1"], "--duration: -1: out of range"),
        (["--fault", "drop:message=NOPE"], "'NOPE' is not in the CAN database"),
        (["--fault", "drive_fault:fault=CLAMP"], "not a DriveFault bit"),
        (["--fault", "warp:value=1"], "unknown kind 'warp'"),
        (["--seed", "-3"], "--seed: -3: out of range"),
        (["--spin-us", "5000"], "--spin-us"),
        (["--preload", "2"], "--preload 2.0"),
        (["-i", "nosuchbus", "-c", "x"], "CAN bus -i nosuchbus -c x: Unknown interface"),
        (["-i", "unixcan", "-c", "../escape"], "invalid unixcan channel name"),
        (["--bus-kwargs", "fd"], "--bus-kwargs 'fd': expected KEY=VALUE"),
        (["--bus-kwargs", "=1"], "--bus-kwargs '=1': expected KEY=VALUE"),
        (["--bus-kwargs", "two words=1"], "--bus-kwargs 'two words=1': expected KEY=VALUE"),
        (["--bus-kwargs"], "--bus-kwargs: expected at least one argument"),
        (["--cpu", "-1"], "--cpu: -1: out of range, allowed [0, 4095]"),
        (["--rt-priority", "100"], "--rt-priority: 100: out of range, allowed [0, 99]"),
        (["--summary-json", "x.json"], "unrecognized arguments: --summary-json"),
    ],
)
def test_bad_input_is_one_line_on_stderr_and_exit_2(argv, needle, capsys):
    with pytest.raises(SystemExit) as info:
        raise SystemExit(main(argv))
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert needle in err
    assert err.startswith("python -m firmware_sim: error: ")


def test_no_interface_at_all_says_how_to_name_one(monkeypatch, tmp_path, capsys):
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.canrc or ~/can.conf
    monkeypatch.chdir(tmp_path)  # no ./can.ini
    assert main([]) == 2
    err = capsys.readouterr().err
    assert "no CAN interface: give -i INTERFACE -c CHANNEL" in err


def run_briefly(tmp_path, channel: str, *extra: str) -> tuple[int, EmulatorSummary]:
    """0.05 s of realtime on a virtual bus, the summary read back from ``--json``."""
    out = tmp_path / f"{channel}.json"
    argv = ["-i", "virtual", "-c", channel, "--release", "start", "--duration", "0.05"]
    status = main([*argv, "--json", str(out), *extra])
    return status, EmulatorSummary.from_dict(json.loads(out.read_text()))


def test_json_is_written_and_bus_kwargs_reach_the_bus(tmp_path, capsys):
    status, plain = run_briefly(tmp_path, "cli-plain")
    assert status == 0
    assert "firmware_sim summary: realtime run of paper" in capsys.readouterr().out
    assert plain.stop_reason == "duration reached" and plain.rig.plant_time_s == pytest.approx(0.05)
    assert plain.rig.ignored_frames == 0
    # With its own frames looped back the emulator hears (and ignores) what it sends:
    # the keyword argument reached can.Bus.
    status, echoed = run_briefly(tmp_path, "cli-echo", "--bus-kwargs", "receive_own_messages=True")
    assert status == 0
    assert echoed.rig.ignored_frames > 0


def test_cpu_not_permitted_is_a_warning_and_the_run_goes_on(tmp_path, caplog):
    status, summary = run_briefly(tmp_path, "cli-cpu", "--cpu", "4000")  # no such CPU here
    assert status == 0 and summary.stop_reason == "duration reached"
    assert "--cpu 4000: CPU affinity not permitted" in caplog.text


def test_unwritable_json_is_one_line_and_exit_2(tmp_path, capsys):
    out = tmp_path / "missing" / "summary.json"
    argv = ["-i", "virtual", "-c", "cli-nojson", "--release", "start", "--duration", "0.02"]
    assert main([*argv, "--json", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"python -m firmware_sim: error: cannot write {out}: ")
