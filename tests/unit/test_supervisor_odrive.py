"""The controller node's pure core with the ``odrive`` drive profile, fed by hand.

The same supervisor and controller as the native profile; only the drives' side of
the bus differs: Set_Input_Torque every cycle (which feeds the ODrive watchdog), the
arming by Set_Controller_Mode then Set_Axis_State, the axes' Heartbeats as their
state, an axis error as a drive FAULT, IDLE to disarm and the axes' Estop.
Frames are decoded with dadhil.protocol.odrive, whose layouts tests/unit/
test_odrive_protocol.py checks against the vendor's DBC.
"""

from __future__ import annotations

import pytest
from test_supervisor import COUNTS0, SCENARIO, Rig, T  # type: ignore[import-not-found]

from dadhil.node.supervisor import Output, Phase, SafeCause, Supervisor, SupervisorOptions
from dadhil.protocol import odrive
from dadhil.protocol.codec import Codec
from dadhil.protocol.odrive import AxisError, AxisState, OdriveCmd

CODEC = Codec.load()
ODRIVE = SCENARIO.with_drive(profile="odrive", odrive_node1=3, odrive_node2=5)
NODES = (3, 5)


def split(out: Output) -> list[tuple[int, int, bytes]]:
    """``(node, cmd, data)`` of every ODrive frame in an output, in send order."""
    frames = [*(out.commands or ()), *out.frames]
    got = []
    for f in frames:
        node, cmd = odrive.split_id(f.frame_id)
        if node in NODES:
            got.append((node, cmd, f.data))
    return got


class Bench:
    def __init__(self, **opts: float) -> None:
        base = {"duration_s": 0.05, "ramp_s": 0.005, "settle_s": 0.002, **opts}
        self.sup = Supervisor(ODRIVE, SupervisorOptions(**base), codec=CODEC)  # type: ignore[arg-type]
        self.rig = Rig()
        self.t = 0.0
        self.outputs = [self.sup.start(0.0)]

    def tick(self, dt: float = T) -> Output:
        self.t += dt
        out = self.sup.on_frame(self.t, CODEC.frame_id("ENC_POS"), self.rig.encoder(COUNTS0))
        self.outputs.append(out)
        return out

    def axes(self, state: AxisState, error: int = 0) -> Output:
        out = Output()
        for node in NODES:
            fid = odrive.frame_id(node, OdriveCmd.HEARTBEAT)
            out = self.sup.on_frame(self.t, fid, odrive.heartbeat(error, state))
            self.outputs.append(out)
        return out

    def to_running(self) -> None:
        self.tick()
        self.axes(AxisState.IDLE)
        self.tick()
        assert self.sup.phase is Phase.READY
        self.tick()
        self.axes(AxisState.CLOSED_LOOP_CONTROL)
        while self.sup.phase is Phase.READY:
            self.tick()
        assert self.sup.phase is Phase.RUNNING


