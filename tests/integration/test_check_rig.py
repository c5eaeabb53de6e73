"""``dadhil check`` against the emulator as a real process (realtime, unixcan).

Each test starts its own emulator on its own channel and base directory; the
jog's judgements are medians of several steps, so host stalls (3-80 ms on the
shared VM) move them little.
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
from collections.abc import Iterator
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

JOG = ["--jog", "--torque-limit", "0.05", "--envelope-rad", "0.2"]


@pytest.fixture
def base() -> Iterator[str]:
    path = tempfile.mkdtemp(prefix="dhk")
    yield path
    shutil.rmtree(path, ignore_errors=True)


def _emulator(base: str, channel: str, *extra: str) -> subprocess.Popen[str]:
    env = {**os.environ, "DADHIL_UNIXCAN_DIR": base}
    cmd = [sys.executable, "-m", "firmware_sim", "-i", "unixcan", "-c", channel]
    cmd += ["--log-level", "WARNING", *extra]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 20
    while not (Path(base) / channel).exists():  # its socket is up
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "emulator did not come up"
        time.sleep(0.05)
    # Up is not sending yet: a fresh checkout compiles the plant first (seconds). Wait for
    # the encoder's frames and both drives' status before a check listens.
    import can

    from dadhil.protocol.codec import Codec

    codec = Codec.load()
    want = {codec.frame_id(n) for n in ("ENC_POS", "DRV1_STATUS", "DRV2_STATUS")}
    heard: set[int] = set()
    with can.Bus(interface="unixcan", channel=channel, base_dir=base) as bus:
        deadline = time.monotonic() + 60
        while heard != want:
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, f"the emulator is silent (heard {heard})"
            msg = bus.recv(0.2)
            if msg is not None and msg.arbitration_id in want:
                heard.add(msg.arbitration_id)
    time.sleep(0.5)  # past the drives' boot
    return proc


def _check(base: str, channel: str, *args: str, json_out: Path | None = None):
    env = {**os.environ, "DADHIL_UNIXCAN_DIR": base}
    cmd = [sys.executable, "-m", "dadhil.app.check", "-i", "unixcan", "-c", channel, *args]
    if json_out is not None:
        cmd += ["--json", str(json_out)]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)


def _stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()


def _run(base: str, tmp_path: Path, emu_args: list[str], args: list[str]):
    channel = f"k{os.getpid() % 10000}{len(list(tmp_path.parent.iterdir())) % 100}"
    proc = _emulator(base, channel, *emu_args)
    out = tmp_path / "check.json"
    try:
        res = _check(base, channel, *args, json_out=out)
    finally:
        _stop(proc)
    report = json.loads(out.read_text()) if out.exists() else None
    return res, report


def _items(report: dict) -> dict[str, dict]:
    return {i["name"]: i for i in report["items"]}


def test_passive_on_a_correct_rig_passes(base: str, tmp_path: Path) -> None:
    res, report = _run(base, tmp_path, ["--scenario", "paper"], ["--listen-s", "1.5"])
    assert res.returncode == 0, res.stdout + res.stderr
    items = _items(report)
    assert items["ENC_POS"]["figures"]["count"] > 500, "or this test checks nothing"
    assert items["DRV2 state"]["verdict"] == "PASS"
    assert "overall: PASS" in res.stdout


def test_jog_on_a_correct_rig_passes(base: str, tmp_path: Path) -> None:
    res, report = _run(base, tmp_path, ["--scenario", "paper"], JOG)
    assert res.returncode == 0, res.stdout + res.stderr
    items = _items(report)
    for name in ("DRV1 sign", "DRV2 sign", "backlash gap", "preload"):
        assert items[name]["verdict"] == "PASS", items[name]
    assert len(items["backlash gap"]["figures"]["measured_rad"]) >= 2


def test_jog_names_drive_1_on_a_miswired_rig(base: str, tmp_path: Path) -> None:
    res, report = _run(base, tmp_path, ["--scenario", "paper", "--miswire-drive", "1"], JOG)
    assert res.returncode == 1, res.stdout + res.stderr
    items = _items(report)
    assert items["DRV1 sign"]["verdict"] == "FAIL"
    assert "drive 1 sign is wrong" in items["DRV1 sign"]["advice"]
    assert items["DRV2 sign"]["verdict"] == "PASS"


def test_jog_names_the_gap_on_a_rig_with_twice_the_gap(base: str, tmp_path: Path) -> None:
    rig = tmp_path / "gap2.toml"
    rig.write_text('base = "paper"\nname = "gap2"\n[plant]\nbacklash_half_gap_rad = 0.04\n')
    res, report = _run(base, tmp_path, ["--scenario", str(rig)], [*JOG, "--scenario", "paper"])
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
