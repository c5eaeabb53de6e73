"""The pure parts of ``dadhil check``, fed by hand (no clock), and the shell's disarm.

The ODrive link is checked against the emulator's axis model
(:class:`firmware_sim.odrive.OdriveAxis`) as the other side of the protocol.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import can
import cantools
import pytest

from dadhil.app.check_jog import (
    BusSession,
    GapModel,
    check_jog_limits,
    drive_link,
    estimate_gap,
    excess_model,
    judge_gap,
    judge_preload,
    judge_sign,
    still,
)
from dadhil.app.check_passive import (
    CheckError,
    Tally,
    axis_error_names,
    check_profile,
    judge_axis,
    judge_drive,
    judge_e2e,
    judge_other_controller,
    judge_passive,
    judge_rate,
)
from dadhil.app.verdict import (
    Verdict,
    overall,
)
from dadhil.config import load_scenario
from dadhil.protocol import odrive as od
from dadhil.protocol.codec import Codec
from dadhil.protocol.odrive import AxisError, AxisState, OdriveCmd
from dadhil.protocol.values import ControllerState, DriveMode, DriveState
from firmware_sim.odrive import OdriveAxis, OdriveTiming

PAPER = load_scenario("paper")
ODRIVE = PAPER.with_drive(profile="odrive")
CODEC = Codec.load()
ODRIVE_DBC = Path(__file__).resolve().parents[2] / "dbc" / "odrive-cansimple.dbc"


def test_rate_not_heard_names_the_drive_and_the_bitrate() -> None:
    item = judge_rate("DRV2_STATUS", 0, 2.0, 0.01, 1_000_000)
    assert item.verdict is Verdict.FAIL
    assert "drive 2 powered" in item.advice and "1 Mbit/s" in item.advice


@pytest.mark.parametrize(("count", "verdict"), [(200, "PASS"), (170, "WARN"), (80, "FAIL")])
def test_rate_against_dbc_cycle(count: int, verdict: str) -> None:
    assert judge_rate("DRV1_STATUS", count, 2.0, 0.01, 1_000_000).verdict.value == verdict


def test_a_second_controller_fails() -> None:
    assert judge_other_controller([]).verdict is Verdict.PASS
    item = judge_other_controller([2, 2])
    assert item.verdict is Verdict.FAIL and "RUNNING" in item.value


def test_e2e_crc_fails_and_counter_jump_warns() -> None:
    assert judge_e2e({"crc": 1, "counter_jump": 0}).verdict is Verdict.FAIL
    assert judge_e2e({"crc": 0, "counter_jump": 2}).verdict is Verdict.WARN
    assert judge_e2e({"crc": 0, "counter_jump": 0}).verdict is Verdict.PASS


def test_drive_fault_names_its_bits() -> None:
    item = judge_drive(1, 3, 1 | 4)
    assert item.verdict is Verdict.FAIL and "TIMEOUT|ESTOP" in item.advice
    assert judge_drive(2, 1, 0).verdict is Verdict.PASS
    assert judge_drive(2, 2, 0).verdict is Verdict.FAIL  # ARMED with no controller of ours


def test_sign_fails_naming_the_wrong_drive() -> None:
    assert judge_sign(1, +0.04, 0.2).verdict is Verdict.PASS
    assert judge_sign(2, -0.03, 0.2).verdict is Verdict.PASS
    bad = judge_sign(1, -0.04, 0.2)
    assert bad.verdict is Verdict.FAIL and "drive 1" in bad.advice
    bad2 = judge_sign(2, +0.03, 0.2)
    assert bad2.verdict is Verdict.FAIL and "drive 2" in bad2.advice
    assert judge_sign(1, 1e-5, 0.2).verdict is Verdict.FAIL  # no motion is no evidence


def test_gap_estimator_recovers_a_synthetic_flight() -> None:
    model = GapModel.of(PAPER, 0.05)
    alpha = 0.02
    flight = math.sqrt(4 * alpha / model.rotor_accel)
    times = [k * 1e-3 for k in range(1, 45)]
    excess = [excess_model(model, flight, t) for t in times]
    assert max(excess) > 1e-3, "or this test checks nothing"
    got, tf = estimate_gap(model, times, excess)
    assert tf == pytest.approx(flight, abs=1e-4)
    assert got == pytest.approx(alpha, rel=0.02)


def test_gap_verdict_against_the_scenario() -> None:
    assert judge_gap([0.024, 0.025, 0.026], 0.02, 0.5).verdict is Verdict.PASS
    bad = judge_gap([0.044, 0.045, 0.046], 0.02, 0.5)
    assert bad.verdict is Verdict.FAIL and "backlash gap" in bad.advice
    assert judge_gap([], 0.02, 0.5).verdict is Verdict.SKIP


def test_preload_the_bias_must_hold() -> None:
    assert judge_preload({0.05: True, 0.025: True, 0.0125: False}, 0.05).verdict is Verdict.PASS
    assert judge_preload({0.05: False, 0.025: True}, 0.05).verdict is Verdict.FAIL


def test_still_is_about_chatter() -> None:
    q = 2 * math.pi / 16384
    assert still([0.1 + (k % 2) * q for k in range(100)], q)
    assert not still([0.1 + (k % 2) * 10 * q for k in range(100)], q)


def test_jog_limits_refused_before_sending() -> None:
    with pytest.raises(CheckError, match="--torque-limit NM and --envelope-rad"):
        check_jog_limits(PAPER, None, 0.2)
    with pytest.raises(CheckError, match="drive limit"):
        check_jog_limits(PAPER, 0.6, 0.2)
    with pytest.raises(CheckError, match="gravity"):
        check_jog_limits(PAPER, 0.001, 0.2)
    assert check_jog_limits(PAPER, 0.05, 0.2).torque_nm == 0.05


def test_overall_fails_on_any_fail_only() -> None:
    items = [judge_drive(1, 1, 0), judge_drive(2, 0, 0)]  # PASS, WARN
    assert overall(items) is Verdict.PASS
    assert overall([*items, judge_sign(1, -0.04, 0.2)]) is Verdict.FAIL


# ------------------------------------------------------------------ the odrive profile


def test_odrive_cycle_times_are_the_dbc_s_and_the_emulator_s() -> None:
    db = cantools.database.load_file(str(ODRIVE_DBC))
    assert db.get_message_by_name("Heartbeat").cycle_time == od.HEARTBEAT_CYCLE_S * 1e3
    estimates = db.get_message_by_name("Get_Encoder_Estimates").cycle_time
    assert estimates == od.ENCODER_ESTIMATES_CYCLE_S * 1e3
    assert OdriveTiming().heartbeat_rate_s == od.HEARTBEAT_CYCLE_S
    assert OdriveTiming().encoder_rate_s == od.ENCODER_ESTIMATES_CYCLE_S


def test_rate_allows_one_frame_at_the_window_s_edges() -> None:
    # 0.5 s of a 10 Hz heartbeat holds 4 to 6 frames, whatever the phase.
    for count in (4, 5, 6):
        assert judge_rate("ENC_POS", count, 0.5, 0.1, 1_000_000).verdict is Verdict.PASS
    assert judge_rate("ENC_POS", 3, 0.5, 0.1, 1_000_000).verdict is Verdict.WARN


def _msg(fid: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False)


def _listen_odrive(frames: list[can.Message], window_s: float = 1.0):
    tally = Tally(CODEC, ODRIVE, 1_000_000)
    for m in frames:
        tally.add(m)
    return tally.observation(window_s)


def _odrive_rig_frames(
    error1: int = 0, state2: int = AxisState.IDLE, enc_hz: int = 1000
) -> list[can.Message]:
    """One second of a rig: ENC_POS at 1 kHz, both axes' Heartbeat at 10 Hz, estimates 100 Hz."""
    enc = CODEC.encoder("ENC_POS", saturate=True)
    out = [_msg(enc.frame_id, enc.pack(1000 + k % 2, 0.0, 0)) for k in range(enc_hz)]
    for node, err, st in ((1, error1, AxisState.IDLE), (2, 0, state2)):
        beat = od.heartbeat(err, st)
        out += [_msg(od.frame_id(node, OdriveCmd.HEARTBEAT), beat) for _ in range(10)]
        est = od.encoder_estimates(0.1, 0.0)
        out += [_msg(od.frame_id(node, OdriveCmd.GET_ENCODER_ESTIMATES), est) for _ in range(100)]
    return out


