"""The command line as a user runs it: installed console script, files, one-line errors."""

from __future__ import annotations

import json
import os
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
        (("hil", "--duration", "-1"), "--duration: -1: out of range"),
        (("hil", "--rate", "5"), "--rate 5.0: out of range"),
        (("hil", "--fault", "bogus:x=1"), "unknown kind 'bogus'"),
        (("hil", "-i", "unixcan"), "give both -i and -c"),
        # Under SCHED_FIFO (the default) a busy-poll window past half the period is refused.
        (("hil", "--spin-us", "600"), "--spin-us 600: with SCHED_FIFO (the default) the busy"),
        (("hil", "--rate", "500", "--spin-us", "1001"), "at most 50% of the period (1000 us)"),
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


# ------------------------------------------------------------ hostile and careless input

NUMBERS = [
    ("hil", "--encoder-timeout-ms", "nan"),
    ("hil", "--encoder-timeout-ms", "inf"),
    ("hil", "--rate", "0"),
    ("hil", "--rate", "nan"),
    ("hil", "--duration", "inf"),
    ("hil", "--spin-us", "-1"),
    ("hil", "--cpu", "-1"),
    ("hil", "--rt-priority", "100"),
    ("hil", "-b", "-5"),
    ("run", "--encoder-timeout-ms", "nan"),
    ("run", "--rate", "0"),
    ("emulate", "--duration", "inf"),
    ("emulate", "--duration", "nan"),
    ("emulate", "--spin-us", "nan"),
    ("emulate", "--preload", "nan"),
    ("emulate", "--seed", "-1"),
]


@pytest.mark.parametrize(("command", "option", "value"), NUMBERS)
def test_every_numeric_option_is_checked_where_it_is_typed(tmp_path, command, option, value):
    extra = ("-i", "unixcan", "-c", "x") if command == "run" else ()
    p = subprocess.run(
        [*DADHIL, command, *extra, option, value],
        capture_output=True, text=True, timeout=60, env={**_env(), "TMPDIR": str(tmp_path)},
    )  # fmt: skip
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and option in lines[0] and value in lines[0], p.stderr
    assert list(tmp_path.iterdir()) == []  # nothing started, nothing left behind


def _env() -> dict[str, str]:
    return dict(os.environ)


def test_bad_files_are_one_line(tmp_path):
    binary = tmp_path / "binary.toml"
    binary.write_bytes(bytes(range(256)))
    latin = tmp_path / "latin.toml"
    latin.write_bytes(b'name = "caf\xe9"\n')
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    cases = [
        (("sim", "--scenario", str(binary)), "not a text file"),
        (("sim", "--scenario", str(latin)), "not utf-8 text"),
        (("sim", "--scenario", str(fifo)), "not a regular file"),  # it used to hang
        (("sim", "--scenario", "/dev/zero"), "not a regular file"),  # it used to read forever
        (("sim", "--scenario", str(tmp_path)), "not a regular file"),
        (("emulate", "--dbc", str(binary)), "not a text file"),
        (("emulate", "--dbc", "/dev/zero"), "not a regular file"),
    ]
    for args, needle in cases:
        p = subprocess.run([*DADHIL, *args], capture_output=True, text=True, timeout=30)
        assert p.returncode == 2, (args, p.stderr)
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], (args, p.stderr)


def test_a_bad_fault_plan_is_refused_before_any_process_starts(tmp_path):
    bad = tmp_path / "faults.toml"
    bad.write_text('base = "paper"\n[[fault]]\nkind = "drive_fault"\nfault = "BOGUS"\n')
    for args, needle in (
        (("--fault", "drop:message=NOPE,probability=0.1"), "message 'NOPE' is not in the CAN"),
        (("--scenario", str(bad)), "BOGUS"),
    ):
        p = subprocess.run(
            [*DADHIL, "hil", "--quiet", *args],
            capture_output=True, text=True, timeout=60, env={**_env(), "TMPDIR": str(tmp_path)},
        )  # fmt: skip
        assert p.returncode == 2, p.stderr
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], p.stderr  # not SAFE, not ESTOP
        assert [x.name for x in tmp_path.iterdir()] == ["faults.toml"]  # no run directory


def test_hil_tolerates_host_stalls_by_default_and_says_so(tmp_path, rt):
    out = tmp_path / "h.json"
    p = run("hil", "--duration", "1", "--quiet", "--json", str(out), *rt.rate_args)
    assert p.returncode in (0, 1), p.stderr  # 1: a stall beyond even 45 ms (README)
    data = json.loads(out.read_text())
    assert data["encoder_timeout_us"] == pytest.approx(45_000)
    assert "dadhil hil's default" in data["encoder_timeout"]


def test_torque_limit_clamps_every_command_on_the_bus(tmp_path):
    """``--torque-limit``: no drive command above it, read from the recording with
    cantools and the DBC (not our decoder); a limit at or below the preload is refused."""
    import cantools
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    rec = tmp_path / "run.mcap"
    p = run("hil", "--timing", "lockstep", "--duration", "2", "--torque-limit", "0.08",
            "--quiet", "--record", str(rec))  # fmt: skip
    assert p.returncode in (0, 1), p.stderr  # 0.03 N m of net torque may not hold the sine
    db = cantools.database.load_file("dbc/dadhil.dbc")
    ids = {db.get_message_by_name(n).frame_id for n in ("DRV1_CMD", "DRV2_CMD")}
    ros2 = DecoderFactory()
    torques = []
    with rec.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding != "cdr":
                continue
            decode = ros2.decoder_for("cdr", schema)
            assert decode is not None
            frame = decode(message.data)
            if frame.id in ids and frame.header.frame_id.endswith(" tx"):
                data = bytes(frame.data)[: frame.dlc]
                torques.append(db.decode_message(frame.id, data)["Torque"])
    assert len(torques) > 2000
    assert max(torques) <= 0.08 + 1e-3  # the DBC's torque resolution
    assert max(torques) >= 0.079  # it saturated: the limit was what bound it
    bad = run("hil", "--torque-limit", "0.05", "--quiet")
    assert bad.returncode == 2
    assert bad.stderr.count("\n") == 1 and "--torque-limit 0.05" in bad.stderr, bad.stderr
