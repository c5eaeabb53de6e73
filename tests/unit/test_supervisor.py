"""The controller node's pure core (dadhil.node.supervisor), fed frames by hand with explicit times.

No bus, no clock, no processes: every SAFE cause, the ESTOP timing, coasting
and the counter-jump rule, the heartbeat and the phase order, deterministic.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dadhil.config import load_scenario
from dadhil.node.events import NOTHING, Output, Phase, SafeCause, SupervisorOptions
from dadhil.node.reading import NO_READING
from dadhil.node.supervisor import Supervisor
from dadhil.protocol import crc
from dadhil.protocol.codec import Codec
from dadhil.protocol.encoder import quantize
from dadhil.protocol.values import (
    ControllerState,
    DriveFault,
    DriveMode,
    DriveState,
    EstopReason,
    Node,
)

CODEC = Codec.load()
# A rig that holds still where it starts, and a reference that asks for just that:
# the readings the tests feed are then what a healthy rig would send.
_PAPER = load_scenario("paper")
SCENARIO = dataclasses.replace(
    _PAPER,
    reference=dataclasses.replace(
        _PAPER.reference, kind="constant", offset_rad=_PAPER.plant.initial_angle_rad
    ),
)
T = SCENARIO.period_s
COUNTS0 = quantize(SCENARIO.plant.initial_angle_rad, SCENARIO.encoder.counts_per_rev)


class Rig:
    """Plays the encoder and both drives: encodes their frames, decodes what the node sends."""

    def __init__(self) -> None:
        self.enc = CODEC.encoder("ENC_POS")
        self.status = [CODEC.encoder("DRV1_STATUS"), CODEC.encoder("DRV2_STATUS")]
        self.estop_tx = CODEC.encoder("ESTOP")
        self._rx = CODEC.receiver(messages=["DRV1_CMD", "DRV2_CMD", "CTRL_HEARTBEAT", "ESTOP"])

    def values(self, frame_id: int, data: bytes) -> tuple:
        """A frame's values, CRC checked (the counter too: the test skips frames)."""
        self._rx.reset()
        return self._rx.unpack(frame_id, data)[1]

    def encoder(self, counts: int = COUNTS0) -> bytes:
        return self.enc.pack(counts, 0.0, 0)

    def drive(self, index: int, state: DriveState, fault: int = 0) -> bytes:
        return self.status[index - 1].pack(int(state), fault, 0.0, 0.0)

    def estop(self, source: Node, reason: EstopReason = EstopReason.OPERATOR) -> bytes:
        return self.estop_tx.pack(int(source), int(reason))

    def commands(self, out: Output) -> tuple[tuple[float, DriveMode], tuple[float, DriveMode]]:
        assert out.commands is not None, "no commands in this output"
        (f1, d1), (f2, d2) = out.commands
        (t1, m1), (t2, m2) = self.values(f1, d1), self.values(f2, d2)
        return (t1, DriveMode(m1)), (t2, DriveMode(m2))

    def heartbeats(self, out: Output) -> list[ControllerState]:
        return [
            ControllerState(self.values(f.arbitration_id, f.data)[0])
            for f in out.frames
            if f.arbitration_id == self.rx_id("CTRL_HEARTBEAT")
        ]

    def estops(self, out: Output) -> list[tuple[int, int]]:
        fid = self.rx_id("ESTOP")
        return [
            tuple(self.values(f.arbitration_id, f.data))
            for f in out.frames
            if f.arbitration_id == fid
        ]

    @staticmethod
    def rx_id(name: str) -> int:
        return CODEC.frame_id(name)


def options(**changes: float) -> SupervisorOptions:
    base = {"duration_s": 0.05, "ramp_s": 0.005, "settle_s": 0.002}
    return SupervisorOptions(**{**base, **changes})  # type: ignore[arg-type]


def corrupt(data: bytes) -> bytes:
    bad = bytearray(data)
    bad[0] ^= 0x01  # payload changed, CRC (byte 7) not: a CrcError
    return bytes(bad)


class Bench:
    """A supervisor with a rig beside it and a clock the test moves by hand."""

    def __init__(self, **opts: float) -> None:
        self.sup = Supervisor(SCENARIO, options(**opts), codec=CODEC)
        self.rig = Rig()
        self.t = 0.0
        self.outputs: list[Output] = [self.sup.start(self.t)]

    def tick(self, data: bytes | None = None, dt: float = T) -> Output:
        """One encoder period: the time moves, an ENC_POS frame (or ``data``) arrives."""
        self.t += dt
        out = self.sup.on_encoder(self.t, self.rig.encoder() if data is None else data)
        self.outputs.append(out)
        return out

    def status(self, s1: DriveState, s2: DriveState, fault: int = 0) -> None:
        for i, s in ((1, s1), (2, s2)):
            self.outputs.append(self.sup.on_status(self.t, i, self.rig.drive(i, s, fault)))

    def to_running(self) -> None:
        self.tick()
        self.status(DriveState.IDLE, DriveState.IDLE)
        self.tick()  # INIT -> READY
        assert self.sup.phase is Phase.READY
        self.status(DriveState.ARMED, DriveState.ARMED)
        while self.sup.phase is Phase.READY:
            self.tick()
        assert self.sup.phase is Phase.RUNNING