def test_passive_odrive_rig_passes_in_odrive_terms() -> None:
    obs = _listen_odrive(_odrive_rig_frames())
    items = {i.name: i for i in judge_passive(obs, CODEC, ODRIVE)}
    assert obs.axes[1].heartbeats == 10 and obs.axes[2].estimates == 100, "or this checks nothing"
    assert "DRV1_STATUS" not in items and "DRV1 Heartbeat" in items
    for name in ("ENC_POS", "DRV1 Heartbeat", "DRV2 Heartbeat", "DRV1 state", "DRV2 state"):
        assert items[name].verdict is Verdict.PASS, items[name]
    assert "ODrive default 10 Hz" in items["DRV1 Heartbeat"].value
    assert items["DRV2 encoder estimates"].verdict is Verdict.PASS
    assert items["E2E"].verdict is Verdict.PASS  # ENC_POS, still E2E protected
    assert items["other controller"].verdict is Verdict.PASS


def test_the_encoder_is_judged_against_the_loop_rate() -> None:
    """A rig run at 250 Hz (``--rate 250``) sends ENC_POS at 250 Hz: that passes against
    the loop rate, and the DBC's nominal 1 kHz would be a FAIL at that rate."""
    frames, quarter = _odrive_rig_frames(), _odrive_rig_frames(enc_hz=250)
    slow = ODRIVE.with_rate_option(250)
    item = {i.name: i for i in judge_passive(_listen_odrive(quarter), CODEC, slow)}["ENC_POS"]
    assert item.verdict is Verdict.PASS and item.value == "250.0 Hz (loop 250 Hz)", item
    at_1k = {i.name: i for i in judge_passive(_listen_odrive(quarter), CODEC, ODRIVE)}["ENC_POS"]
    assert at_1k.verdict is Verdict.FAIL and "(DBC 1000 Hz)" in at_1k.value
    fast = {i.name: i for i in judge_passive(_listen_odrive(frames), CODEC, slow)}["ENC_POS"]
    assert fast.verdict is Verdict.FAIL and "400% of its loop rate" in fast.advice


