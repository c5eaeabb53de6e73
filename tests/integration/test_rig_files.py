"""The rig configuration files of ``rigs/``: they load, say their bus, and run.

Each is a scenario file (``base = "paper"``) with a ``[bus]`` section: the
defaults of ``-i``/``-c``/``-b``/``--bus-kwargs`` for ``dadhil run`` and ``dadhil
check`` (the command line wins). ``dadhil hil`` plays the rig on the emulator
(its plant, its drive profile) on a private bus, so each file is run that way; the
slcan rig's own ``[bus]`` is used for real by ``dadhil run`` over an emulated
adapter's pseudo-terminal.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import select
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from dadhil.app.cmdline import with_rig_bus
from dadhil.config import load_scenario

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
RIGS = sorted((ROOT / "rigs").glob("*.toml"))
PY = sys.executable


def test_the_four_rigs_are_there() -> None:
    names = {p.name for p in RIGS}
    assert names == {
        "can0-dadhil.toml", "can0-odrive.toml", "slcan-dadhil.toml", "slcan-odrive.toml",
    }  # fmt: skip


@pytest.mark.parametrize("path", RIGS, ids=lambda p: p.stem)
def test_a_rig_file_names_its_bus_and_its_profile(path: Path) -> None:
    rig = load_scenario(str(path))
    bus_kind, profile = path.stem.split("-")
    assert rig.drive.profile == profile
    assert rig.bus.bitrate == 1_000_000
    if bus_kind == "can0":
        assert (rig.bus.interface, rig.bus.channel) == ("socketcan", "can0")
    else:
        assert (rig.bus.interface, rig.bus.channel) == ("slcan", "/dev/ttyACM0")
    if profile == "odrive":
        assert (rig.drive.odrive_node1, rig.drive.odrive_node2) == (1, 2)


def _args(*argv: str) -> argparse.Namespace:
    from dadhil.options import add_bus_arguments

    p = argparse.ArgumentParser()
    add_bus_arguments(p)
    return p.parse_args(list(argv))


def test_the_command_line_wins_over_the_rig_bus() -> None:
    rig = load_scenario(str(ROOT / "rigs" / "slcan-odrive.toml")).bus
    given = _args()
    a = with_rig_bus(given, rig)
    assert (a.interface, a.channel, a.bitrate) == ("slcan", "/dev/ttyACM0", 1_000_000)
    assert (given.interface, given.bus_kwargs) == (None, [])  # the command line's are kept
    assert a.bus_kwargs == ["sleep_after_open=0.5"]
    # The same interface: the file fills what is left out, the command line's kwargs last.
    a = _args("-c", "/dev/ttyUSB1", "--bus-kwargs", "sleep_after_open=0")
    a = with_rig_bus(a, rig)
    assert (a.interface, a.channel) == ("slcan", "/dev/ttyUSB1")
    assert a.bus_kwargs == ["sleep_after_open=0.5", "sleep_after_open=0"]
    # Another interface: the file's bus is not this bus at all.
    a = _args("-i", "unixcan", "-c", "bench0")
    a = with_rig_bus(a, rig)
    assert (a.interface, a.channel, a.bitrate, a.bus_kwargs) == ("unixcan", "bench0", None, [])


@pytest.mark.parametrize("path", RIGS, ids=lambda p: p.stem)
def test_dadhil_hil_plays_the_rig_on_the_emulator(path: Path, tmp_path: Path) -> None:
    out = tmp_path / "hil.json"
    res = subprocess.run(
        [PY, "-m", "dadhil", "hil", "--scenario", str(path), "--timing", "lockstep",
         "--duration", "2", "--quiet", "--json", str(out)],
        capture_output=True, text=True, timeout=180, check=False,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    summary = json.loads(out.read_text())
    assert summary["cause"] is None and summary["phase"] == "STOPPED"
    assert summary["cycles"] == 2000
    assert summary["emulator"].get("profile", "dadhil") == path.stem.split("-")[1]
    assert summary["rmse_rad"] < 0.03


def test_a_rig_bus_that_is_not_there_is_one_line_exit_2(tmp_path: Path) -> None:
    """This machine has no can0 (no CAN in its kernel at all): the run refuses in one line."""
    res = subprocess.run(
        [PY, "-m", "dadhil", "run", "--scenario", str(ROOT / "rigs" / "can0-odrive.toml"),
         "--duration", "1", "--quiet"],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "-i socketcan -c can0" in lines[0], res.stderr


@contextlib.contextmanager
def _slcan_adapter(env: dict[str, str], channel: str) -> Iterator[str]:
    proc = subprocess.Popen(
        [PY, "-m", "dadhil.bus.slcan_adapter", "-i", "unixcan", "-c", channel],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], 30.0)
        line = proc.stdout.readline().strip() if ready else ""
        assert line.startswith("/dev/"), (line, proc.stderr.read() if proc.poll() else "")
        yield line
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_dadhil_run_takes_the_slcan_rigs_bus_from_the_file(tmp_path: Path) -> None:
    """``dadhil run --scenario rigs/slcan-odrive.toml -c PTY``: the interface (slcan), the
    bitrate and the kwargs come from the file, the channel from the command line; the
    emulator plays the ODrive axes behind an emulated adapter. (Without the file's
    interface, ``-c`` alone is refused: python-can has no interface configured here.)"""
    base = tmp_path / "bus"
    base.mkdir(mode=0o700)
    env = {**os.environ, "DADHIL_UNIXCAN_DIR": str(base)}
    rig = str(ROOT / "rigs" / "slcan-odrive.toml")
    emu = subprocess.Popen(
        [PY, "-m", "firmware_sim", "-i", "unixcan", "-c", "rig", "--scenario", rig,
         "--profile", "odrive", "--timing", "lockstep", "--release", "running",
         "--log-level", "WARNING"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    out = tmp_path / "run.json"
    try:
        with _slcan_adapter(env, "rig") as tty:
            res = subprocess.run(
                [PY, "-m", "dadhil", "run", "--scenario", rig, "-c", tty, "--timing",
                 "lockstep", "--duration", "1", "--quiet", "--json", str(out)],
                env=env, capture_output=True, text=True, timeout=180, check=False,
            )  # fmt: skip
    finally:
        emu.terminate()
        emu.wait(timeout=10)
    assert res.returncode == 0, res.stderr
    summary = json.loads(out.read_text())
    assert summary["cause"] is None and summary["phase"] == "STOPPED"
    assert 990 <= summary["cycles"] <= 1010
    assert summary["scenario"] == "rig-slcan-odrive"


def test_dadhil_check_listens_on_the_slcan_rigs_bus_from_the_file(tmp_path: Path, rt) -> None:
    """``dadhil check --scenario rigs/slcan-odrive.toml -c PTY``: the preflight over
    python-can's slcan (interface and kwargs from the file) hears the encoder and both
    ODrive axes of the emulator behind an emulated adapter (at the rate this host holds,
    listening as much longer as the host is slower)."""
    listen_s = 2.0 * rt.scale
    base = tmp_path / "bus"
    base.mkdir(mode=0o700)
    env = {**os.environ, "DADHIL_UNIXCAN_DIR": str(base)}
    rig = str(ROOT / "rigs" / "slcan-odrive.toml")
    emu = subprocess.Popen(
        [PY, "-m", "firmware_sim", "-i", "unixcan", "-c", "chk", "--scenario", rig,
         "--profile", "odrive", "--release", "running", "--log-level", "WARNING",
         *rt.rate_args],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    out = tmp_path / "check.json"
    try:
        with _slcan_adapter(env, "chk") as tty:
            res = subprocess.run(
                [PY, "-m", "dadhil", "check", "--scenario", rig, "-c", tty, "--listen-s",
                 f"{listen_s:g}", "--json", str(out), *rt.rate_args],
                env=env, capture_output=True, text=True, timeout=rt.timeout(180), check=False,
            )  # fmt: skip
    finally:
        emu.terminate()
        emu.wait(timeout=10)
    assert res.returncode in (0, 1), res.stderr  # 1: a rate WARN/FAIL through the pty
    report = json.loads(out.read_text())
    assert report["profile"] == "odrive" and report["scenario"] == "rig-slcan-odrive"
    items = {i["name"]: i for i in report["items"]}
    assert items["ENC_POS"]["figures"]["count"] > 50 * listen_s, items["ENC_POS"]
    for axis in ("DRV1", "DRV2"):  # both axes heard (half the 10 Hz default), IDLE, no error
        beats = items[f"{axis} Heartbeat"]
        assert beats["figures"]["count"] >= 5 * listen_s, beats
        assert items[f"{axis} state"]["verdict"] == "PASS", items[f"{axis} state"]
    assert items["other controller"]["verdict"] == "PASS"
