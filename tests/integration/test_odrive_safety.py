"""The ODrive profile's safety, end to end: the real controller and the emulator's axes.

Two promises of docs/design.md §4.7, with both processes real on a private unixcan
bus and a third peer that only listens (and, once, sends an axis Estop as an
operator's tool would):

* the controller dies (SIGKILL, no goodbye frame): each axis's own watchdog
  sees no Set_Input_Torque for its timeout (50 ms) and goes IDLE with
  WATCHDOG_TIMER_EXPIRED, which its next heartbeat (100 ms period) reports;
* an axis error while RUNNING (here an Estop frame to drive 2's node) is a drive
  FAULT for the controller: it ends SAFE naming the axis error, exit 1, and
  leaves both axes IDLE.

Both nodes run at the rate this host holds (``rt``, tests/conftest.py): the 50 ms
watchdog is a matter of wall time, not of the rate.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from dadhil.options import EXIT_FAULT
from dadhil.protocol import odrive as od
from dadhil.protocol.codec import Codec
from dadhil.protocol.odrive import AxisError, AxisState, OdriveCmd
from dadhil.protocol.values import ControllerState

pytestmark = pytest.mark.integration

PY = sys.executable
NODES = (1, 2)
HEARTBEAT_IDS = {od.frame_id(n, OdriveCmd.HEARTBEAT): n for n in NODES}
CODEC = Codec.load()
CTRL_HEARTBEAT = CODEC.frame_id("CTRL_HEARTBEAT")


@pytest.fixture
def bus(tmp_path: Path):
    base = tmp_path / "bus"
    base.mkdir(mode=0o700)
    env = {**os.environ, "DADHIL_UNIXCAN_DIR": str(base)}
    listener = can.Bus(interface="unixcan", channel="od", base_dir=str(base))
    procs: list[subprocess.Popen[str]] = []

    def start(*cmd: str) -> subprocess.Popen[str]:
        p = subprocess.Popen(
            [PY, "-m", *cmd], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
        )
        procs.append(p)
        return p

    def stop() -> None:
        """End every process started so far (a retried attempt starts on a quiet bus)."""
        while procs:
            p = procs.pop()
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()

    yield listener, start, stop
    stop()
    listener.shutdown()


def _start_pair(start, out: Path, rt) -> tuple[subprocess.Popen[str], subprocess.Popen[str]]:
    emu = start(
        "firmware_sim", "-i", "unixcan", "-c", "od", "--scenario", "paper", "--profile",
        "odrive", "--release", "running", "--log-level", "WARNING", *rt.rate_args,
    )  # fmt: skip
    # A host stall while arming must not end the run SAFE: this is about the axes.
    ctrl = start(
        "dadhil", "run", "-i", "unixcan", "-c", "od", "--scenario", "paper", "--profile",
        "odrive", "--duration", "30", "--quiet", "--encoder-timeout-ms", "500",
        "--json", str(out), *rt.rate_args,
    )  # fmt: skip
    return emu, ctrl


def _wait_running(listener: can.BusABC, ctrl: subprocess.Popen[str], rt) -> None:
    """Until both axes report CLOSED_LOOP_CONTROL and the controller says RUNNING."""
    rx = CODEC.receiver(None)
    closed = dict.fromkeys(NODES, False)
    running = False
    deadline = time.monotonic() + rt.timeout(20.0)
    while time.monotonic() < deadline:
        msg = listener.recv(0.1)
        if msg is None:
            continue
        if msg.arbitration_id in HEARTBEAT_IDS:
            beat = od.parse_heartbeat(msg.data)
            closed[HEARTBEAT_IDS[msg.arbitration_id]] = (
                beat.axis_state is AxisState.CLOSED_LOOP_CONTROL
            )
        elif msg.arbitration_id == CTRL_HEARTBEAT:
            _, value = rx.decode(msg.arbitration_id, msg.data)
            running = getattr(value, "state", None) is ControllerState.RUNNING
        if running and all(closed.values()):
            return
    ctrl.kill()
    _, err = ctrl.communicate(timeout=10)
    raise AssertionError(f"never RUNNING with both axes closed loop ({closed}); controller: {err}")


def _heartbeats_until(
    listener: can.BusABC, seconds: float
) -> list[tuple[float, int, od.Heartbeat]]:
    """(time since the call, node, heartbeat) of every axis heartbeat for ``seconds``."""
    out = []
    t0 = time.monotonic()
    while (now := time.monotonic()) - t0 < seconds:
        msg = listener.recv(0.05)
        if msg is not None and msg.arbitration_id in HEARTBEAT_IDS:
            out.append((now - t0, HEARTBEAT_IDS[msg.arbitration_id], od.parse_heartbeat(msg.data)))
    return out


def test_a_killed_controller_leaves_both_axes_idle_by_their_watchdog(bus, tmp_path, rt):
    listener, start, stop = bus
    try:
        _emu, ctrl = _start_pair(start, tmp_path / "run.json", rt)
        _wait_running(listener, ctrl, rt)
        ctrl.kill()
        beats = _heartbeats_until(listener, 1.0)
    finally:
        stop()
    for node in NODES:
        tripped = [
            (t, hb) for t, hb in ((t, hb) for t, n, hb in beats if n == node)
            if hb.axis_state is AxisState.IDLE
        ]  # fmt: skip
        assert tripped, f"axis {node} never reported IDLE after the controller died: {beats}"
        t, hb = tripped[0]
        assert hb.axis_error & AxisError.WATCHDOG_TIMER_EXPIRED, hb
        # 50 ms watchdog (seen at the emulator's next period), then at most one 100 ms
        # heartbeat period before it shows (plus scheduling on this shared VM; the
        # kill itself is not instant).
        late = 0.05 + 2 * rt.period_s + 0.1 + 0.1
        assert t < late, f"axis {node} reported its watchdog {t * 1e3:.0f} ms late"


def test_an_axis_error_while_running_ends_the_controller_safe(bus, tmp_path, rt):
    listener, start, stop = bus
    out = tmp_path / "run.json"
    try:
        _emu, ctrl = _start_pair(start, out, rt)
        _wait_running(listener, ctrl, rt)
        # An operator's tool sends the ODrive's own Estop to drive 2's node.
        listener.send(
            can.Message(
                arbitration_id=od.frame_id(NODES[1], OdriveCmd.ESTOP),
                data=od.estop(),
                is_extended_id=False,
            )
        )
        _, err = ctrl.communicate(timeout=rt.timeout(20))
        # Both axes IDLE afterwards: drive 2 by its latched error, drive 1 by the controller.
        last = {n: hb for _t, n, hb in _heartbeats_until(listener, 0.35)}
    finally:
        stop()
    assert ctrl.returncode == EXIT_FAULT, err
    summary = json.loads(out.read_text())
    assert summary["phase"] == "SAFE"
    assert "DRV2" in summary["cause"] and "ESTOP_REQUESTED" in summary["cause"], summary["cause"]
    assert set(last) == set(NODES)
    assert all(hb.axis_state is AxisState.IDLE for hb in last.values()), last
