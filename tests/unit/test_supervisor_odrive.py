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

from dadhil.config import Scenario
from dadhil.node.events import Output, Phase, SafeCause, SupervisorOptions
from dadhil.node.reading import NO_READING
from dadhil.node.supervisor import Supervisor
from dadhil.protocol import odrive
from dadhil.protocol.codec import Codec
from dadhil.protocol.encoder import TWO_PI, quantize
from dadhil.protocol.odrive import AxisError, AxisState, OdriveCmd

CODEC = Codec.load()
ODRIVE = SCENARIO.with_drive(profile="odrive", odrive_node1=3, odrive_node2=5)
NODES = (3, 5)


def split(out: Output) -> list[tuple[int, int, bytes]]:
    """``(node, cmd, data)`` of every ODrive frame in an output, in send order."""
    frames = [*(out.commands or ()), *out.frames]
    got = []
    for f in frames:
        node, cmd = odrive.split_id(f.arbitration_id)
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


def can_filters(scenario: Scenario) -> list[dict]:
    """The filters the node's shells open the bus with."""
    return Supervisor(scenario, SupervisorOptions(duration_s=1.0), codec=CODEC).can_filters


def test_the_odrive_filters_pass_the_axes_heartbeats() -> None:
    ids = {f["can_id"] for f in can_filters(ODRIVE)}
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


# ------------------------------------------- the motor-side angle (docs/design.md §4.8)

GEAR = SCENARIO.plant.gear_ratio
CPR = SCENARIO.encoder.counts_per_rev
THETA0 = SCENARIO.plant.initial_angle_rad
EST = OdriveCmd.GET_ENCODER_ESTIMATES


def motor_turns(theta: float, offset: float) -> tuple[float, float]:
    """Both axes' positions [turns] for load angle ``theta`` with the rotors ``offset`` rad
    (load side) to either side: drive 1 ahead, drive 2 behind, and mirrored."""
    return GEAR * (theta + offset) / TWO_PI, -GEAR * (theta - offset) / TWO_PI


class MotorBench(Bench):
    """A supervisor whose reading is the axes' estimates: drive 2's, then drive 1's, per period."""

    def __init__(self, source: str = "motor", **opts: float) -> None:
        self.scenario = ODRIVE.with_drive(angle_source=source)
        base = {"duration_s": 0.05, "ramp_s": 0.005, "settle_s": 0.002, **opts}
        self.sup = Supervisor(self.scenario, SupervisorOptions(**base), codec=CODEC)  # type: ignore[arg-type]
        self.rig = Rig()
        self.t = 0.0
        self.outputs = [self.sup.start(0.0)]
        self.turns = motor_turns(THETA0, 0.021)  # preloaded: each rotor on its flank

    def estimates(self, node: int, data: bytes, bus_time: float | None = None) -> Output:
        out = self.sup.on_frame(self.t, odrive.frame_id(node, EST), data, bus_time)
        self.outputs.append(out)
        return out

    def tick(self, dt: float = T, drive2: bool = True) -> Output:
        self.t += dt
        p1, p2 = self.turns
        if drive2:
            self.estimates(5, odrive.encoder_estimates(p2, 0.0))
        return self.estimates(3, odrive.encoder_estimates(p1, 0.0))


def test_the_motor_source_is_the_mean_of_both_rotors_through_the_gear() -> None:
    b = MotorBench(duration_s=1.0)
    b.to_running()
    theta = 0.2
    b.turns = motor_turns(theta, 0.0213)  # +-alpha and a mesh deflection: cancelled
    out = b.tick()
    assert out.cycle is not None and out.commands is not None
    assert out.cycle.counts == quantize(theta, CPR)
    # Drive 2 turning forward moves the load backwards (mirrored mount).
    p1, p2 = b.turns
    b.turns = (p1, p2 + 0.01)
    out = b.tick()
    assert out.cycle is not None
    assert out.cycle.counts == quantize(theta - 0.5 * 0.01 * TWO_PI / GEAR, CPR)


def test_motor1_is_drive_1_alone_off_by_its_flank() -> None:
    b = MotorBench("motor1", duration_s=1.0)
    b.to_running()
    b.turns = motor_turns(0.2, 0.02)
    out = b.tick(drive2=False)
    assert out.cycle is not None
    assert out.cycle.counts == quantize(0.22, CPR)  # drive 1's flank: + alpha


def test_with_the_motor_source_enc_pos_is_only_a_witness() -> None:
    b = MotorBench(duration_s=1.0)
    b.to_running()
    k_run = b.sup._k_run
    out = b.sup.on_frame(b.t, CODEC.frame_id("ENC_POS"), b.rig.encoder(COUNTS0 + 3))
    assert out.commands is None and out.cycle is None and b.sup._k_run == k_run
    out = b.tick()
    assert out.cycle is not None and out.cycle.counts == quantize(THETA0, CPR)
    b.tick()  # no ENC_POS in this period
    assert b.sup.load_witness[-2:] == [(k_run, COUNTS0 + 3), (k_run + 1, NO_READING)]
    # Drive 2's estimates alone start nothing either.
    assert b.estimates(5, odrive.encoder_estimates(0.0, 0.0)).commands is None


def test_the_motor_source_filters_pass_the_estimates() -> None:
    ids = {f["can_id"] for f in can_filters(ODRIVE.with_drive(angle_source="motor"))}
    assert {odrive.frame_id(n, EST) for n in NODES} <= ids
    ids1 = {f["can_id"] for f in can_filters(ODRIVE.with_drive(angle_source="motor1"))}
    assert odrive.frame_id(3, EST) in ids1 and odrive.frame_id(5, EST) not in ids1
    assert not {odrive.frame_id(n, EST) for n in NODES} & {
        f["can_id"] for f in can_filters(ODRIVE)
    }  # the load source does not read them


