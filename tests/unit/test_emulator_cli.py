"""The emulator's command line (firmware_sim.__main__) in-process: options and one-line errors."""

from __future__ import annotations

import pytest

from firmware_sim.__main__ import build_parser, main


def test_parser_follows_python_can_bus_conventions():
    args = build_parser().parse_args(
        ["-i", "socketcan", "-c", "vcan0", "-b", "500000", "--timing", "lockstep"]
    )
    assert (args.interface, args.channel, args.bitrate) == ("socketcan", "vcan0", 500000)
    assert args.timing == "lockstep"
    assert args.scenario == "paper" and args.duration is None and args.release == "running"


def test_parser_collects_faults_and_prog_name():
    parser = build_parser("dadhil emulate")
    args = parser.parse_args(["--fault", "bus_silence", "--fault", "drop:message=ENC_POS"])
    assert args.fault == ["bus_silence", "drop:message=ENC_POS"]
    assert parser.prog == "dadhil emulate"


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--timing", "fast"], "invalid choice: 'fast'"),
        (["--duration", "soon"], "invalid float value"),
        (["--scenario", "nope"], "unknown scenario 'nope'"),
        (["--duration", "-1"], "--duration -1.0: expected a positive number"),
        (["--fault", "drop:message=NOPE"], "'NOPE' is not in the CAN database"),
        (["--fault", "drive_fault:fault=CLAMP"], "not a DriveFault bit"),
        (["--fault", "warp:value=1"], "unknown kind 'warp'"),
        (["--seed", "-3"], "--seed -3"),
        (["--spin-us", "5000"], "--spin-us"),
        (["--preload", "2"], "--preload 2.0"),
        (["-i", "nosuchbus", "-c", "x"], "cannot open the CAN bus (-i nosuchbus -c x)"),
        (["-i", "unixcan", "-c", "../escape"], "invalid unixcan channel name"),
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
