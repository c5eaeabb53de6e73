"""``dadhil check`` against the emulator as a real process (realtime, unixcan).

Each test starts its own emulator on its own channel and base directory; the
jog's judgements are medians of several steps, so host stalls (3-80 ms on the
shared VM) move them little. The ``odrive`` tests run the emulator's ODrive axes
(``--profile odrive``) released by the check's RUNNING heartbeat, as
``dadhil hil --profile odrive`` does. Emulator and check run at the rate this host
holds (``rt``, tests/conftest.py): the jog's judgements do not depend on it.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

pytestmark = pytest.mark.integration

JOG = ["--jog", "--torque-limit", "0.05", "--envelope-rad", "0.2"]
ODRIVE_EMU = ["--profile", "odrive", "--odrive-nodes", "1,2", "--release", "running"]


@pytest.fixture
def base() -> Iterator[str]:
    path = tempfile.mkdtemp(prefix="dhk")
    yield path
    shutil.rmtree(path, ignore_errors=True)


def _emulator(rt: Any, base: str, channel: str, *extra: str) -> subprocess.Popen[str]:
    env = {**os.environ, "DADHIL_UNIXCAN_DIR": base}
    cmd = [sys.executable, "-m", "firmware_sim", "-i", "unixcan", "-c", channel]
    cmd += ["--log-level", "WARNING", *rt.rate_args, *extra]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + rt.timeout(20)
    while not (Path(base) / channel).exists():  # its socket is up
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "emulator did not come up"
        time.sleep(0.05)
    # Up is not sending yet: a fresh checkout compiles the plant first (seconds). Wait for
    # the encoder's frames and both drives' status before a check listens.
    import can

    from dadhil.protocol import odrive as od
    from dadhil.protocol.codec import Codec

    codec = Codec.load()
    if "odrive" in extra:  # the axes' heartbeats instead of the drives' status
        want = {codec.frame_id("ENC_POS")}
        want |= {od.frame_id(n, od.OdriveCmd.HEARTBEAT) for n in (1, 2)}
    else:
        want = {codec.frame_id(n) for n in ("ENC_POS", "DRV1_STATUS", "DRV2_STATUS")}
    heard: set[int] = set()
    with can.Bus(interface="unixcan", channel=channel, base_dir=base) as bus:
        deadline = time.monotonic() + rt.timeout(60)
        while heard != want:
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, f"the emulator is silent (heard {heard})"
            msg = bus.recv(0.2)
            if msg is not None and msg.arbitration_id in want:
                heard.add(msg.arbitration_id)
    time.sleep(0.5)  # past the drives' boot
    return proc


def _check(base: str, channel: str, *args: str, json_out: Path | None = None, rt: Any = None):
    env = {**os.environ, "DADHIL_UNIXCAN_DIR": base}
    cmd = [sys.executable, "-m", "dadhil.app.check", "-i", "unixcan", "-c", channel, *args]
    if rt is not None:
        cmd += rt.rate_args
    if json_out is not None:
        cmd += ["--json", str(json_out)]
    timeout = 120 if rt is None else rt.timeout(120)
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)


def _stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()


def _run(
    rt: Any,
    base: str,
    tmp_path: Path,
    emu_args: list[str],
    args: list[str],
    before: Callable[[str, str], None] | None = None,
):
    """The emulator with ``emu_args``, ``before(base, channel)``, then the check with ``args``."""
    channel = f"k{os.getpid() % 10000}{len(list(tmp_path.parent.iterdir())) % 100}"
    proc = _emulator(rt, base, channel, *emu_args)
    out = tmp_path / "check.json"
    try:
        if before is not None:
            before(base, channel)
        res = _check(base, channel, *args, json_out=out, rt=rt)
    finally:
        _stop(proc)
    # Every verdict, PASS or FAIL, comes with its report: none is the check itself failing.
    assert out.exists(), f"no report (exit {res.returncode}): {res.stdout}{res.stderr}"
    return res, json.loads(out.read_text())


STALL_S = 0.04
"""An emulator send this late means the host stalled it for most of the drives' 50 ms
command watchdog: plant time moved on without the commands queued meanwhile."""


def _run_on_a_correct_rig(
    rt: Any, base: str, tmp_path: Path, emu_args: list[str], args: list[str]
) -> tuple[subprocess.CompletedProcess[str], dict]:
    """:func:`_run`, once more when the first check failed and the emulator's own log shows
    the host stalled it past :data:`STALL_S` (its latest send's lag): a drive watchdog
    that trips then on a correct rig is the host's, not the check's. The second verdict
    stands."""
    for attempt in (1, 2):
        sub = tmp_path / f"attempt{attempt}"
        sub.mkdir()
        emu_json = sub / "emulator.json"
        res, report = _run(rt, base, sub, [*emu_args, "--json", str(emu_json)], args)
        if res.returncode == 0 or attempt == 2 or not emu_json.exists():
            break
        lag = json.loads(emu_json.read_text()).get("realtime", {}).get("lag", {})
        if (lag.get("max_us") or 0.0) < STALL_S * 1e6:
            break
    return res, report


def _items(report: dict) -> dict[str, dict]:
    return {i["name"]: i for i in report["items"]}


def test_passive_on_a_correct_rig_passes(rt: Any, base: str, tmp_path: Path) -> None:
    res, report = _run(rt, base, tmp_path, ["--scenario", "paper"], ["--listen-s", "1.5"])
    assert res.returncode == 0, res.stdout + res.stderr
    items = _items(report)
    # 1.5 s of encoder at the loop rate (a stalled host skips some periods)
    assert items["ENC_POS"]["figures"]["count"] > 0.5 * 1.5 * rt.rate_hz, "or this checks nothing"
    assert items["DRV2 state"]["verdict"] == "PASS"
    assert "overall: PASS" in res.stdout


def test_jog_on_a_correct_rig_passes(rt: Any, base: str, tmp_path: Path) -> None:
    res, report = _run_on_a_correct_rig(rt, base, tmp_path, ["--scenario", "paper"], JOG)
    assert res.returncode == 0, res.stdout + res.stderr
    items = _items(report)
    for name in ("DRV1 sign", "DRV2 sign", "backlash gap", "preload"):
        assert items[name]["verdict"] == "PASS", items[name]
    assert len(items["backlash gap"]["figures"]["measured_rad"]) >= 2


def test_jog_names_drive_1_on_a_miswired_rig(rt: Any, base: str, tmp_path: Path) -> None:
    res, report = _run(rt, base, tmp_path, ["--scenario", "paper", "--miswire-drive", "1"], JOG)
    assert res.returncode == 1, res.stdout + res.stderr
    items = _items(report)
    assert items["DRV1 sign"]["verdict"] == "FAIL"
    assert "drive 1 sign is wrong" in items["DRV1 sign"]["advice"]
    assert items["DRV2 sign"]["verdict"] == "PASS"


def test_jog_names_the_gap_on_a_rig_with_twice_the_gap(rt: Any, base: str, tmp_path: Path) -> None:
    rig = tmp_path / "gap2.toml"
    rig.write_text('base = "paper"\nname = "gap2"\n[plant]\nbacklash_half_gap_rad = 0.04\n')
    res, report = _run(rt, base, tmp_path, ["--scenario", str(rig)], [*JOG, "--scenario", "paper"])
    assert res.returncode == 1, res.stdout + res.stderr
    items = _items(report)
    assert items["DRV1 sign"]["verdict"] == "PASS"
    assert items["backlash gap"]["verdict"] == "FAIL"
    assert "overall: FAIL (backlash gap)" in res.stdout


def test_jog_without_limits_is_bad_input(base: str) -> None:
    res = _check(base, "nobus", "--jog")
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        "dadhil: error: --jog needs --torque-limit NM and --envelope-rad RAD"
    ]


# ------------------------------------------------------------------ the odrive profile


def test_odrive_passive_on_a_correct_rig_passes(rt: Any, base: str, tmp_path: Path) -> None:
    res, report = _run(rt, base, tmp_path, ODRIVE_EMU, ["--profile", "odrive", "--listen-s", "1.5"])
    assert res.returncode == 0, res.stdout + res.stderr
    assert report["profile"] == "odrive"
    items = _items(report)
    # 1.5 s of encoder at the loop rate (a stalled host skips some periods)
    assert items["ENC_POS"]["figures"]["count"] > 0.5 * 1.5 * rt.rate_hz, "or this checks nothing"
    assert "DRV1_STATUS" not in items
    for name in ("DRV1 state", "DRV2 state"):
        assert items[name]["verdict"] == "PASS", items[name]
    # 15 Heartbeats in the window: a stalled host moves the count by a few (a WARN).
    for name in ("DRV1 Heartbeat", "DRV2 Heartbeat"):
        assert items[name]["verdict"] in ("PASS", "WARN"), items[name]
        assert items[name]["figures"]["count"] >= 10, items[name]
    assert items["DRV1 state"]["figures"]["state"] == "IDLE"


def _estop_axis_1(base: str, channel: str) -> None:
    """An earlier stop left axis 1 with ESTOP_REQUESTED latched (it stays IDLE)."""
    import can

    from dadhil.protocol import odrive as od

    with can.Bus(interface="unixcan", channel=channel, base_dir=base) as bus:
        fid = od.frame_id(1, od.OdriveCmd.ESTOP)
        bus.send(can.Message(arbitration_id=fid, data=od.estop(), is_extended_id=False))
    time.sleep(0.25)  # two Heartbeats report it


def test_odrive_axis_error_at_start_fails_naming_it(rt: Any, base: str, tmp_path: Path) -> None:
    res, report = _run(
        rt, base, tmp_path, ODRIVE_EMU, ["--profile", "odrive", *JOG], before=_estop_axis_1
    )
    assert res.returncode == 1, res.stdout + res.stderr
    items = _items(report)
    state = items["DRV1 state"]
    assert state["verdict"] == "FAIL" and "ESTOP_REQUESTED" in state["advice"]
    assert "Clear_Errors" in state["advice"]
    assert items["DRV2 state"]["verdict"] == "PASS"
    # The jog never arms a drive in FAULT: it stops before anything moves.
    assert items["jog"]["verdict"] == "FAIL" and "ESTOP_REQUESTED" in items["jog"]["advice"]
    assert items["DRV1 sign"]["verdict"] == "SKIP"


def test_odrive_jog_on_a_correct_rig_passes(rt: Any, base: str, tmp_path: Path) -> None:
    res, report = _run_on_a_correct_rig(
        rt, base, tmp_path, ODRIVE_EMU, ["--profile", "odrive", *JOG]
    )
    assert res.returncode == 0, res.stdout + res.stderr
    items = _items(report)
    for name in ("DRV1 sign", "DRV2 sign", "backlash gap", "preload"):
        assert items[name]["verdict"] == "PASS", items[name]
    assert len(items["backlash gap"]["figures"]["measured_rad"]) >= 2
    assert report["jog"]["stopped"] is None


def test_odrive_jog_names_drive_2_on_a_miswired_rig(rt: Any, base: str, tmp_path: Path) -> None:
    emu = [*ODRIVE_EMU, "--miswire-drive", "2"]
    res, report = _run(rt, base, tmp_path, emu, ["--profile", "odrive", *JOG])
    assert res.returncode == 1, res.stdout + res.stderr
    items = _items(report)
    assert items["DRV1 sign"]["verdict"] == "PASS"
    assert items["DRV2 sign"]["verdict"] == "FAIL"
    assert "drive 2 sign is wrong" in items["DRV2 sign"]["advice"]
    assert report["jog"]["stopped"] is None  # disarmed cleanly, no envelope trip


def test_odrive_jog_names_the_gap_on_a_rig_with_twice_the_gap(
    rt: Any, base: str, tmp_path: Path
) -> None:
    rig = tmp_path / "gap2.toml"
    rig.write_text('base = "paper"\nname = "gap2"\n[plant]\nbacklash_half_gap_rad = 0.04\n')
    # The check's profile from the scenario's [drive] profile (no --profile).
    ours = tmp_path / "odrive.toml"
    ours.write_text('base = "paper"\nname = "paper-odrive"\n[drive]\nprofile = "odrive"\n')
    emu = [*ODRIVE_EMU, "--scenario", str(rig)]
    res, report = _run(rt, base, tmp_path, emu, [*JOG, "--scenario", str(ours)])
    assert res.returncode == 1, res.stdout + res.stderr
    assert report["profile"] == "odrive"
    items = _items(report)
    assert items["DRV1 sign"]["verdict"] == "PASS"
    assert items["backlash gap"]["verdict"] == "FAIL"
    assert "overall: FAIL (backlash gap)" in res.stdout


def test_odrive_nodes_on_dbc_ids_are_bad_input(base: str, tmp_path: Path) -> None:
    rig = tmp_path / "node8.toml"
    rig.write_text('base = "paper"\nname = "node8"\n[drive]\nodrive_node1 = 8\n')
    res = _check(base, "nobus", "--profile", "odrive", "--scenario", str(rig))
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "drive.odrive_node1 = 8" in lines[0] and "DRV1_CMD" in lines[0]
