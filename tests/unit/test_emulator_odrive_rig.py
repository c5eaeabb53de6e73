"""The emulator's core with the odrive profile (Rig(profile="odrive")), fed CAN Simple by hand.

Frames go in with the rig's plant time (lockstep: ``k * period``; realtime:
the sub-step ``advance_to`` reached); what comes out is decoded with dadhil's
own codecs (``dadhil.protocol.odrive`` for the axes, the DBC for ENC_POS).
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import can
import numpy as np
import pytest

from dadhil.config import FaultConfig, Scenario, load_scenario
from dadhil.errors import ConfigError
from dadhil.protocol import odrive as od
from dadhil.protocol.codec import Codec
from dadhil.protocol.encoder import TWO_PI
from dadhil.protocol.frame import Frame
from dadhil.protocol.odrive import AxisError, AxisState, ControlMode, InputMode, OdriveCmd
from dadhil.protocol.values import ControllerState
from firmware_sim.__main__ import build_parser, main, resolve_drives
from firmware_sim.emulator import Emulator
from firmware_sim.plant import PeriodStepper, S, initial_state, plant_params
from firmware_sim.profiles import check_profile
from firmware_sim.rig import Rig
from firmware_sim.summary import EmulatorSummary, RigCounts

CODEC = Codec.load()
NODES = (1, 2)
ENC_POS = CODEC.frame_id("ENC_POS")


def scenario(faults: tuple[FaultConfig, ...] = ()) -> Scenario:
    return dataclasses.replace(load_scenario("paper"), faults=faults)


def f32(torque: float) -> float:
    """The torque an axis decodes: Set_Input_Torque carries a float32."""
    return od.parse_set_input_torque(od.set_input_torque(torque))


class Client:
    """Plays an ODrive master: CAN Simple frames in, the rig's frames decoded."""

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        self.enc = CODEC.receiver(messages=["ENC_POS"])

    def send(self, node: int, cmd: OdriveCmd, data: bytes) -> bool:
        return self.rig.receive(od.frame_id(node, cmd), data)

    def arm(self, node: int) -> None:
        """The ODrive sequence: torque control with passthrough input, then closed loop."""
        modes = od.set_controller_mode(ControlMode.TORQUE_CONTROL, InputMode.PASSTHROUGH)
        self.send(node, OdriveCmd.SET_CONTROLLER_MODE, modes)
        self.send(node, OdriveCmd.SET_AXIS_STATE, od.set_axis_state(AxisState.CLOSED_LOOP_CONTROL))

    def torques(self, t1: float, t2: float) -> tuple[float, float]:
        """One Set_Input_Torque per node (a lockstep pair); the torques the axes decode."""
        for node, torque in zip(NODES, (t1, t2), strict=True):
            self.send(node, OdriveCmd.SET_INPUT_TORQUE, od.set_input_torque(torque))
        return f32(t1), f32(t2)

    def nan_torques(self) -> None:
        """A pair the axes reject (NaN): it ticks the lockstep clock, never the watchdog."""
        nan = bytes.fromhex("0000c07f00000000")  # float32 NaN, bytes 4..7 unused
        assert math.isnan(np.frombuffer(nan[:4], "<f4")[0])
        for node in NODES:
            self.send(node, OdriveCmd.SET_INPUT_TORQUE, nan)

    def read(self, frames: list[Frame]) -> dict[tuple[str, int], Any]:
        """Decoded frames keyed by (kind, node): ("ENC_POS", 0), ("Heartbeat", 1), ..."""
        out: dict[tuple[str, int], Any] = {}
        for f in frames:
            if f.arbitration_id == ENC_POS:
                self.enc.reset("ENC_POS")  # the tests skip periods: CRC and values only
                out["ENC_POS", 0] = self.enc.unpack(f.arbitration_id, f.data)[1]
                continue
            node, cmd = od.split_id(f.arbitration_id)
            if cmd == OdriveCmd.HEARTBEAT:
                out["Heartbeat", node] = od.parse_heartbeat(f.data, f.arbitration_id)
            elif cmd == OdriveCmd.GET_ENCODER_ESTIMATES:
                out["Estimates", node] = od.parse_encoder_estimates(f.data, f.arbitration_id)
            else:
                raise AssertionError(f"unexpected frame 0x{f.arbitration_id:03X}")
        return out