def test_drive_1_estimates_silent_is_the_encoder_timeout() -> None:
    b = MotorBench(duration_s=1.0)
    b.to_running()
    b.tick()
    last = b.t
    while b.t - last <= 3 * T:
        b.t += T / 4
        out = b.sup.on_timer(b.t, bus_idle=True)
    assert b.sup.phase is Phase.SAFE and b.sup.safe is not None
    assert b.sup.safe.cause is SafeCause.ENCODER_TIMEOUT
    assert "Get_Encoder_Estimates of DRV1 (ODrive node 3)" in b.sup.safe.detail
    assert [odrive.parse_set_input_torque(d) for _, c, d in split(out) if c == 0x0E] == [0, 0]


def test_drive_2_estimates_silent_is_the_encoder_timeout_too() -> None:
    b = MotorBench(duration_s=1.0)
    b.to_running()
    for _ in range(2):
        assert b.tick(drive2=False).cycle is not None  # within the timeout: its latest
    b.tick(drive2=False, dt=1.5 * T)  # 3.5 periods: too old to average
    assert b.sup.phase is Phase.SAFE and b.sup.safe is not None
    assert b.sup.safe.cause is SafeCause.ENCODER_TIMEOUT
    assert "DRV2 (ODrive node 5)" in b.sup.safe.detail


def test_a_silent_axis_by_bus_time_is_the_encoder_timeout() -> None:
    b = MotorBench(duration_s=1.0)
    b.to_running()
    p1, p2 = b.turns
    b.t += T
    b.estimates(5, odrive.encoder_estimates(p2, 0.0))
    b.estimates(3, odrive.encoder_estimates(p1, 0.0), bus_time=100.0)
    b.t += T  # read at once, but sent 5 periods after the last: the axis was silent
    b.estimates(5, odrive.encoder_estimates(p2, 0.0))
    b.estimates(3, odrive.encoder_estimates(p1, 0.0), bus_time=100.0 + 5 * T)
    assert b.sup.safe is not None and b.sup.safe.cause is SafeCause.ENCODER_TIMEOUT
    assert "of bus time" in b.sup.safe.detail and "encoder_msg_rate_ms = 1" in b.sup.safe.detail


NAN = float("nan")


@pytest.mark.parametrize(
    "data",
    [
        bytes.fromhex("0000c07f00000000"),  # pos NaN (float32)
        bytes.fromhex("000000000000807f"),  # vel +inf
        odrive.encoder_estimates(1e30, 0.0),  # finite, but no angle ENC_POS could carry
        b"\x00" * 7,  # DLC 7
        b"",
    ],
)
@pytest.mark.parametrize("node", [3, 5])
def test_a_bad_estimate_is_rejected_never_a_crash_and_a_burst_is_safe(
    data: bytes, node: int
) -> None:
    b = MotorBench(duration_s=1.0)
    b.to_running()
    good = b.tick()
    assert good.cycle is not None
    k_run = b.sup._k_run
    b.t += T
    out = b.estimates(node, data)
    assert out.cycle is None and b.sup._k_run == k_run  # no control step on it
    if node == 3:  # the cycle's frame: answered with the commands held
        assert out.commands is not None
        torques = [odrive.parse_set_input_torque(d) for _, c, d in split(out) if c == 0x0E]
        assert torques == [pytest.approx(good.cycle.tau1), pytest.approx(good.cycle.tau2)]
    assert b.sup.reading.estimates_rejected == 1 and b.sup.phase is Phase.RUNNING
    for _ in range(4):  # the E2E burst rule: 5 rejected within 100 ms
        b.t += T
        b.estimates(node, data)
    assert b.sup.phase is Phase.SAFE and b.sup.safe is not None
    assert b.sup.safe.cause is SafeCause.E2E_BURST


def test_a_rejected_drive_2_estimate_keeps_its_last_good_one() -> None:
    b = MotorBench(duration_s=1.0)
    b.to_running()
    b.tick()
    b.t += T
    b.estimates(5, bytes.fromhex("0000c07f00000000"))
    out = b.estimates(3, odrive.encoder_estimates(b.turns[0], 0.0))
    assert out.cycle is not None and out.cycle.counts == quantize(THETA0, CPR)


def test_a_period_the_axes_skipped_is_coasted_by_bus_time() -> None:
    """Estimates carry no counter: in realtime the bus's clock alone tells that drive 1's
    next estimate is two periods on (the emulated axes skipped one), and the controller's
    time follows it; in lockstep it is the next cycle."""
    for realtime, step in ((True, 2), (False, 1)):
        b = MotorBench(duration_s=1.0, bus_time_is_plant_time=realtime, encoder_may_skip=True)
        b.to_running()
        p1, p2 = b.turns
        ks = []
        for slot in (0, 1, 3):
            b.t += T
            b.estimates(5, odrive.encoder_estimates(p2, 0.0))
            out = b.estimates(3, odrive.encoder_estimates(p1, 0.0), bus_time=50.0 + slot * T)
            assert out.cycle is not None, b.sup.safe
            ks.append(out.cycle.k)
        assert [k - ks[0] for k in ks] == [0, 1, 1 + step], realtime
        assert b.sup.reading.skipped_periods == step - 1