def test_phase_order_of_a_clean_run():
    b = Bench()
    rig = b.rig
    assert rig.heartbeats(b.outputs[0]) == [ControllerState.INIT]
    out = b.tick()
    assert rig.commands(out) == ((0.0, DriveMode.DISABLE), (0.0, DriveMode.DISABLE))
    b.status(DriveState.BOOT, DriveState.BOOT)
    assert b.tick().changes == ()  # still booting: INIT
    b.status(DriveState.IDLE, DriveState.IDLE)
    out = b.tick()
    assert [(c.old, c.new) for c in out.changes] == [(Phase.INIT, Phase.READY)]
    assert rig.heartbeats(out) == [ControllerState.READY]  # after the commands
    out = b.tick()  # READY, drives not yet ARMED: enable with zero torque
    assert rig.commands(out) == ((0.0, DriveMode.TORQUE), (0.0, DriveMode.TORQUE))
    b.status(DriveState.ARMED, DriveState.ARMED)
    ramp = round(0.005 / T)
    bias = SCENARIO.controller.bias_nm
    for k in range(1, ramp + 1):  # the preload ramps in against the brake
        (t1, _), (t2, _) = rig.commands(b.tick())
        assert t1 == pytest.approx(bias * k / ramp, abs=1e-4)
        assert t2 == pytest.approx(t1)
    b.tick()
    out = b.tick()  # the end of the 2 ms settle
    assert [c.new for c in out.changes] == [Phase.RUNNING]
    assert rig.heartbeats(out) == [ControllerState.RUNNING]
    ks = []
    while b.sup.phase is Phase.RUNNING:
        out = b.tick()
        assert out.cycle is not None
        ks.append(out.cycle.k)
    assert ks == list(range(50))  # duration 50 ms at 1 kHz: cycle k at t = k T
    assert rig.heartbeats(out) == [ControllerState.STOPPING]
    for _ in range(3):
        assert not b.sup.done
        out = b.tick()
        assert rig.commands(out) == ((0.0, DriveMode.DISABLE), (0.0, DriveMode.DISABLE))
    assert b.sup.done and b.sup.phase is Phase.STOPPED and b.sup.safe is None
    # Phase changes, in order, over the whole run.
    changes = [c.new for o in b.outputs for c in o.changes]
    assert changes == [Phase.READY, Phase.RUNNING, Phase.STOPPING, Phase.STOPPED]


def test_single_drive_keeps_drive_2_disabled():
    sc = SCENARIO.with_controller(drive="single")
    sup = Supervisor(sc, options(), codec=CODEC)
    rig = Rig()
    sup.start(0.0)
    sup.on_status(0.0, 1, rig.drive(1, DriveState.IDLE))  # DRV2 silent: not needed
    sup.on_encoder(T, rig.encoder())
    assert sup.phase is Phase.READY
    sup.on_status(T, 1, rig.drive(1, DriveState.ARMED))
    (_, m1), (t2, m2) = rig.commands(sup.on_encoder(2 * T, rig.encoder()))
    assert (m1, m2, t2) == (DriveMode.TORQUE, DriveMode.DISABLE, 0.0)


def test_encoder_timeout_only_when_the_bus_was_idle():
    b = Bench()
    b.to_running()
    last = b.t
    limit = 3 * T
    # A wake-up with frames still queued is no evidence of a dead encoder.
    assert b.sup.on_timer(last + 10 * limit, bus_idle=False).commands is None
    assert b.sup.phase is Phase.RUNNING
    b.sup.on_timer(last + limit * 0.99, bus_idle=True)
    assert b.sup.phase is Phase.RUNNING
    out = b.sup.on_timer(last + limit * 1.01, bus_idle=True)
    assert b.sup.phase is Phase.SAFE
    assert b.sup.safe is not None and b.sup.safe.cause is SafeCause.ENCODER_TIMEOUT
    assert "encoder timeout" in b.sup.safe.detail
    assert b.rig.commands(out) == ((0.0, DriveMode.DISABLE), (0.0, DriveMode.DISABLE))
    assert b.rig.heartbeats(out) == [ControllerState.FAULT]


def test_no_encoder_timeout_in_init():
    b = Bench()
    b.tick()
    b.sup.on_timer(b.t + 1.0, bus_idle=True)
    assert b.sup.phase is Phase.INIT