def odrive_rig(lockstep: bool = True, **kwargs: object) -> tuple[Rig, Client]:
    rig = Rig(scenario(), CODEC, lockstep=lockstep, profile="odrive", **kwargs)  # type: ignore[arg-type]
    return rig, Client(rig)


# --------------------------------------------------------------------------- arming, release


def test_arming_by_the_odrive_sequence_and_release_when_both_axes_are_closed_loop():
    rig, client = odrive_rig()
    assert rig.release_mode == "armed"  # the profile's default
    x0 = rig.x.copy()
    seen = client.read(rig.boundary())
    assert seen["Heartbeat", 1].axis_state is AxisState.IDLE
    assert seen["Heartbeat", 1].axis_error is AxisError.NONE
    # Closed loop in the power-up modes (position control) is refused and latched.
    client.send(1, OdriveCmd.SET_AXIS_STATE, od.set_axis_state(AxisState.CLOSED_LOOP_CONTROL))
    assert rig.axes[0].axis_state is AxisState.IDLE
    assert rig.axes[0].axis_error is AxisError.BAD_CONFIG
    client.send(1, OdriveCmd.CLEAR_ERRORS, od.clear_errors())
    client.arm(1)
    assert rig.axes[0].closed_loop and not rig.axes[1].closed_loop
    for _ in range(20):
        client.torques(0.3, 0.0)
        rig.step_period()
    # One axis armed is not "armed": the brake holds, the plant is not integrated.
    assert not rig.released and np.array_equal(rig.x, x0)
    client.arm(2)
    client.torques(0.3, 0.05)
    rig.step_period()
    assert rig.released
    assert rig.summary().released_at_s == pytest.approx(0.020)
    assert not np.array_equal(rig.x, x0)
    for _ in range(79):
        client.torques(0.05, 0.05)
        frames = rig.step_period()
    assert rig.t == pytest.approx(0.100)
    seen = client.read(frames)
    for node in NODES:
        beat = seen["Heartbeat", node]
        assert beat.axis_state is AxisState.CLOSED_LOOP_CONTROL
        assert beat.axis_error is AxisError.NONE
    assert [(tr.node_id, tr.cause) for tr in rig.axis_transitions] == [
        (1, "refused"),
        (1, "arm"),
        (2, "arm"),
    ]
    axes = rig.summary().axes
    assert axes["DRV1"].state is AxisState.CLOSED_LOOP_CONTROL
    assert axes["DRV1"].trips["refused"] == 1 and axes["DRV2"].trips["refused"] == 0


def test_release_in_realtime_is_the_sub_step_of_the_second_arming():
    rig, client = odrive_rig(lockstep=False)
    rig.boundary()
    rig.advance_to(13)
    client.arm(2)
    rig.advance_to(37)
    assert not rig.released
    client.arm(1)
    assert rig.released
    assert rig.summary().released_at_s == pytest.approx(37 * rig.dt)


def test_the_running_release_still_hears_the_controllers_heartbeat_with_the_odrive_profile():
    """The brake is the rig's fixture, not the drives' protocol: dadhil's controller
    announces RUNNING with its CTRL_HEARTBEAT on either profile, and the rig lets go."""
    rig = Rig(scenario(), CODEC, lockstep=False, profile="odrive", release="running")
    hb = CODEC.encoder("CTRL_HEARTBEAT")
    assert rig.receives(hb.frame_id)
    rig.receive(hb.frame_id, hb.pack(int(ControllerState.READY)))
    assert not rig.released
    rig.receive(hb.frame_id, hb.pack(int(ControllerState.RUNNING)))
    assert rig.released


def test_dadhil_faults_and_clashing_nodes_are_refused_with_the_odrive_profile():
    drive_fault = FaultConfig(kind="drive_fault", fault="OVERTEMP", start_s=1.0)
    with pytest.raises(ConfigError, match="drive_fault"):
        Rig(scenario((drive_fault,)), CODEC, lockstep=True, profile="odrive")
    drop = FaultConfig(kind="drop", message="DRV1_CMD", probability=0.5)
    with pytest.raises(ConfigError, match="DRV1_CMD"):
        check_profile("odrive", release="armed", faults=(drop,))
    check_profile("odrive", release="armed", faults=(dataclasses.replace(drop, message="ENC_POS"),))
    with pytest.raises(ConfigError, match="ENC_POS"):  # node 12 holds 0x181
        check_profile("odrive", release="armed", odrive_nodes=(1, 12), codec=CODEC)
    with pytest.raises(ConfigError, match="distinct"):
        check_profile("odrive", release="armed", odrive_nodes=(3, 3))
    with pytest.raises(ConfigError, match="profile"):
        check_profile("vesc", release="armed")