def test_passive_odrive_axis_error_names_its_flags_and_the_reset() -> None:
    err = int(AxisError.WATCHDOG_TIMER_EXPIRED | AxisError.ESTOP_REQUESTED)
    obs = _listen_odrive(_odrive_rig_frames(error1=err))
    item = judge_axis(1, obs.axes[1], "can1")
    assert item.verdict is Verdict.FAIL
    assert "WATCHDOG_TIMER_EXPIRED|ESTOP_REQUESTED" in item.advice
    assert "cansend can1 038#00" in item.advice and "clear_errors" in item.advice


def test_passive_odrive_closed_loop_and_startup() -> None:
    obs = _listen_odrive(_odrive_rig_frames(state2=AxisState.CLOSED_LOOP_CONTROL))
    assert judge_axis(2, obs.axes[2]).verdict is Verdict.FAIL
    obs = _listen_odrive(_odrive_rig_frames(state2=AxisState.MOTOR_CALIBRATION))
    assert judge_axis(2, obs.axes[2]).verdict is Verdict.WARN


def test_passive_odrive_silent_axis_and_no_estimates() -> None:
    frames = [
        m for m in _odrive_rig_frames() if od.split_id(m.arbitration_id)[0] != 2
    ]  # node 2 silent
    frames = [m for m in frames if m.arbitration_id != od.frame_id(1, 0x09)]  # no estimates
    items = {i.name: i for i in judge_passive(_listen_odrive(frames), CODEC, ODRIVE)}
    assert items["DRV2 Heartbeat"].verdict is Verdict.FAIL
    assert "node ID 2" in items["DRV2 Heartbeat"].advice
    assert items["DRV2 state"].verdict is Verdict.SKIP
    assert items["DRV1 encoder estimates"].verdict is Verdict.SKIP  # informative only


def test_passive_odrive_another_controller_commanding_our_axes_fails() -> None:
    torque = _msg(od.frame_id(2, OdriveCmd.SET_INPUT_TORQUE), od.set_input_torque(0.01))
    other = _msg(od.frame_id(5, OdriveCmd.SET_INPUT_TORQUE), od.set_input_torque(0.01))
    obs = _listen_odrive([*_odrive_rig_frames(), torque, torque, other])
    items = {i.name: i for i in judge_passive(obs, CODEC, ODRIVE)}
    item = items["other controller"]
    assert item.verdict is Verdict.FAIL and "2 ODrive commands" in item.value


def test_passive_odrive_malformed_heartbeat_fails() -> None:
    bad = _msg(od.frame_id(1, OdriveCmd.HEARTBEAT), b"\x00" * 4)
    obs = _listen_odrive([*_odrive_rig_frames(), bad])
    items = {i.name: i for i in judge_passive(obs, CODEC, ODRIVE)}
    assert items["DRV1 Heartbeat"].verdict is Verdict.FAIL
    assert items["E2E"].verdict is Verdict.PASS  # CAN Simple has no E2E to blame