def test_drive_fault_enters_safe_naming_the_drive_and_bit():
    b = Bench()
    b.to_running()
    b.status(DriveState.ARMED, DriveState.FAULT, int(DriveFault.OVERTEMP))
    assert b.sup.phase is Phase.SAFE
    assert b.sup.safe is not None and b.sup.safe.cause is SafeCause.DRIVE_FAULT
    assert b.sup.safe.detail == "DRV2 FAULT (OVERTEMP)"


def test_drive_fault_while_initialising_waits_for_the_operator():
    b = Bench()
    b.tick()
    b.status(DriveState.FAULT, DriveState.IDLE, int(DriveFault.HEARTBEAT))
    assert b.sup.phase is Phase.INIT  # a latched fault from before: INIT keeps disabling


def test_e2e_burst_of_five_within_100_ms_enters_safe():
    b = Bench()
    b.to_running()
    for _ in range(4):
        b.tick(corrupt(b.rig.encoder()))
    assert b.sup.phase is Phase.RUNNING
    assert b.sup.rx.stats.by_reason()["crc"] == 4
    b.tick(corrupt(b.rig.encoder()))
    assert b.sup.phase is Phase.SAFE
    assert b.sup.safe is not None and b.sup.safe.cause is SafeCause.E2E_BURST
    assert "5 rejected frames within 100 ms" in b.sup.safe.detail


def test_rejected_frames_spread_out_are_counted_not_fatal():
    b = Bench()
    b.to_running()
    for _ in range(10):
        b.tick(corrupt(b.rig.encoder()))
        for _ in range(30):
            b.tick()
    assert b.sup.phase is not Phase.SAFE
    assert b.sup.rx.stats.by_reason()["crc"] == 10


def test_safe_repeats_the_disarm_each_period_then_estops_at_50_ms():
    b = Bench()
    b.to_running()
    out = b.sup.on_signal(b.t, "SIGTERM")
    t0 = b.t
    assert b.sup.safe is not None and b.sup.safe.cause is SafeCause.SIGNAL
    assert b.sup.safe.detail == "stopped by SIGTERM"
    assert out.commands is not None
    # The encoder goes on; the node does not answer it with control any more.
    assert b.tick().commands is None
    resent = 0
    t = t0
    while t < t0 + 0.05 - 1e-9:
        assert b.sup.deadline() <= t0 + 0.05
        t = min(b.sup.deadline(), t0 + 0.0499)
        out = b.sup.on_timer(t)
        resent += out.commands is not None
        assert b.rig.estops(out) == []
        if t >= t0 + 0.0499:
            break
    assert 45 <= resent <= 50  # about one disarm per period
    assert not b.sup.done
    out = b.sup.on_timer(t0 + 0.05)  # drives still report ARMED
    assert b.rig.estops(out) == [(int(Node.CTRL), int(EstopReason.FAULT))]
    assert b.sup.estop_sent and b.sup.done


def test_confirmed_disarm_ends_safe_without_estop():
    b = Bench()
    b.to_running()
    b.sup.on_signal(b.t, "SIGINT")
    t0 = b.t
    b.status(DriveState.IDLE, DriveState.IDLE)
    out = b.sup.on_timer(t0 + 0.05)
    assert b.rig.estops(out) == [] and not b.sup.estop_sent
    assert b.sup.done and b.sup.phase is Phase.SAFE


def test_signal_while_stopping_lets_the_run_finish_clean():
    b = Bench()
    b.to_running()
    while b.sup.phase is Phase.RUNNING:
        b.tick()
    b.sup.on_signal(b.t, "SIGINT")
    assert b.sup.phase is Phase.STOPPING
    for _ in range(3):
        b.tick()
    assert b.sup.phase is Phase.STOPPED and b.sup.safe is None


def test_estop_from_another_node_enters_safe_ours_is_ignored():
    b = Bench()
    b.to_running()
    b.sup.on_estop(b.t, b.rig.estop(Node.CTRL))
    assert b.sup.phase is Phase.RUNNING
    b.sup.on_estop(b.t, b.rig.estop(Node.EXTERNAL, EstopReason.OPERATOR))
    assert b.sup.safe is not None and b.sup.safe.cause is SafeCause.ESTOP
    assert b.sup.safe.detail == "ESTOP from EXTERNAL (OPERATOR)"


def test_lost_encoder_frames_are_coasted_through():
    b = Bench()
    b.to_running()
    k0 = b.tick().cycle.k  # type: ignore[union-attr]
    b.rig.encoder()
    b.rig.encoder()  # two frames lost on the bus (counter steps by 3: accepted)
    out = b.tick(dt=3 * T)
    assert out.cycle is not None and out.cycle.k == k0 + 3
    assert out.cycle.counts == COUNTS0
    assert (b.sup.reading.lost_frames, b.sup.reading.sequence_gaps) == (2, 1)
    assert b.sup.rx.stats.by_reason()["counter_jump"] == 0