# --------------------------------------------------------------------------- torque path


def test_torque_reaches_the_plant_only_in_closed_loop_through_the_same_drive_dynamics():
    sc = scenario()
    rig, client = odrive_rig(release="start")  # the plant runs from t = 0
    ref = PeriodStepper(
        initial_state(sc.plant, sc.drive, sc.preload_nm),
        plant_params(sc.plant, sc.drive),
        sc.period_s,
        sc.loop.command_delay_s,
    )
    rig.boundary()
    for _ in range(20):  # IDLE: the torques are ignored (counted), the drives give zero
        client.torques(0.3, 0.05)
        rig.step_period()
        ref.period(0.0, 0.0, 0.0)
    assert np.array_equal(rig.x, ref.x)
    assert [a.stats.ignored for a in rig.axes] == [20, 20]
    zero = PeriodStepper(ref.x.copy(), ref.p, sc.period_s, sc.loop.command_delay_s)
    zero.applied = ref.applied
    client.arm(1)
    client.arm(2)
    rng = np.random.default_rng(1)
    for k in range(300):
        # Drive 1 asks for up to 0.8 N m at times: the plant's 0.5 N m clamp acts.
        u = float(rng.uniform(-0.3, 0.8)) if k % 50 else 0.8
        t1, t2 = client.torques(0.05 + max(u, 0.0), 0.05 + max(-u, 0.0))
        rig.step_period()
        ref.period(t1, t2, 0.0)
        zero.period(0.0, 0.0, 0.0)
    assert np.array_equal(rig.x, ref.x)  # bit for bit: the offline stepper with the torques
    assert not np.array_equal(rig.x, zero.x)  # or this test checks nothing
    assert [a.stats.accepted for a in rig.axes] == [302, 302]  # 2 arming frames + 300 torques


# --------------------------------------------------------------------------- watchdog


def test_lockstep_watchdog_trips_50_ms_after_the_last_torque_and_the_next_heartbeat_says_so():
    rig, client = odrive_rig()
    rig.boundary()
    client.arm(1)
    client.arm(2)
    for _ in range(30):  # valid torques at t = 0 .. 0.029
        client.torques(0.1, 0.1)
        rig.step_period()
    last_valid = 0.029
    beats = []
    for _ in range(120):  # NaN pairs: each ticks the clock, none feeds the watchdog
        client.nan_torques()
        assert rig.pair_complete
        seen = client.read(rig.step_period())
        if ("Heartbeat", 1) in seen:
            beats.append((rig.t, seen["Heartbeat", 1], seen["Heartbeat", 2]))
        if rig.t == pytest.approx(0.078):
            assert rig.axes[0].output == pytest.approx(0.1, rel=1e-6)  # still armed
    trips = [tr for tr in rig.axis_transitions if tr.cause == "watchdog"]
    assert [tr.node_id for tr in trips] == [1, 2]
    assert trips[0].t - last_valid == pytest.approx(0.050, abs=1e-9)
    assert trips[0].old is AxisState.CLOSED_LOOP_CONTROL and trips[0].new is AxisState.IDLE
    t_beat, beat1, beat2 = beats[0]  # the first heartbeat after the trip: t = 0.1
    assert t_beat == pytest.approx(0.100)
    for beat in (beat1, beat2):
        assert beat.axis_state is AxisState.IDLE
        assert beat.axis_error is AxisError.WATCHDOG_TIMER_EXPIRED
    assert [a.output for a in rig.axes] == [0.0, 0.0]
    assert rig.stepper is not None and rig.stepper.applied == (0.0, 0.0)  # cut at the trip
    summary = rig.summary()
    for name in ("DRV1", "DRV2"):
        axis = summary.axes[name]
        assert axis.state is AxisState.IDLE and axis.watchdog_trips == 1
        assert axis.error_names == "WATCHDOG_TIMER_EXPIRED"
        assert axis.rejected == {"SignalValueError": 120}
    # The counts survive their JSON form exactly (what a parent process reads back).
    assert RigCounts.from_dict(json.loads(json.dumps(summary.to_dict()))) == summary


