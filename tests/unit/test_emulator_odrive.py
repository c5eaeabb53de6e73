"""ODrive axis model (firmware_sim.odrive), fed CAN Simple frames by hand with explicit times."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import cantools
import pytest

from dadhil.errors import ProtocolError
from dadhil.protocol import odrive as od
from dadhil.protocol.odrive import AxisError, AxisState, ControlMode, InputMode, OdriveCmd
from firmware_sim.odrive import OdriveAxis, OdriveTiming

ROOT = Path(__file__).resolve().parents[2]
TIMING = OdriveTiming(watchdog_timeout_s=0.05, heartbeat_rate_s=0.1, encoder_rate_s=0.01)
IDLE, CLOSED = AxisState.IDLE, AxisState.CLOSED_LOOP_CONTROL
TORQUE_MODE = od.set_controller_mode(ControlMode.TORQUE_CONTROL, InputMode.PASSTHROUGH)
ARM = od.set_axis_state(CLOSED)


def armed(t: float = 0.1, node_id: int = 3) -> OdriveAxis:
    axis = OdriveAxis(node_id, TIMING)
    assert axis.receive(t, OdriveCmd.SET_CONTROLLER_MODE, TORQUE_MODE) == []
    (tr,) = axis.receive(t, OdriveCmd.SET_AXIS_STATE, ARM)
    assert (tr.old, tr.new, tr.cause) == (IDLE, CLOSED, "arm")
    return axis


def torque(axis: OdriveAxis, t: float, value: float) -> list[object]:
    return list(axis.receive(t, OdriveCmd.SET_INPUT_TORQUE, od.set_input_torque(value)))


# ---------------------------------------------------------------- arming


def test_boots_idle_in_the_firmware_default_modes():
    axis = OdriveAxis(0, TIMING)
    assert axis.axis_state is IDLE and axis.axis_error == AxisError.NONE
    assert (axis.control_mode, axis.input_mode) == (
        ControlMode.POSITION_CONTROL,
        InputMode.PASSTHROUGH,
    )
    assert axis.output == 0.0


def test_arm_sequence_modes_then_closed_loop_then_torque():
    axis = armed(0.1)
    assert axis.output == 0.0  # arming starts from zero torque
    assert torque(axis, 0.11, 0.25) == []
    assert axis.output == 0.25
    torque(axis, 0.12, -0.5)
    assert axis.output == -0.5 and axis.stats.accepted == 4


def test_closed_loop_is_refused_in_position_control_with_bad_config():
    axis = OdriveAxis(0, TIMING)
    (tr,) = axis.receive(0.1, OdriveCmd.SET_AXIS_STATE, ARM)
    assert (tr.old, tr.new, tr.cause) == (IDLE, IDLE, "refused")
    assert axis.axis_state is IDLE
    assert axis.axis_error == AxisError.BAD_CONFIG
    assert axis.procedure_result is od.ProcedureResult.DISARMED


def test_torque_is_ignored_unless_in_closed_loop_and_never_applied_later():
    axis = OdriveAxis(0, TIMING)
    axis.receive(0.0, OdriveCmd.SET_CONTROLLER_MODE, TORQUE_MODE)
    torque(axis, 0.01, 0.75)
    assert axis.output == 0.0 and axis.input_torque == 0.0 and axis.stats.ignored == 1
    axis.receive(0.02, OdriveCmd.SET_AXIS_STATE, ARM)
    assert axis.closed_loop and axis.output == 0.0


def test_idle_request_disarms_and_zeroes_the_output():
    axis = armed(0.1)
    torque(axis, 0.11, 0.375)
    (tr,) = axis.receive(0.12, OdriveCmd.SET_AXIS_STATE, od.set_axis_state(IDLE))
    assert (tr.old, tr.new, tr.cause) == (CLOSED, IDLE, "idle")
    assert axis.output == 0.0 and axis.axis_error == AxisError.NONE


def test_leaving_torque_mode_in_closed_loop_disarms():
    axis = armed(0.1)
    torque(axis, 0.11, 0.375)
    velocity = od.set_controller_mode(ControlMode.VELOCITY_CONTROL, InputMode.VEL_RAMP)
    (tr,) = axis.receive(0.12, OdriveCmd.SET_CONTROLLER_MODE, velocity)
    assert (tr.new, tr.cause) == (IDLE, "mode") and axis.output == 0.0
    assert AxisError.BAD_CONFIG in axis.axis_error


def test_unmodelled_states_change_nothing_and_are_counted():
    axis = armed(0.1)
    torque(axis, 0.11, 0.375)
    calib = od.set_axis_state(AxisState.FULL_CALIBRATION_SEQUENCE)
    assert axis.receive(0.12, OdriveCmd.SET_AXIS_STATE, calib) == []
    assert axis.closed_loop and axis.output == 0.375 and axis.stats.unsupported == 1


# ---------------------------------------------------------------- watchdog


def test_watchdog_trips_exactly_at_the_timeout_into_idle_with_the_error():
    axis = armed(0.1)
    assert axis.next_deadline() == 0.0  # the boot-time cyclic frames are still due
    axis.frames(0.1, 0.0, 0.0)
    torque(axis, 0.12, 0.5)
    assert axis.next_deadline() == pytest.approx(0.11)  # the next encoder frame
    axis.frames(0.12, 0.0, 0.0)
    assert axis.next_deadline() == pytest.approx(0.13)
    axis.frames(0.16, 0.0, 0.0)
    assert axis.next_deadline() == pytest.approx(0.17)  # the watchdog and an encoder frame
    assert axis.tick(0.1699) == []
    assert axis.output == 0.5
    (tr,) = axis.tick(0.2)  # a late tick: the trip is dated at its deadline
    assert (tr.old, tr.new, tr.cause) == (CLOSED, IDLE, "watchdog")
    assert tr.t == pytest.approx(0.17) and tr.since_s == pytest.approx(0.05)
    assert axis.axis_error == AxisError.WATCHDOG_TIMER_EXPIRED
    assert axis.axis_error == 0x1000000
    assert axis.output == 0.0
    assert axis.tick(0.3) == []  # tripped once, not again


def test_watchdog_counts_from_arming_and_each_torque_feeds_it():
    axis = armed(0.1)
    for k in range(1, 20):
        assert torque(axis, 0.1 + 0.04 * k, 0.1) == []  # 40 ms < 50 ms, forever fine
    assert axis.closed_loop
    (tr,) = axis.tick(0.1 + 0.04 * 19 + 0.05)
    assert tr.cause == "watchdog"


def test_watchdog_from_arming_when_no_torque_ever_comes():
    axis = armed(0.1)
    (tr,) = axis.tick(0.15)
    assert tr.cause == "watchdog" and tr.since_s == pytest.approx(0.05)


def test_a_torque_arriving_at_the_deadline_is_too_late():
    axis = armed(0.1)
    out = torque(axis, 0.15, 0.25)
    assert [tr.cause for tr in out] == ["watchdog"]
    assert axis.output == 0.0 and axis.stats.ignored == 1


def test_garbage_does_not_feed_the_watchdog():
    axis = armed(0.1)
    axis.receive(0.14, OdriveCmd.SET_INPUT_TORQUE, od.set_input_torque(0.1)[:4])
    (tr,) = axis.tick(0.15)
    assert tr.cause == "watchdog"


def test_watchdog_disabled_is_the_factory_behaviour():
    axis = OdriveAxis(0, OdriveTiming(enable_watchdog=False))
    axis.receive(0.0, OdriveCmd.SET_CONTROLLER_MODE, TORQUE_MODE)
    axis.receive(0.0, OdriveCmd.SET_AXIS_STATE, ARM)
    torque(axis, 0.0, 0.25)
    assert axis.tick(100.0) == [] and axis.output == 0.25


# ---------------------------------------------------------------- errors latch


def test_errors_latch_until_clear_errors_then_arm_again():
    axis = armed(0.1)
    axis.tick(0.2)
    assert axis.axis_error == AxisError.WATCHDOG_TIMER_EXPIRED
    (tr,) = axis.receive(0.3, OdriveCmd.SET_AXIS_STATE, ARM)
    assert (tr.new, tr.cause) == (IDLE, "refused") and not axis.closed_loop
    assert axis.axis_error == AxisError.WATCHDOG_TIMER_EXPIRED  # refusal adds nothing
    assert axis.receive(0.31, OdriveCmd.CLEAR_ERRORS, od.clear_errors()) == []
    assert axis.axis_error == AxisError.NONE and axis.axis_state is IDLE  # cleared, not armed
    (tr,) = axis.receive(0.32, OdriveCmd.SET_AXIS_STATE, ARM)
    assert tr.new is CLOSED


def test_estop_latches_and_disarms_in_any_state_whatever_its_length():
    axis = armed(0.1)
    torque(axis, 0.11, 0.375)
    (tr,) = axis.receive(0.12, OdriveCmd.ESTOP, od.estop())
    assert (tr.old, tr.new, tr.cause) == (CLOSED, IDLE, "estop")
    assert axis.axis_error == AxisError.ESTOP_REQUESTED == 0x2000000
    assert axis.output == 0.0
    idle = OdriveAxis(0, TIMING)
    (tr,) = idle.receive(0.0, OdriveCmd.ESTOP, b"\x01")
    assert (tr.old, tr.new) == (IDLE, IDLE) and idle.axis_error == AxisError.ESTOP_REQUESTED
    (tr,) = idle.receive(0.01, OdriveCmd.SET_AXIS_STATE, ARM)
    assert tr.cause == "refused"


# ---------------------------------------------------------------- cyclic frames


def collect(axis: OdriveAxis, until: float, step: float = 0.001) -> list[tuple[float, od.Frame]]:
    out = []
    for k in range(round(until / step) + 1):
        t = k * step
        out.extend((t, frame) for frame in axis.frames(t, 1.25, -0.5))
    return out


def test_heartbeat_and_encoder_rates_on_a_fixed_grid():
    axis = OdriveAxis(2, TIMING)
    sent = collect(axis, 1.0)
    beats = [t for t, f in sent if f.arbitration_id == od.frame_id(2, OdriveCmd.HEARTBEAT)]
    encs = [
        t for t, f in sent if f.arbitration_id == od.frame_id(2, OdriveCmd.GET_ENCODER_ESTIMATES)
    ]
    assert len(beats) == 11 and len(encs) == 101  # 0, 0.1, ..., 1.0 and 0, 0.01, ..., 1.0
    assert beats == pytest.approx([0.1 * k for k in range(11)])
    assert encs == pytest.approx([0.01 * k for k in range(101)])
    assert len(sent) == 112  # nothing else, or the counts above check nothing


def test_cyclic_frames_carry_the_state_and_the_given_estimates():
    axis = armed(0.0, node_id=2)
    (hb, enc) = axis.frames(0.0, 1.25, -0.5)
    assert hb.arbitration_id == od.frame_id(2, OdriveCmd.HEARTBEAT)
    assert od.parse_heartbeat(hb.data) == (AxisError.NONE, CLOSED, 0, True)
    assert od.parse_encoder_estimates(enc.data) == (1.25, -0.5)
    (hb,) = [f for f in axis.frames(0.1, 0.0, 0.0) if f.arbitration_id & 0x1F == 1]
    # The watchdog (due at 0.05) ran before the heartbeat was built.
    assert od.parse_heartbeat(hb.data)[:2] == (AxisError.WATCHDOG_TIMER_EXPIRED, IDLE)


def test_a_late_call_sends_one_frame_and_keeps_the_grid():
    axis = OdriveAxis(0, TIMING)
    axis.frames(0.0, 0.0, 0.0)
    assert axis.due(0.35) == (OdriveCmd.HEARTBEAT, OdriveCmd.GET_ENCODER_ESTIMATES)
    assert len(axis.frames(0.35, 0.0, 0.0)) == 2
    assert axis.due(0.35) == ()
    assert axis.due(0.3599) == ()
    assert axis.due(0.36) == (OdriveCmd.GET_ENCODER_ESTIMATES,)
    assert OdriveCmd.HEARTBEAT not in axis.due(0.3999) and OdriveCmd.HEARTBEAT in axis.due(0.4)


def test_rate_zero_disables_a_message():
    axis = OdriveAxis(0, OdriveTiming(encoder_rate_s=0.0))
    assert [f.arbitration_id for _, f in collect(axis, 0.25, 0.01)] == [1, 1, 1]


def test_default_rates_are_the_dbc_cycle_times():
    db = cantools.database.load_file(str(ROOT / "dbc" / "odrive-cansimple.dbc"))
    defaults = OdriveTiming()
    assert defaults.heartbeat_rate_s * 1000 == db.get_message_by_name("Heartbeat").cycle_time
    encoder = db.get_message_by_name("Get_Encoder_Estimates").cycle_time
    assert defaults.encoder_rate_s * 1000 == encoder


# ---------------------------------------------------------------- garbage


@pytest.mark.parametrize(
    ("cmd", "data", "reason"),
    [
        (OdriveCmd.SET_INPUT_TORQUE, b"\x00\x00\x80\x3f", "DlcError"),  # 4-byte torque
        (OdriveCmd.SET_INPUT_TORQUE, struct.pack("<f4x", math.nan), "SignalValueError"),
        (OdriveCmd.SET_AXIS_STATE, od.set_axis_state(99), "SignalValueError"),
        (OdriveCmd.SET_AXIS_STATE, bytes(3), "DlcError"),
        (OdriveCmd.SET_CONTROLLER_MODE, od.set_controller_mode(1, 42), "SignalValueError"),
        (OdriveCmd.CLEAR_ERRORS, b"", "DlcError"),
    ],
)
def test_garbage_is_counted_and_changes_nothing(cmd, data, reason):
    axis = armed(0.1)
    torque(axis, 0.11, 0.375)
    before = (axis.axis_state, axis.axis_error, axis.output, axis.control_mode, axis.input_mode)
    assert axis.receive(0.12, cmd, data) == []
    assert axis.stats.rejected == {reason: 1} and axis.stats.garbage == 1
    after = (axis.axis_state, axis.axis_error, axis.output, axis.control_mode, axis.input_mode)
    assert after == before


def test_unknown_commands_and_other_nodes_are_counted_not_raised():
    axis = OdriveAxis(3, TIMING)
    assert axis.receive(0.0, 0x1F, b"\xff" * 8) == []
    assert axis.receive(0.0, OdriveCmd.HEARTBEAT, od.heartbeat(0, IDLE)) == []
    assert axis.stats.unknown == 2
    assert axis.receive_frame(0.0, od.frame_id(4, OdriveCmd.ESTOP), b"") == []
    assert axis.stats.other_node == 1 and axis.axis_error == AxisError.NONE
    assert axis.receive_frame(0.0, 0x1234, b"") == []
    assert axis.stats.rejected == {"UnknownIdError": 1}
    (tr,) = axis.receive_frame(0.0, od.frame_id(3, OdriveCmd.ESTOP), b"")
    assert tr.cause == "estop"


def test_invalid_construction_is_refused():
    with pytest.raises(ProtocolError):
        OdriveAxis(64, TIMING)
    with pytest.raises(ValueError):
        OdriveTiming(watchdog_timeout_s=0.0)
    with pytest.raises(ValueError):
        OdriveTiming(heartbeat_rate_s=math.nan)


def test_time_must_not_go_backwards():
    axis = armed(0.1)
    with pytest.raises(ValueError, match="backwards"):
        axis.tick(0.05)


def test_the_torque_applied_is_the_float32_that_went_over_the_bus():
    axis = armed(0.1)
    torque(axis, 0.11, 0.3)
    assert axis.output == struct.unpack("<f", struct.pack("<f", 0.3))[0] != 0.3