def test_counter_jump_beyond_the_limit_is_rejected_but_time_still_counted():
    b = Bench()
    b.to_running()
    k0 = b.tick().cycle.k  # type: ignore[union-attr]
    for _ in range(5):  # a jump of 6 > max_counter_jump 3
        b.rig.encoder()
    out = b.tick(dt=6 * T)
    assert b.sup.rx.stats.by_reason()["counter_jump"] == 1
    assert out.cycle is not None and out.cycle.k == k0 + 6
    assert out.cycle.counts == NO_READING  # a predicted cycle: the reading is not trusted
    assert (b.sup.reading.lost_frames, b.sup.reading.sequence_gaps) == (
        5,
        1,
    )  # one gap, counted once
    assert b.tick().cycle.counts == COUNTS0  # type: ignore[union-attr]


def test_heartbeat_every_100_encoder_frames_and_from_the_timer_when_silent():
    b = Bench(duration_s=1.0, encoder_timeout_periods=1000)  # 1 s: silence is allowed here
    b.to_running()
    beats = []
    for _ in range(300):
        beats.append(bool(b.rig.heartbeats(b.tick())))
    assert sum(beats) == 3  # one per 100 frames of plant time
    last = b.t
    assert b.sup.on_timer(last + 0.19).frames == ()
    out = b.sup.on_timer(last + 0.21)  # 2 heartbeat periods without an encoder frame
    # (the encoder timeout needs an idle bus: not declared on this wake-up)
    assert b.rig.heartbeats(out) == [ControllerState.RUNNING]


def test_start_timeout_and_arm_timeout():
    b = Bench(start_timeout_s=2.0, arm_timeout_s=1.0)
    assert b.sup.deadline() <= 2.0 + 1e-3
    b.sup.on_timer(1.9, bus_idle=True)
    assert b.sup.phase is Phase.INIT
    b.sup.on_timer(2.01, bus_idle=True)
    assert b.sup.safe is not None and b.sup.safe.cause is SafeCause.START_TIMEOUT

    b = Bench(arm_timeout_s=1.0)
    b.tick()
    b.status(DriveState.IDLE, DriveState.IDLE)
    b.tick()  # READY; the drives never arm
    b.sup.on_timer(b.t + 1.01)
    assert b.sup.safe is not None and b.sup.safe.cause is SafeCause.ARM_TIMEOUT
    assert "DRV1 IDLE, DRV2 IDLE" in b.sup.safe.detail


def test_peer_exit_and_send_error_enter_safe_with_their_cause():
    b = Bench()
    assert b.sup.awaiting_encoder
    b.sup.on_peer_exit(0.5, "the emulator process exited before its first frame")
    assert b.sup.safe is not None and b.sup.safe.cause is SafeCause.PEER_EXIT
    b = Bench()
    b.to_running()
    out = b.sup.on_send_error(b.t, OSError("queue full"))
    assert b.sup.safe is not None and b.sup.safe.cause is SafeCause.BUS_ERROR
    assert out.commands is not None  # the disarm is tried at once


def test_first_cause_is_kept():
    b = Bench()
    b.to_running()
    b.sup.on_estop(b.t, b.rig.estop(Node.DRV1, EstopReason.FAULT))
    b.status(DriveState.FAULT, DriveState.FAULT, int(DriveFault.ESTOP))
    b.sup.on_signal(b.t, "SIGINT")
    assert b.sup.safe is not None and b.sup.safe.cause is SafeCause.ESTOP


def test_frames_that_are_not_ours_are_ignored():
    b = Bench()
    assert b.sup.on_frame(0.1, 0x7FF, b"\x00" * 8) is NOTHING
    assert b.sup.on_frame(0.1, CODEC.frame_id("DRV1_CMD"), b"\x00" * 8) is NOTHING
    assert b.sup.rx.stats.rejected == 0


def test_same_events_give_the_same_frames():
    def run() -> list[tuple[int, bytes]]:
        b = Bench()
        b.to_running()
        for _ in range(20):
            b.tick()
        frames = []
        for out in b.outputs:
            frames += list(out.commands or ()) + list(out.frames)
        return frames

    first = run()
    assert len(first) > 40  # or this test checks nothing
    assert run() == first


# ------------------------------------------------------------ hostile and broken input


