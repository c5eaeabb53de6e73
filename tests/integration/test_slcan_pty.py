"""python-can's stock ``slcan`` interface through the emulated USB-CAN adapter on a pty.

The adapter runs as its own process (``python -m dadhil.bus.slcan_adapter``) on
a private unixcan channel; python-can opens the adapter's pseudo-terminal with
pyserial exactly as it would open /dev/ttyACM0.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from dadhil.bus.slcan_adapter import SlcanAdapter
from dadhil.bus.unixcan import ENV_BASE_DIR

pytestmark = pytest.mark.integration

PY = sys.executable
ADAPTER = [PY, "-m", "dadhil.bus.slcan_adapter"]


@pytest.fixture
def bus_env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, str]:
    """A private unixcan base directory, for this process and its children."""
    base = tmp_path / "bus"
    base.mkdir(mode=0o700)
    monkeypatch.setenv(ENV_BASE_DIR, str(base))
    return {**os.environ, ENV_BASE_DIR: str(base)}


def _stop(proc: subprocess.Popen[str], sig: int = signal.SIGTERM) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@contextlib.contextmanager
def adapter(
    env: dict[str, str], channel: str, *extra: str
) -> Iterator[tuple[str, subprocess.Popen[str]]]:
    """The adapter process on ``channel``; yields the pty path it printed, and the process."""
    proc = subprocess.Popen(
        [*ADAPTER, "-i", "unixcan", "-c", channel, *extra],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], 30.0)
        line = proc.stdout.readline().strip() if ready else ""
        if not line.startswith("/dev/"):
            _stop(proc)
            raise AssertionError(
                f"the adapter printed no pty path: {line!r}, {proc.stderr.read()!r}"
            )
        yield line, proc
    finally:
        _stop(proc)


def slcan_bus(path: str) -> can.BusABC:
    return can.Bus(interface="slcan", channel=path, bitrate=1_000_000, sleep_after_open=0)


def traffic(n: int) -> list[can.Message]:
    """Standard, extended and remote frames, DLC 0..8, IDs at the edges of both ranges."""
    out = []
    for i in range(n):
        kind = i % 4
        ext = kind in (1, 3)
        ident = (0x1FFFFFFF - i if ext else (0x7FF - i) & 0x7FF) if i % 8 < 4 else i
        dlc = i % 9
        out.append(
            can.Message(
                arbitration_id=ident,
                is_extended_id=ext,
                is_remote_frame=kind == 3,
                dlc=dlc,
                data=None if kind == 3 else bytes((i + k) & 0xFF for k in range(dlc)),
            )
        )
    return out


def key(m: can.Message) -> tuple[int, bool, bool, int, bytes]:
    data = b"" if m.is_remote_frame else bytes(m.data)
    return (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.dlc, data)


def recv_n(bus: can.BusABC, n: int, timeout: float = 60.0) -> list[can.Message]:
    got: list[can.Message] = []
    deadline = time.monotonic() + timeout
    while len(got) < n and time.monotonic() < deadline:
        m = bus.recv(0.5)
        if m is not None:
            got.append(m)
    return got


def test_frames_cross_the_adapter_both_ways_in_order(bus_env, tmp_path):
    link = tmp_path / "ttyCAN0"
    # reliable: the adapter waits for the test's peer instead of dropping (the
    # test reads only after sending all frames)
    with adapter(bus_env, "pty1", "--link", str(link), "--bus-kwargs", "delivery=reliable") as (
        path,
        proc,
    ):
        assert path.startswith("/dev/pts/")
        assert os.path.realpath(link) == path
        peer = can.Bus(interface="unixcan", channel="pty1", delivery="reliable")
        host = slcan_bus(str(link))  # through the link, as a udev name would be used
        try:
            sent = traffic(300)
            assert len({key(m) for m in sent}) > 250 and any(m.is_extended_id for m in sent)

            for m in sent:
                host.send(m)
            got = recv_n(peer, len(sent))
            assert [key(m) for m in got] == [key(m) for m in sent]

            for m in sent:
                peer.send(m, timeout=10)
            got = recv_n(host, len(sent))
            assert [key(m) for m in got] == [key(m) for m in sent]
            assert host.recv(0.3) is None  # nothing extra (no answer parsed as a frame)
        finally:
            host.shutdown()
            peer.shutdown()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
        err = proc.stderr.read()
        assert "300 frames to the bus, 300 to the host, 0 refused" in err, err
    assert not link.exists() and not link.is_symlink(), "the adapter left its link behind"


def test_a_host_can_close_and_reopen_the_port(bus_env):
    with adapter(bus_env, "pty2") as (path, _proc):
        peer = can.Bus(interface="unixcan", channel="pty2")
        try:
            for round_ in range(2):
                host = slcan_bus(path)
                try:
                    assert host.get_version(5.0) == (10, 13)
                    assert host.get_serial_number(5.0) == "A123"
                    host.send(can.Message(arbitration_id=0x100 + round_, data=b"\x01"))
                    got = recv_n(peer, 1, timeout=10)
                    assert [m.arbitration_id for m in got] == [0x100 + round_]
                    time.sleep(0.05)  # the adapter has seen O before the peer sends
                    peer.send(can.Message(arbitration_id=0x1234567, is_extended_id=True))
                    got = recv_n(host, 1, timeout=10)
                    assert [(m.arbitration_id, m.is_extended_id) for m in got] == [
                        (0x1234567, True)
                    ]
                finally:
                    host.shutdown()  # sends C: the adapter stops writing frames
        finally:
            peer.shutdown()


def test_in_process_adapter_on_a_bus_without_fileno():
    """The shell's polling path (python-can's virtual bus has no fileno), and stop()."""
    far = can.Bus(interface="virtual", channel="slcan-test")
    peer = can.Bus(interface="virtual", channel="slcan-test")
    with SlcanAdapter(far) as ad:
        thread = threading.Thread(target=ad.serve, daemon=True)
        thread.start()
        host = slcan_bus(ad.path)
        try:
            host.send(can.Message(arbitration_id=0x42, data=b"\x99"))
            assert [bytes(m.data) for m in recv_n(peer, 1, timeout=10)] == [b"\x99"]
            peer.send(can.Message(arbitration_id=0x43, data=b"\x98"))
            assert [m.arbitration_id for m in recv_n(host, 1, timeout=10)] == [0x43]
        finally:
            host.shutdown()
            ad.stop()
            thread.join(timeout=10)
        assert not thread.is_alive(), "stop() did not end serve()"
        assert ad.stats().frames_to_bus == 1 and ad.stats().frames_to_host == 1
    far.shutdown()
    peer.shutdown()


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["-i", "unixcan", "-c", "bad name!"], "invalid unixcan channel name"),
        (["-i", "unixcan"], "-c/--channel"),
        (["-i", "unixcan", "-c", "x", "--serial-number", "TOOLONG"], "serial_number"),
        (["-i", "unixcan", "-c", "x", "--bus-kwargs", "novalue"], "KEY=VALUE"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(bus_env, args, needle):
    res = subprocess.run([*ADAPTER, *args], env=bus_env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, res
    assert needle in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert res.stdout == ""


def test_a_link_over_a_regular_file_is_refused(bus_env, tmp_path):
    victim = tmp_path / "precious"
    victim.write_text("keep me")
    res = subprocess.run(
        [*ADAPTER, "-i", "unixcan", "-c", "x", "--link", str(victim)],
        env=bus_env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode == 2 and "not a symbolic link" in res.stderr, res
    assert victim.read_text() == "keep me"


def test_controller_over_slcan_against_the_emulator_end_to_end(bus_env, tmp_path):
    """firmware_sim on unixcan <- adapter -> pty -> python-can slcan -> dadhil run."""
    out = tmp_path / "run.json"
    emu = subprocess.Popen(
        [PY, "-m", "firmware_sim", "-i", "unixcan", "-c", "e2e", "--scenario", "paper",
         "--timing", "lockstep", "--log-level", "WARNING"],
        env=bus_env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        with adapter(bus_env, "e2e") as (path, proc):
            res = subprocess.run(
                [PY, "-m", "dadhil", "run", "-i", "slcan", "-c", path,
                 "--bus-kwargs", "sleep_after_open=0", "--timing", "lockstep",
                 "--duration", "1", "--quiet", "--json", str(out)],
                env=bus_env, capture_output=True, text=True, timeout=180,
            )  # fmt: skip
            assert res.returncode == 0, res.stderr
            proc.send_signal(signal.SIGINT)
            assert proc.wait(timeout=10) == 0
            err = proc.stderr.read()
            assert " 0 refused" in err and " 0 dropped" in err, err
    finally:
        _stop(emu)
    summary = json.loads(out.read_text())
    assert summary["cause"] is None
    assert 990 <= summary["cycles"] <= 1010, summary["cycles"]
    assert summary["phase"] == "STOPPED"


@pytest.mark.parametrize("profile", ["dadhil", "odrive"])
def test_dadhil_hil_with_the_controller_behind_an_emulated_slcan_adapter(
    tmp_path: Path, profile: str
) -> None:
    """``dadhil hil --adapter slcan``: the controller on python-can's stock slcan
    interface, through the adapter's pseudo-terminal, the emulator on unixcan; with
    our drives and with ODrive CAN Simple axes."""
    out = tmp_path / "hil.json"
    res = subprocess.run(
        [sys.executable, "-m", "dadhil", "hil", "--adapter", "slcan", "--timing", "lockstep",
         "--profile", profile, "--duration", "1", "--quiet", "--json", str(out)],
        capture_output=True, text=True, timeout=180, check=False,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    summary = json.loads(out.read_text())
    assert summary["cause"] is None and summary["phase"] == "STOPPED"
    assert summary["cycles"] == 1000
    assert summary["profile"] == profile and summary["bus"] == "slcanBus"
    emulator = summary["emulator"]
    if profile == "odrive":  # every Set_Input_Torque came through, none refused
        for axis in emulator["axes"].values():
            assert axis["accepted"] >= 1000 and not axis["rejected"], axis
            assert not any(axis["trips"].values()), axis
    else:
        assert emulator["received"]["DRV1_CMD"] >= 1000  # every command came through
    assert sum(summary["rejected"].values()) == 0