def test_realtime_watchdog_is_dated_to_its_sub_step_when_the_client_falls_silent():
    rig, client = odrive_rig(lockstep=False)
    rig.boundary()
    client.arm(1)
    client.arm(2)
    client.torques(0.1, 0.1)  # t = 0, then silence
    frames: list[Frame] = []
    for k in range(1, 121):
        frames += rig.advance_to(k * rig.n_sub)
        frames += rig.boundary()
    (trip1, trip2) = (tr for tr in rig.axis_transitions if tr.cause == "watchdog")
    assert trip1.t == trip2.t == pytest.approx(0.050, abs=1e-9)
    beats = [client.read([f])["Heartbeat", 1] for f in frames if f.arbitration_id == 0x021]
    assert [b.axis_state for b in beats] == [AxisState.IDLE]  # the one at t = 0.1
    assert beats[0].axis_error is AxisError.WATCHDOG_TIMER_EXPIRED
    assert rig.axes[0].output == 0.0


# --------------------------------------------------------------------------- frames out


def test_frames_out_heartbeat_100_ms_and_encoder_estimates_10_ms_after_enc_pos():
    rig, client = odrive_rig(release="start")
    client.arm(1)
    client.arm(2)
    timeline = []
    frames = rig.boundary()
    for k in range(251):
        timeline.append((k, frames, rig.x.copy()))
        client.torques(0.25, 0.05)
        frames = rig.step_period()
    cyclic = (OdriveCmd.HEARTBEAT, OdriveCmd.GET_ENCODER_ESTIMATES)
    assert {od.frame_id(n, c) for n in NODES for c in cyclic} == {0x021, 0x029, 0x041, 0x049}
    for k, out, x in timeline:
        assert out[0].arbitration_id == ENC_POS  # the loop's encoder first, then the axes
        got = sorted(f.arbitration_id for f in out[1:])
        want = [0x029, 0x049] * (k % 10 == 0) + [0x021, 0x041] * (k % 100 == 0)
        assert got == sorted(want), k
        seen = client.read(out)
        if ("Estimates", 1) in seen:
            gear = rig.gear
            # Rotor angle [turns] in the motor's own sense; motor 2 is mirrored. The
            # angle is a motor encoder's (encoder.counts_per_rev per turn, the middle
            # of its count), the speed is not quantized.
            cpr = rig.cpr
            expect1 = (gear * x[S.THETA_M1] / TWO_PI, gear * x[S.OMEGA_M1] / TWO_PI)
            expect2 = (-gear * x[S.THETA_M2] / TWO_PI, -gear * x[S.OMEGA_M2] / TWO_PI)
            for node, expect in ((1, expect1), (2, expect2)):
                est = seen["Estimates", node]
                assert est.pos_turns == (math.floor(expect[0] * cpr) + 0.5) / cpr
                assert est.vel_turns_s == pytest.approx(expect[1], rel=1e-6, abs=1e-5)
    moving = [
        client.read(out)["Estimates", 1].vel_turns_s for k, out, _ in timeline[-5:] if k % 10 == 0
    ]
    assert moving and abs(moving[0]) > 0.01  # or the estimates check nothing
    assert rig.sent == {
        "ENC_POS": 252,  # the timeline and the frames of t = 0.251
        "Axis1_Heartbeat": 3,
        "Axis1_Get_Encoder_Estimates": 26,
        "Axis2_Heartbeat": 3,
        "Axis2_Get_Encoder_Estimates": 26,
    }


@pytest.mark.parametrize("timing", ["lockstep", "realtime"])
def test_a_motor_side_angle_source_gets_the_estimates_with_every_encoder_sample(timing: str):
    """drive.angle_source motor: both axes' estimates every period, after ENC_POS, drive 2's
    first (drive 1's starts the controller's cycle), of the same plant sample."""
    sc = scenario().with_drive(profile="odrive", angle_source="motor")
    rig = Rig(sc, CODEC, lockstep=timing == "lockstep", profile="odrive", release="start")
    client = Client(rig)
    client.arm(1)
    client.arm(2)
    est = [od.frame_id(n, OdriveCmd.GET_ENCODER_ESTIMATES) for n in NODES]
    cpr, gear = rig.cpr, rig.gear
    moved = 0.0
    frames = rig.boundary()
    for k in range(30):
        x = rig.x.copy()
        ids = [f.arbitration_id for f in frames]
        assert ids[:3] == [ENC_POS, est[1], est[0]], k
        assert ids.count(est[0]) == ids.count(est[1]) == 1  # none on the 10 ms grid too
        seen = client.read(frames)
        p1 = seen["Estimates", 1].pos_turns
        p2 = seen["Estimates", 2].pos_turns
        assert p1 == (math.floor(gear * x[S.THETA_M1] / TWO_PI * cpr) + 0.5) / cpr
        assert p2 == (math.floor(-gear * x[S.THETA_M2] / TWO_PI * cpr) + 0.5) / cpr
        # The mean of the two, through the gear, is the load angle (the preload's flanks).
        mean = TWO_PI * (p1 - p2) / (2 * gear)
        assert mean == pytest.approx(x[S.THETA], abs=2e-3)
        moved = max(moved, abs(x[S.THETA] - sc.plant.initial_angle_rad))
        client.torques(0.3, 0.05)
        if timing == "lockstep":
            frames = rig.step_period()
        else:
            rig.advance_to(rig.j + rig.n_sub)
            frames = rig.boundary()
    assert moved > 1e-3  # or the estimates check nothing