def forged(name: str, counter: int, **raw: int) -> bytes:
    """A frame with chosen raw bytes and a correct counter and CRC (what a buggy or
    hostile node can send: E2E is integrity, not authentication)."""
    spec = CODEC.message(name)
    data = bytearray(spec.length)
    for byte, value in raw.items():
        data[int(byte[1:])] = value
    data[spec.counter.start // 8] |= counter << (spec.counter.start % 8)
    data[spec.crc_byte] = crc.e2e_crc(spec.frame_id, data, spec.crc_byte)
    return bytes(data)


@pytest.mark.parametrize(
    ("name", "raw"),
    [("DRV1_STATUS", {"b0": 7}), ("ESTOP", {"b0": 9, "b1": 1}), ("ESTOP", {"b0": 0, "b1": 99})],
)
def test_a_value_outside_its_range_is_rejected_like_a_bad_crc(name, raw):
    b = Bench()
    b.to_running()
    fid = CODEC.frame_id(name)
    counter = b.rig.status[0].counter if name == "DRV1_STATUS" else 5  # the next one
    out = b.sup.on_frame(b.t, fid, forged(name, counter, **raw))
    assert out.commands is None and b.sup.phase is Phase.RUNNING  # no crash, no effect
    assert b.sup.rx.stats.by_reason()["value"] == 1
    for k in range(1, 5):  # ... and counted toward the E2E burst like any rejected frame
        b.sup.on_frame(b.t + 0.001 * k, fid, forged(name, (counter + k) & 15, **raw))
    assert b.sup.safe is not None and b.sup.safe.cause is SafeCause.E2E_BURST
    assert "SignalValueError" in b.sup.safe.detail


def test_rejected_encoder_frames_do_not_move_the_controllers_clock():
    """3 bad ENC_POS per 100 ms for 3 s: the cycle count follows the valid frames only."""
    b = Bench(duration_s=10.0)
    b.to_running()
    k_start = b.tick().cycle.k  # type: ignore[union-attr]
    intruder = CODEC.encoder("ENC_POS")  # another node on the bus, its own counter
    held = 0
    for period in range(1, 3001):
        out = b.tick()
        assert out.cycle is not None and out.cycle.k == k_start + period
        if period % 33 == 0:  # a corrupted or forged frame between two valid ones
            bad = b.sup.on_encoder(b.t + 0.0004, corrupt(intruder.pack(COUNTS0 + 500, 0.0, 0)))
            assert bad.cycle is None and bad.commands is not None  # the held commands
            assert b.rig.commands(bad) == b.rig.commands(out)
            held += 1
    assert held == 90 and b.sup.phase is Phase.RUNNING
    assert b.sup.rx.stats.by_reason()["crc"] == 90


def test_a_corrupted_encoder_frame_in_place_of_a_valid_one_is_one_lost_period():
    b = Bench()
    b.to_running()
    k0 = b.tick().cycle.k  # type: ignore[union-attr]
    out = b.tick(corrupt(b.rig.encoder()))
    assert out.cycle is None
    out = b.tick()  # the counter stepped by 2: one period coasted, then this one
    assert out.cycle is not None and out.cycle.k == k0 + 2


def test_an_encoder_silent_by_the_bus_clock_is_a_timeout_even_if_its_frame_came():
    """The counter stepped by one and the bus time by 5 periods: the encoder was silent."""
    b = Bench()
    b.to_running()
    wall = 1000.0  # the bus's clock, unrelated to the shell's
    b.sup.on_encoder(b.t, b.rig.encoder(), bus_time=wall)
    b.sup.on_encoder(b.t + 0.001, b.rig.encoder(), bus_time=wall + 0.001)
    assert b.sup.phase is Phase.RUNNING
    b.sup.on_encoder(b.t + 0.006, b.rig.encoder(), bus_time=wall + 0.006)
    assert b.sup.safe is not None and b.sup.safe.cause is SafeCause.ENCODER_TIMEOUT
    assert "of bus time" in b.sup.safe.detail


def test_frames_lost_on_the_way_to_us_are_not_a_silent_encoder():
    """We stalled, our queue overflowed: 5 frames missing, the counter says so."""
    b = Bench(duration_s=10.0)
    b.to_running()
    wall = 1000.0
    k0 = b.sup.on_encoder(b.t, b.rig.encoder(), bus_time=wall).cycle.k  # type: ignore[union-attr]
    for _ in range(5):
        b.rig.encoder()  # dropped for us
    out = b.sup.on_encoder(b.t + 0.0002, b.rig.encoder(), bus_time=wall + 0.006)
    assert b.sup.phase is Phase.RUNNING
    assert out.cycle is not None and out.cycle.k == k0 + 6


def test_a_busy_bus_cannot_hide_a_dead_encoder_beyond_the_drives_watchdog():
    """Frames of ours keep waking the node (never idle): SAFE at 50 ms all the same."""
    b = Bench()
    b.to_running()
    last = b.t
    fid = CODEC.frame_id("DRV1_STATUS")
    t = last
    while t < last + 0.049:
        t += 0.0005
        b.sup.on_frame(t, fid, b.rig.drive(1, DriveState.ARMED))
        b.sup.on_timer(t, bus_idle=False)
    assert b.sup.phase is Phase.RUNNING
    b.sup.on_timer(last + 0.0505, bus_idle=False)
    assert b.sup.safe is not None and b.sup.safe.cause is SafeCause.ENCODER_TIMEOUT


def _follow(b: Bench, readings) -> None:
    for theta in readings:
        b.tick(b.rig.encoder(quantize(theta, SCENARIO.encoder.counts_per_rev)))
        if b.sup.phase is Phase.SAFE:
            return


@pytest.mark.parametrize(
    ("readings", "cause"),
    [
        ([0.1] * 5 + [3.1] * 5, SafeCause.ENCODER_JUMP),  # an encoder offset of 3 rad
        ([0.1 + 0.0005 * k for k in range(2000)], SafeCause.TRACKING_ERROR),  # drifts off
    ],
)
def test_implausible_readings_enter_safe_with_their_cause_and_estop_limit(readings, cause):
    b = Bench(duration_s=10.0)
    b.to_running()
    _follow(b, readings)
    assert b.sup.safe is not None and b.sup.safe.cause is cause, b.sup.safe
    out = b.sup.on_timer(b.sup.safe.t + 0.05)  # the drives never confirmed
    assert b.rig.estops(out) == [(int(Node.CTRL), int(EstopReason.LIMIT))]


def test_a_stuck_encoder_while_tracking_a_sine_enters_safe():
    sc = load_scenario("paper")  # r(t) = 0.5 sin(pi t): the reading must move
    sup = Supervisor(sc, options(duration_s=10.0), codec=CODEC)
    rig = Rig()
    sup.start(0.0)
    t = 0.0
    for state in (DriveState.IDLE, DriveState.ARMED):
        for i in (1, 2):
            sup.on_status(t, i, rig.drive(i, state))
        t += T
        sup.on_encoder(t, rig.encoder())
    for _ in range(20):
        t += T
        sup.on_encoder(t, rig.encoder())
    assert sup.phase is Phase.RUNNING
    for _ in range(2000):  # the reading holds at its start while r moves away
        t += T
        sup.on_encoder(t, rig.encoder())
        if sup.safe is not None:
            break
    assert sup.safe is not None and sup.safe.cause in (
        SafeCause.ENCODER_STUCK,
        SafeCause.TRACKING_ERROR,
    ), sup.safe
    assert sup.safe.t < 1.0  # well before |e| grows far: today it ran away to 110 rad


def test_an_exception_in_the_update_step_enters_safe_with_the_disarm():
    b = Bench()
    b.to_running()

    def broken(t, counts):
        raise ZeroDivisionError("division by zero in the update")

    b.sup.controller.step = broken  # type: ignore[method-assign]
    with pytest.raises(ZeroDivisionError):
        b.tick()
    out = b.sup.on_internal_error(b.t, ZeroDivisionError("division by zero in the update"))
    assert b.sup.safe is not None and b.sup.safe.cause is SafeCause.INTERNAL_ERROR
    assert b.rig.commands(out) == ((0.0, DriveMode.DISABLE), (0.0, DriveMode.DISABLE))


def test_a_counter_that_wrapped_during_a_stall_is_told_by_bus_time():
    """Our queue overflowed in a host stall: 17 frames lost, the counter says 1."""
    b = Bench(duration_s=10.0, encoder_timeout_periods=25)  # hil's stall-tolerant 25 ms
    b.to_running()
    wall = 500.0
    k0 = b.sup.on_encoder(b.t, b.rig.encoder(), bus_time=wall).cycle.k  # type: ignore[union-attr]
    for _ in range(17):
        b.rig.encoder()  # sent, never read
    b.t += 18 * T
    out = b.sup.on_encoder(b.t, b.rig.encoder(), bus_time=wall + 18 * T)
    assert out.cycle is not None and out.cycle.k == k0 + 18
    assert b.sup.reading.lost_frames == 17


def test_in_lockstep_the_counter_alone_decides():
    b = Bench(duration_s=10.0, bus_time_is_plant_time=False, encoder_timeout_periods=10_000)
    b.to_running()
    k0 = b.sup.on_encoder(b.t, b.rig.encoder(), bus_time=1.0).cycle.k  # type: ignore[union-attr]
    b.rig.encoder()  # one lost
    out = b.sup.on_encoder(b.t + 5.0, b.rig.encoder(), bus_time=1.0 + 5.0)  # a slow host
    assert out.cycle is not None and out.cycle.k == k0 + 2


def test_the_running_hot_path_decides_as_the_general_path():
    """RUNNING's inline path for the common ENC_POS equals the general handlers, event by event:
    plain cycles, lost frames, a corrupted frame, a heartbeat, the end of the run."""

    def run(hot: bool) -> tuple[list[Output], tuple]:
        b = Bench(duration_s=0.3, encoder_may_skip=True)
        sup = b.sup
        if not hot:

            def general(t: float, data: bytes, bus_time: float | None) -> Output:
                p = sup._begin()
                out = sup._on_read(t, sup.reading.encoder(t, data, bus_time))
                return p.output() if out is None else out

            sup._running_encoder = general  # type: ignore[method-assign]
        b.to_running()
        start = len(b.outputs)
        for k in range(400):
            counts = COUNTS0 + (k // 7) % 5 - 2  # it moves, within the plausible
            data = b.rig.encoder(counts)
            if k in (30, 31, 90):
                continue  # lost on the way: the counter steps by 2, then 3
            if k == 50:
                data = corrupt(data)
            b.t += T
            # From k = 120 the encoder skipped 2 periods (a stalled emulator: its counter
            # steps by one); every 11th frame went out 0.4 periods late.
            bus_time = 1000.0 + (k + (2 if k >= 120 else 0) + (0.4 if k % 11 == 0 else 0.0)) * T
            out = sup.on_frame(b.t, CODEC.frame_id("ENC_POS"), data, bus_time)
            b.outputs.append(out)
            if sup.done:
                break
        state = (
            sup.phase,
            sup.reading.lost_frames,
            sup.reading.sequence_gaps,
            sup.reading.skipped_periods,
            sup._k_run,
            sup.reading.ticks,
            sup.safe,
        )
        return b.outputs[start:], state

    hot, hot_state = run(True)
    general, general_state = run(False)
    # or this test checks nothing:
    assert hot_state[0] is Phase.STOPPED and hot_state[1:4] == (4, 3, 2)
    assert sum(o.cycle is not None for o in hot) > 250
    assert sum(bool(o.frames) for o in hot) >= 3  # heartbeats among the cycles
    assert hot == general
    assert hot_state == general_state


@pytest.mark.parametrize("late_periods", [5, 15])  # the hot path (on time), the general one
def test_a_late_reading_may_have_moved_as_far_as_its_bus_time_allows(late_periods):
    """The host stalled the encoder: its next frame is one counter step on, many
    periods of bus time later, and the pendulum moved on meanwhile. The plausibility
    bound is the speed limit over the bus time (realtime), not over one period."""
    moved = 0.06  # rad: beyond one period's bound (20 rad/s x 1 ms + 0.02), within five's
    step = quantize(SCENARIO.plant.initial_angle_rad + moved, SCENARIO.encoder.counts_per_rev)
    for realtime in (True, False):
        b = Bench(duration_s=10.0, encoder_timeout_periods=25, bus_time_is_plant_time=realtime)
        b.to_running()
        wall = 500.0
        b.sup.on_encoder(b.t, b.rig.encoder(), bus_time=wall)
        b.t += late_periods * T
        b.sup.on_encoder(b.t, b.rig.encoder(step), bus_time=wall + late_periods * T)
        if realtime:
            assert b.sup.phase is Phase.RUNNING, b.sup.safe
        else:  # lockstep: the bus's clock is not the plant's, the counter says one period
            assert b.sup.safe is not None and b.sup.safe.cause is SafeCause.ENCODER_JUMP
            assert "in 1 period(s)" in b.sup.safe.detail
    # One period of bus time late is one period: the same move is a jump in realtime too.
    b = Bench(duration_s=10.0, encoder_timeout_periods=25)
    b.to_running()
    b.sup.on_encoder(b.t, b.rig.encoder(), bus_time=500.0)
    b.t += T
    b.sup.on_encoder(b.t, b.rig.encoder(step), bus_time=500.0 + T)
    assert b.sup.safe is not None and b.sup.safe.cause is SafeCause.ENCODER_JUMP


def _bus_run(bus_times, *, realtime: bool = True, skips: bool = True) -> list[int]:
    """The cycles' k for ENC_POS frames, one counter step each, at ``bus_times`` (an
    encoder that may skip periods: the emulator's ``encoder_may_skip``)."""
    b = Bench(
        duration_s=100.0,
        encoder_timeout_periods=45,
        bus_time_is_plant_time=realtime,
        encoder_may_skip=skips,
    )
    b.to_running()
    ks = []
    for i, bus_time in enumerate(bus_times):
        b.t += T
        counts = COUNTS0 + (i // 7) % 5 - 2  # it moves (a reading stuck is SAFE)
        out = b.sup.on_encoder(b.t, b.rig.encoder(counts), bus_time=bus_time)
        assert out.cycle is not None, b.sup.safe
        ks.append(out.cycle.k)
    return ks


def test_periods_the_encoder_skipped_are_coasted_by_bus_time():
    """A stalled emulator skips periods and sends its next frame one counter step on:
    in realtime the bus's clock tells the plant moved 3 periods, and the controller's
    time follows it (two coasted periods), not the counter. Lockstep: the counter."""
    wall = 700.0
    times = [wall, wall + T, wall + 4 * T, wall + 5 * T]
    ks = _bus_run(times)
    assert [k - ks[0] for k in ks] == [0, 1, 4, 5]
    ks = _bus_run(times, realtime=False)
    assert [k - ks[0] for k in ks] == [0, 1, 2, 3]
    # A real encoder never skips: its frames' stamps (a USB adapter's, taken by the
    # host when it reads them) say nothing of skipped periods; the counter decides.
    ks = _bus_run(times, skips=False)
    assert [k - ks[0] for k in ks] == [0, 1, 2, 3]
    b = Bench(duration_s=100.0, encoder_timeout_periods=45, encoder_may_skip=True)
    b.to_running()
    for bus_time in times:
        b.t += T
        b.sup.on_encoder(b.t, b.rig.encoder(), bus_time=bus_time)
    assert (
        b.sup.reading.skipped_periods,
        b.sup.reading.lost_frames,
        b.sup.reading.sequence_gaps,
    ) == (2, 0, 0)


def test_a_late_frame_within_its_period_is_no_skip_and_no_drift():
    """A frame up to 0.98 periods late (bus time) is in its own period's slot, and the
    frame after it, on time again, is the next period: the controller's time neither
    jumps ahead nor falls behind."""
    wall = 700.0
    late = [0.0, 0.3, 0.0, 0.85, 0.0, 0.0, 0.6, 0.97, 0.1, 0.0]
    ks = _bus_run([wall + (k + x) * T for k, x in enumerate(late)])
    assert [k - ks[0] for k in ks] == list(range(len(late)))


def test_the_controllers_time_is_the_plants_through_random_skips_and_lateness():
    """An emulator on a host that steals its CPU: periods skipped at random (1 to 30 in
    a row), every frame late by up to 0.95 periods (it withdraws a frame a whole period
    late). Each cycle's k is the plant's period."""
    rng = np.random.default_rng(7)
    plant_k, periods = [], 0
    for _ in range(2000):
        periods += 1 + (int(rng.integers(1, 31)) if rng.random() < 0.05 else 0)
        plant_k.append(periods)
    times = [300.0 + (k + rng.uniform(0.0, 0.95)) * T for k in plant_k]
    ks = _bus_run(times)
    assert [k - ks[0] for k in ks] == [k - plant_k[0] for k in plant_k]


def test_a_sender_clock_500_ppm_slow_is_followed_without_false_skips():
    """A real encoder's crystal against the host's clock: 500 ppm slow, over 5000 periods
    (2.5 periods of drift), no period is taken as skipped; 500 ppm fast neither."""
    for ppm in (500e-6, -500e-6):
        ks = _bus_run([100.0 + k * T * (1 + ppm) for k in range(5000)])
        assert ks[-1] - ks[0] == 4999, ppm


def test_only_the_emulator_in_realtime_has_its_readings_placed_by_bus_time():
    """``dadhil hil`` (and ``dadhil run --encoder-skips``) in realtime: the emulator may
    skip periods; lockstep, or a real encoder (the default of ``dadhil run``): never."""
    from dadhil.node.loop import LoopOptions

    def may_skip(timing: str, asked: bool) -> bool:
        scenario = SCENARIO.with_emulator(timing=timing)
        options = LoopOptions.for_run(
            scenario, duration_s=1.0, encoder_timeout_ms=None, encoder_may_skip=asked
        )
        return options.supervisor.encoder_may_skip

    assert may_skip("realtime", True)
    assert not may_skip("lockstep", True)
    assert not may_skip("realtime", False)


def test_a_long_skip_is_periods_skipped_not_a_counter_wrap():
    """The emulator skipped 12 periods (counter step 1, 13 periods of bus time): the slots
    say 12 coasted periods; the counter-wrap reading of such a gap (16 frames lost, a
    receive queue that overflowed) is kept for an encoder that never skips."""
    for may_skip, step, lost, skipped in ((True, 13, 0, 12), (False, 17, 16, 0)):
        b = Bench(duration_s=100.0, encoder_timeout_periods=45, encoder_may_skip=may_skip)
        b.to_running()
        wall = 900.0
        ks = []
        for slot in (0, 1, 14):
            b.t += T
            out = b.sup.on_encoder(b.t, b.rig.encoder(), bus_time=wall + slot * T)
            assert out.cycle is not None, b.sup.safe
            ks.append(out.cycle.k)
        assert ks[2] - ks[1] == step, may_skip
        assert (b.sup.reading.lost_frames, b.sup.reading.skipped_periods) == (lost, skipped), (
            may_skip
        )