def test_arming_is_controller_mode_then_closed_loop_and_every_cycle_sends_torque() -> None:
    b = Bench()
    out = b.tick()
    torques = [(n, c) for n, c, _ in split(out)]
    assert torques[:2] == [(3, OdriveCmd.SET_INPUT_TORQUE), (5, OdriveCmd.SET_INPUT_TORQUE)]
    b.axes(AxisState.IDLE)
    b.tick()  # INIT -> READY
    out = b.tick()  # READY: the axes are asked into torque control, closed loop
    frames = split(out)
    asked = [(n, c) for n, c, _ in frames if c != OdriveCmd.SET_INPUT_TORQUE]
    assert asked == [
        (3, OdriveCmd.SET_CONTROLLER_MODE),
        (3, OdriveCmd.SET_AXIS_STATE),
        (5, OdriveCmd.SET_CONTROLLER_MODE),
        (5, OdriveCmd.SET_AXIS_STATE),
    ]
    modes = {n: d for n, c, d in frames if c == OdriveCmd.SET_CONTROLLER_MODE}
    mode = odrive.parse_set_controller_mode(modes[3])
    assert (mode.control_mode, mode.input_mode) == (
        odrive.ControlMode.TORQUE_CONTROL,
        odrive.InputMode.PASSTHROUGH,
    )
    states = [odrive.parse_set_axis_state(d) for _, c, d in frames if c == OdriveCmd.SET_AXIS_STATE]
    assert states == [AxisState.CLOSED_LOOP_CONTROL] * 2
    assert [c for _, c, _ in split(b.tick())] == [OdriveCmd.SET_INPUT_TORQUE] * 2  # asked once
    b.axes(AxisState.CLOSED_LOOP_CONTROL)
    while b.sup.phase is Phase.READY:
        b.tick()
    out = b.tick()
    assert b.sup.phase is Phase.RUNNING and out.cycle is not None
    (_, _, d1), (_, _, d2) = split(out)[:2]
    t1, t2 = odrive.parse_set_input_torque(d1), odrive.parse_set_input_torque(d2)
    assert t1 == pytest.approx(out.cycle.tau1, abs=1e-6)  # float32 on the wire
    assert t2 == pytest.approx(out.cycle.tau2, abs=1e-6)


def test_an_axis_error_is_a_drive_fault_and_safe_sets_the_axes_idle_then_estop() -> None:
    b = Bench(duration_s=1.0)
    b.to_running()
    b.tick()
    b.t += 0.001
    fid = odrive.frame_id(5, OdriveCmd.HEARTBEAT)
    beat = odrive.heartbeat(int(AxisError.WATCHDOG_TIMER_EXPIRED), AxisState.IDLE)
    out = b.sup.on_frame(b.t, fid, beat)
    assert b.sup.phase is Phase.SAFE
    assert b.sup.safe is not None and b.sup.safe.cause is SafeCause.DRIVE_FAULT
    assert "node 5" in b.sup.safe.detail and "WATCHDOG_TIMER_EXPIRED" in b.sup.safe.detail
    idle = [
        (n, odrive.parse_set_axis_state(d))
        for n, c, d in split(out)
        if c == OdriveCmd.SET_AXIS_STATE
    ]
    assert (3, AxisState.IDLE) in idle  # the armed axis is told at once
    torques = [odrive.parse_set_input_torque(d) for _, c, d in split(out) if c == 0x0E]
    assert torques == [0.0, 0.0]
    # Node 3 still reports closed loop: at the end of the SAFE window, the axes' Estop.
    estops: list[int] = []
    for _ in range(60):
        b.t += 0.001
        estops += [n for n, c, _ in split(b.sup.on_timer(b.t)) if c == OdriveCmd.ESTOP]
    assert sorted(estops) == [3, 5] and b.sup.estop_sent


def test_the_odrive_filters_pass_the_axes_heartbeats() -> None:
    from dadhil.node.supervisor import can_filters

    ids = {f["can_id"] for f in can_filters(CODEC, ODRIVE)}
    assert {odrive.frame_id(n, OdriveCmd.HEARTBEAT) for n in NODES} <= ids
    assert CODEC.frame_id("ENC_POS") in ids


def test_a_garbage_heartbeat_is_counted_not_a_crash() -> None:
    b = Bench(duration_s=1.0)
    b.to_running()
    fid = odrive.frame_id(3, OdriveCmd.HEARTBEAT)
    for _ in range(3):
        b.t += 0.001
        b.sup.on_frame(b.t, fid, b"\x01\x02")  # too short
    assert b.sup.phase is Phase.RUNNING  # 3 < the E2E burst of 5
    for _ in range(3):
        b.t += 0.001
        b.sup.on_frame(b.t, fid, b"\xff" * 3)
    assert b.sup.phase is Phase.SAFE and b.sup.safe is not None
    assert b.sup.safe.cause is SafeCause.E2E_BURST