def test_axis_error_names_keeps_unnamed_bits() -> None:
    assert axis_error_names(0) == "NONE"
    assert axis_error_names(0x8 | 0x80) == "MISSING_ESTIMATE|0x80"


def test_odrive_nodes_that_hold_a_dbc_message_are_refused() -> None:
    check_profile(ODRIVE, CODEC)
    with pytest.raises(CheckError, match=r"drive.odrive_node1 = 8 .*DRV1_CMD"):
        check_profile(PAPER.with_drive(profile="odrive", odrive_node1=8), CODEC)


def _deliver(axes: dict[int, OdriveAxis], t: float, frames) -> None:
    for f in frames:
        node, cmd = od.split_id(f.arbitration_id)
        if node in axes:  # not the controller's heartbeat
            axes[node].receive(t, cmd, f.data)


def _beats(session: BusSession, axes: dict[int, OdriveAxis], t: float) -> None:
    for axis in axes.values():
        for f in axis.frames(t, 0.0, 0.0):
            session._frame(can.Message(arbitration_id=f.arbitration_id, data=f.data))


class _Sent:
    """A bus that keeps what the jog's session sends."""

    def __init__(self) -> None:
        self.frames: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.frames.append(msg)

    def take(self) -> list[can.Message]:
        out, self.frames = self.frames, []
        return out


def _odrive_session(nodes: tuple[int, int] = (1, 2)) -> tuple[BusSession, _Sent]:
    bus = _Sent()
    scenario = ODRIVE.with_drive(odrive_node1=nodes[0], odrive_node2=nodes[1])
    return BusSession(bus, CODEC, scenario), bus  # type: ignore[arg-type]


def test_the_jog_arms_streams_and_disarms_an_emulated_odrive_axis() -> None:
    session, bus = _odrive_session()
    link = session.link
    axes = {n: OdriveAxis(n) for n in (1, 2)}
    session.cycle(None, None)  # INIT: IDLE asked, zero torques
    _deliver(axes, 0.0, bus.take())
    _beats(session, axes, 0.0)
    assert link.state == [DriveState.IDLE, DriveState.IDLE]
    t = 0.001
    session.cycle(0.04, None)  # drive 1 armed, its torque applies at once
    _deliver(axes, t, bus.take())
    assert axes[1].closed_loop and axes[1].output == pytest.approx(0.04)
    assert not axes[2].closed_loop
    session.cycle(0.03, None)
    again = bus.take()  # (within 100 ms of the last heartbeat: no heartbeat)
    assert [od.split_id(m.arbitration_id)[1] for m in again] == [OdriveCmd.SET_INPUT_TORQUE] * 2
    for k in range(1, 80):  # every cycle feeds the 50 ms watchdog
        session.cycle(0.03, 0.01)
        _deliver(axes, t + k * 1e-3, bus.take())
    assert axes[1].closed_loop and axes[2].closed_loop
    assert axes[1].axis_error == AxisError.NONE, "the torque stream fed the watchdog"
    assert axes[2].output == pytest.approx(0.01)
    _beats(session, axes, 0.1)
    assert link.armed and link.again() == []  # both report what they were asked
    session.cycle(None, None)
    _deliver(axes, 0.101, bus.take())
    assert not axes[1].closed_loop and not axes[2].closed_loop
    assert all(a.axis_error == AxisError.NONE for a in axes.values())  # IDLE latches nothing


def test_the_jog_asks_an_odrive_axis_again_with_the_heartbeat_until_reported() -> None:
    session, bus = _odrive_session()
    session.cycle(0.0, None)
    bus.take()
    link = session.link
    link.report(0, od.heartbeat(0, AxisState.IDLE))
    session.heartbeat(ControllerState.READY)
    cmds = [od.split_id(m.arbitration_id) for m in bus.take()[1:]]  # after CTRL_HEARTBEAT
    assert cmds == [(1, OdriveCmd.SET_CONTROLLER_MODE), (1, OdriveCmd.SET_AXIS_STATE)]
    link.report(0, od.heartbeat(0, AxisState.CLOSED_LOOP_CONTROL))
    assert link.again() == []