def test_other_ids_are_ignored_and_counted():
    rig, client = odrive_rig()
    rig.boundary()
    dbc = CODEC.encoder("DRV1_CMD")
    assert not rig.receive(dbc.frame_id, dbc.pack(0.1, 1))  # dadhil's command: not ours
    # The controller's heartbeat is the brake's (release "running"): handled, not a pair.
    assert not rig.receive(CODEC.frame_id("CTRL_HEARTBEAT"), bytes(8))
    assert not client.send(3, OdriveCmd.SET_INPUT_TORQUE, od.set_input_torque(0.1))  # node 3
    assert rig.ignored == 2 and not any(rig.pair)
    client.send(1, OdriveCmd(0x001), bytes(8))  # a heartbeat with our node ID: not a command
    assert rig.axes[0].stats.unknown == 1
    assert rig.receives(od.frame_id(1, OdriveCmd.SET_AXIS_STATE))
    assert not rig.receives(od.frame_id(1, OdriveCmd.HEARTBEAT))
    assert rig.receives(CODEC.frame_id("CTRL_HEARTBEAT"))
    assert client.send(2, OdriveCmd.SET_INPUT_TORQUE, od.set_input_torque(0.0))
    assert rig.pair == [False, True]


# --------------------------------------------------------------------------- summary and CLI


def test_summary_says_the_profile_and_reads_back():
    bus = can.Bus(interface="virtual", channel="odrive-summary")
    emulator = Emulator(scenario(), CODEC, bus, timing="lockstep", profile="odrive")
    try:
        summary = emulator.summary()
    finally:
        emulator.source.close()  # its reader thread first: it would spin on a closed bus
        bus.shutdown()
    data = summary.to_dict()
    assert data["profile"] == "odrive" and list(data)[:2] == ["scenario", "profile"]
    assert set(data["axes"]) == {"DRV1", "DRV2"}
    assert data["axes"]["DRV2"]["node_id"] == 2 and data["axes"]["DRV2"]["state"] == "IDLE"
    assert data["drives"] == {} and data["watchdog_trips"] == {}
    assert "DRV1_STATUS" not in data["sent"]
    assert EmulatorSummary.from_dict(json.loads(json.dumps(data))) == summary


def test_cli_profile_options():
    paper = load_scenario("paper").drive  # the dadhil profile, nodes 1 and 2
    args = build_parser().parse_args(["--profile", "odrive", "--odrive-nodes", "5,6"])
    args = resolve_drives(args, paper)
    assert (args.profile, args.odrive_nodes, args.release) == ("odrive", (5, 6), "armed")
    args = resolve_drives(
        build_parser().parse_args(["--profile", "odrive", "--release", "start"]), paper
    )
    assert (args.odrive_nodes, args.release) == ((1, 2), "start")
    assert resolve_drives(build_parser().parse_args([]), paper).release == "running"  # dadhil


def exit_status(argv: list[str]) -> int:
    """``main``'s status, whether it returns it or argparse exits with it."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--odrive-nodes", "1"], "two node IDs"),
        (["--odrive-nodes", "1,12"], "ENC_POS"),
        (["--fault", "drive_fault:fault=OVERTEMP"], "drive_fault"),
    ],
)
def test_cli_refuses_what_the_odrive_profile_cannot_do_in_one_line(extra, needle, capsys):
    argv = ["-i", "virtual", "-c", "odrive-cli", "--profile", "odrive", *extra]
    assert exit_status(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