def test_the_jog_stops_on_an_odrive_fault_naming_it_and_estops_each_axis() -> None:
    session, _bus = _odrive_session((3, 4))
    session._frame(
        can.Message(
            arbitration_id=od.frame_id(4, OdriveCmd.HEARTBEAT),
            data=od.heartbeat(0x2000000, AxisState.IDLE),
        )
    )
    link = session.link
    assert link.state[1] is DriveState.FAULT
    assert link.detail[1] == "DRV2 (ODrive node 4) axis error 0x2000000 (ESTOP_REQUESTED)"
    ids = [f.arbitration_id for f in link.profile.estop_frames()]
    assert ids == [od.frame_id(3, OdriveCmd.ESTOP), od.frame_id(4, OdriveCmd.ESTOP)]
    session._frame(can.Message(arbitration_id=od.frame_id(4, OdriveCmd.HEARTBEAT), data=b"\x01"))
    assert session.malformed == 1 and link.state[1] is DriveState.FAULT  # the state is kept


def test_the_jog_disables_and_commands_native_drives() -> None:
    bus = _Sent()
    session = BusSession(bus, CODEC, PAPER)  # type: ignore[arg-type]
    session.cycle(0.02, None)
    rx = CODEC.receiver(None)
    decoded = [rx.unpack(m.arbitration_id, m.data) for m in bus.take()]
    assert decoded[0][0] == "DRV1_CMD" and decoded[0][1][1] == DriveMode.TORQUE
    assert decoded[0][1][0] == pytest.approx(0.02, abs=1e-4)
    assert decoded[1][0] == "DRV2_CMD" and decoded[1][1][1] == DriveMode.DISABLE
    # the mode travels in the commands: nothing asked apart, then the first heartbeat
    assert [name for name, _ in decoded[2:]] == ["CTRL_HEARTBEAT"]


@pytest.mark.parametrize("stuck", [True, False])
def test_disarm_estops_an_axis_that_stays_in_closed_loop(stuck: bool) -> None:
    """The shell's disarm over python-can's virtual bus: IDLE first, Estop only if stuck."""
    channel = f"check-disarm-{stuck}-{time.monotonic_ns()}"
    with (
        can.Bus(interface="virtual", channel=channel) as ours,
        can.Bus(interface="virtual", channel=channel) as rig,
    ):
        link = drive_link(ODRIVE.drive, CODEC)
        session = BusSession(ours, CODEC, ODRIVE, link)
        link.requests(DriveMode.TORQUE, DriveMode.TORQUE)  # both were armed by the jog
        state = AxisState.CLOSED_LOOP_CONTROL if stuck else AxisState.IDLE
        for index in (0, 1):
            link.report(index, od.heartbeat(0, state))
        t0 = time.monotonic()
        session.disarm()
        took = time.monotonic() - t0
        heard = []
        while (m := rig.recv(0)) is not None:
            heard.append(m.arbitration_id)
    idle = od.frame_id(1, OdriveCmd.SET_AXIS_STATE)
    assert idle in heard, "or this test checks nothing"
    estops = {od.frame_id(n, OdriveCmd.ESTOP) for n in (1, 2)}
    if stuck:
        assert estops <= set(heard) and CODEC.frame_id("ESTOP") in heard
        assert took >= link.profile.confirm_s - 0.01  # waited for the next Heartbeats
    else:
        assert not estops & set(heard)
        assert took < link.profile.confirm_s


def test_encoder_estimates_are_required_at_the_loop_rate_when_they_are_the_reading() -> None:
    from dadhil.app.check_passive import AxisObservation, judge_estimates

    window = 2.0
    default_rate = AxisObservation(node_id=1, estimates=200)  # the firmware's 10 ms
    informative = judge_estimates(1, default_rate, window)
    assert informative.verdict is Verdict.PASS
    assert judge_estimates(1, AxisObservation(node_id=1), window).verdict is Verdict.SKIP
    # The controller reads them (drive.angle_source = motor): every 1 ms period.
    slow = judge_estimates(1, default_rate, window, needed_period_s=0.001)
    assert slow.verdict is Verdict.FAIL
    assert "encoder_msg_rate_ms = 1" in slow.advice
    silent = judge_estimates(2, AxisObservation(node_id=2), window, needed_period_s=0.001)
    assert silent.verdict is Verdict.FAIL and "angle_source" in silent.advice
    on_time = judge_estimates(1, AxisObservation(node_id=1, estimates=2000), window, 10**6, 0.001)
    assert on_time.verdict is Verdict.PASS
