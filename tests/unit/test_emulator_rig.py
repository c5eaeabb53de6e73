"""The emulator's functional core (firmware_sim.rig.Rig), fed frames by hand, no processes."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from dadhil.config import FaultConfig, Scenario, load_scenario
from dadhil.protocol.codec import Codec
from dadhil.protocol.encoder import quantize
from dadhil.protocol.errors import CrcError
from dadhil.protocol.frame import Frame
from dadhil.protocol.values import DriveFault, DriveMode, DriveState, EncoderStatus
from firmware_sim.plant import PeriodStepper, S, advance, initial_state, plant_params
from firmware_sim.rig import Rig, load_torque
from firmware_sim.summary import Rejections, RigCounts, WatchdogTrips

CODEC = Codec.load()
TORQUE = int(DriveMode.TORQUE)
DISABLE = int(DriveMode.DISABLE)


def scenario(
    boot: float = 0.0,
    faults: tuple[FaultConfig, ...] = (),
    e2e_burst: int | None = None,
    **emulator,
) -> Scenario:
    base = load_scenario("paper")
    em = dataclasses.replace(base.emulator, boot_delay_s=boot, **emulator)
    protocol = base.protocol
    if e2e_burst is not None:
        protocol = dataclasses.replace(protocol, e2e_burst=e2e_burst)
    return dataclasses.replace(base, emulator=em, faults=faults, protocol=protocol)


class Client:
    """Plays the controller: encodes commands, decodes what the rig sends."""

    def __init__(self) -> None:
        self.cmd1 = CODEC.encoder("DRV1_CMD")
        self.cmd2 = CODEC.encoder("DRV2_CMD")
        self.heartbeat = CODEC.encoder("CTRL_HEARTBEAT")
        self.estop = CODEC.encoder("ESTOP")
        self.rx = CODEC.receiver("CTRL")
        # Decodes the commands exactly as the drives do (same generated unpacker).
        self.decode = CODEC.receiver(messages=["DRV1_CMD", "DRV2_CMD"])

    def pair(self, rig: Rig, t1: float, t2: float, mode: int = TORQUE) -> tuple[float, float]:
        """Send a command pair; return the torques the drives decode from it."""
        d1 = self.cmd1.pack(t1, mode)
        d2 = self.cmd2.pack(t2, mode)
        rig.receive(self.cmd1.frame_id, d1)
        rig.receive(self.cmd2.frame_id, d2)
        decode = self.decode.unpack
        return decode(self.cmd1.frame_id, d1)[1][0], decode(self.cmd2.frame_id, d2)[1][0]

    def read(self, frames: list[Frame]) -> dict[str, tuple]:
        out = {}
        for f in frames:
            name, values = self.rx.unpack(f.arbitration_id, f.data)
            out[name] = values
        return out


@pytest.mark.parametrize("boot_periods", [0, 15])
def test_lockstep_equals_the_offline_period_stepper_bit_for_bit(boot_periods):
    sc = scenario(boot=boot_periods * 0.001)
    rig = Rig(sc, CODEC, lockstep=True)
    client = Client()
    p = plant_params(sc.plant, sc.drive)
    x = initial_state(sc.plant, sc.drive, sc.controller.bias_nm)
    ref = PeriodStepper(x, p, sc.period_s, sc.loop.command_delay_s)
    rng = np.random.default_rng(0)
    frames = rig.boundary()
    for _ in range(boot_periods):  # held while booting: DISABLE pairs tick the clock
        client.pair(rig, 0.0, 0.0, DISABLE)
        frames = rig.step_period()
    n = 5200  # across the 5 s load step (scenario time: from the release)
    for k in range(n):
        enc = client.read(frames)["ENC_POS"]
        assert enc[0] == quantize(ref.x[S.THETA], sc.encoder.counts_per_rev)
        u = float(rng.uniform(-0.3, 0.3))
        if k % 100 == 0:
            rig.receive(client.heartbeat.frame_id, client.heartbeat.pack(2))
        t1, t2 = client.pair(rig, 0.05 + max(u, 0.0), 0.05 + max(-u, 0.0))
        assert rig.pair_complete
        frames = rig.step_period()
        ref.period(t1, t2, load_torque(sc, k * sc.period_s))
    assert [tr.cause for tr in rig.transitions] == ["boot", "boot", "enable", "enable"]
    assert rig.released
    assert rig.summary().released_at_s == pytest.approx(boot_periods * sc.period_s)
    assert np.array_equal(rig.x, ref.x)
    assert rig.t == pytest.approx((boot_periods + n) * sc.period_s)


def test_hold_until_armed_then_release():
    sc = scenario(boot=0.01)
    rig = Rig(sc, CODEC, lockstep=True, release="armed")
    client = Client()
    x0 = rig.x.copy()
    frames = rig.boundary()
    cpr = sc.encoder.counts_per_rev
    for _ in range(20):
        seen = client.read(frames)
        assert seen["ENC_POS"][0] == quantize(sc.plant.initial_angle_rad, cpr)
        if "DRV1_STATUS" in seen:
            assert seen["DRV1_STATUS"][2] == 0.0  # disabled: no torque
        client.pair(rig, 0.0, 0.0, DISABLE)
        frames = rig.step_period()
    assert not rig.released and np.array_equal(rig.x, x0)
    assert rig.drives[0].state is DriveState.IDLE  # booted at 10 ms of plant time
    client.pair(rig, 0.2, 0.05)
    frames = rig.step_period()
    assert rig.released
    assert rig.summary().released_at_s == pytest.approx(0.020)
    assert not np.array_equal(rig.x, x0)


def test_the_running_heartbeat_releases_the_brake():
    rig = Rig(scenario(), CODEC, lockstep=True)  # release="running" by default
    client = Client()
    x0 = rig.x.copy()
    rig.boundary()
    for _ in range(30):
        rig.receive(client.heartbeat.frame_id, client.heartbeat.pack(1))  # READY
        client.pair(rig, 0.8, 0.05)  # armed, torque against the brake
        seen = client.read(rig.step_period())
    assert not rig.released and np.array_equal(rig.x, x0)
    state, fault, torque, velocity = seen["DRV1_STATUS"]
    assert state == DriveState.ARMED and fault == DriveFault.CLAMP
    assert (torque, velocity) == (0.5, 0.0)  # held: what is asked, clamped, no motion
    rig.receive(client.heartbeat.frame_id, client.heartbeat.pack(2))  # RUNNING
    client.pair(rig, 0.05, 0.05)
    rig.step_period()
    assert rig.summary().released_at_s == pytest.approx(0.030)
    assert not np.array_equal(rig.x, x0)


def arm(rig: Rig, client: Client, torque: float = 0.1) -> list[Frame]:
    rig.boundary()
    client.pair(rig, torque, torque)
    return rig.step_period()


def test_watchdog_trips_exactly_50_ms_after_the_last_valid_command_in_lockstep():
    # The burst rule out of the way (1000 rejections within 100 ms cannot come at
    # 1 kHz), so the command watchdog is what notices the stream of bad pairs;
    # with the default rule PROTOCOL trips first (test_corrupt_pairs_fault_...).
    rig = Rig(scenario(e2e_burst=1000), CODEC, lockstep=True)
    client = Client()
    arm(rig, client)
    for _ in range(29):
        client.pair(rig, 0.1, 0.1)
        rig.receive(client.heartbeat.frame_id, client.heartbeat.pack(2))
        rig.step_period()
    last_valid = rig.t
    client.pair(rig, 0.1, 0.1)
    rig.step_period()
    statuses = []
    for _ in range(80):
        # Corrupt pairs still tick the lockstep clock but are never applied.
        bad1 = bytearray(client.cmd1.pack(0.3, TORQUE))
        bad2 = bytearray(client.cmd2.pack(0.3, TORQUE))
        bad1[7] ^= 0x5A
        bad2[7] ^= 0x5A
        rig.receive(client.cmd1.frame_id, bytes(bad1))
        rig.receive(client.cmd2.frame_id, bytes(bad2))
        assert rig.pair_complete
        frames = rig.step_period()
        seen = client.read(frames)
        if "DRV1_STATUS" in seen:
            statuses.append((rig.t, seen["DRV1_STATUS"]))
    trips = [tr for tr in rig.transitions if tr.cause == "watchdog"]
    assert [tr.drive for tr in trips] == ["DRV1", "DRV2"]
    assert trips[0].t - last_valid == pytest.approx(0.050, abs=1e-9)
    first_fault = next((t, v) for t, v in statuses if v[0] == DriveState.FAULT)
    assert first_fault[1][1] == DriveFault.TIMEOUT
    assert 0.0 <= first_fault[0] - trips[0].t < 0.010 + 1e-9
    summary = rig.summary()
    assert summary.rejected["DRV1_CMD"].crc == 80
    assert summary.watchdog_trips["DRV1"] == WatchdogTrips(timeout=1, heartbeat=0)
    assert summary.drives["DRV1"].state is DriveState.FAULT
    assert summary.drives["DRV1"].fault_names == "TIMEOUT"
    assert rig.drives[0].output == 0.0
    # The counts survive their JSON form exactly (what the HIL parent reads back).
    assert summary.transitions and summary.rejected_by_reason.total > 0  # or this checks nothing
    assert RigCounts.from_dict(json.loads(json.dumps(summary.to_dict()))) == summary


def test_realtime_command_applies_at_its_arrival_sub_step():
    sc = scenario()
    rig = Rig(sc, CODEC, lockstep=False, release="start")
    client = Client()
    p = plant_params(sc.plant, sc.drive)
    ref = initial_state(sc.plant, sc.drive, sc.controller.bias_nm)
    rig.boundary()
    rig.advance_to(3)  # the command arrives 0.3 ms into the period
    t1, t2 = client.pair(rig, 0.3, 0.05)
    rig.advance_to(10)
    advance(ref, p, 0.0, 0.0, 0.0, 3)
    advance(ref, p, t1, t2, 0.0, 7)
    assert np.array_equal(rig.x[:8], ref[:8])


def test_realtime_watchdog_splits_the_integration_at_its_deadline():
    sc = scenario()
    rig = Rig(sc, CODEC, lockstep=False, release="start")
    client = Client()
    rig.boundary()
    rig.advance_to(7)
    client.pair(rig, 0.2, 0.2)  # armed at sub-step 7
    rig.advance_to(1000)
    trip1, _ = (tr for tr in rig.transitions if tr.cause == "watchdog")
    assert trip1.t == pytest.approx(0.0007 + 0.05)
    assert trip1.since_s == pytest.approx(0.05)


def test_clamp_flag_estop_and_status_fields():
    rig = Rig(scenario(), CODEC, lockstep=True)
    client = Client()
    rig.boundary()
    client.pair(rig, 1.0, 0.05)  # drive 1 above its 0.5 N m limit
    rig.step_period()
    seen = {}
    for _ in range(22):
        client.pair(rig, 1.0, 0.05)
        rig.receive(client.heartbeat.frame_id, client.heartbeat.pack(2))
        seen.update(client.read(rig.step_period()))
    state, fault, torque, _ = seen["DRV1_STATUS"]
    assert state == DriveState.ARMED and fault == DriveFault.CLAMP
    assert torque == pytest.approx(0.5, abs=1e-3)  # what the drive really delivers
    assert seen["DRV2_STATUS"][1] == DriveFault.NONE
    rig.receive(client.estop.frame_id, client.estop.pack(0, 1))
    client.pair(rig, 1.0, 0.05)
    rig.step_period()
    assert [d.state for d in rig.drives] == [DriveState.FAULT, DriveState.FAULT]
    assert all(d.faults == DriveFault.ESTOP for d in rig.drives)


def test_rejected_frames_are_counted_and_never_applied():
    rig = Rig(scenario(), CODEC, lockstep=True)
    client = Client()
    rig.boundary()
    good = client.cmd1.pack(0.2, TORQUE)
    rig.receive(client.cmd1.frame_id, good[:7])  # wrong DLC
    bad = bytearray(good)
    bad[7] ^= 1
    rig.receive(client.cmd1.frame_id, bytes(bad))  # bad CRC
    assert rig.drives[0].state is DriveState.IDLE
    rig.receive(client.cmd1.frame_id, good)  # accepted: arms
    rig.receive(client.cmd1.frame_id, good)  # same counter again: stale
    assert rig.drives[0].output == pytest.approx(0.2)
    jumped = None
    for _ in range(6):
        jumped = client.cmd1.pack(0.4, TORQUE)
    assert jumped is not None
    rig.receive(client.cmd1.frame_id, jumped)  # counter jump of 6 > 3
    assert rig.drives[0].output == pytest.approx(0.2)
    reasons = rig.summary().rejected["DRV1_CMD"]
    assert reasons == Rejections(dlc=1, crc=1, stale=1, counter_jump=1)
    assert rig.summary().received["DRV1_CMD"] == 1


def test_sent_frame_faults_freeze_corrupt_and_delay():
    faults = (
        FaultConfig(kind="counter_freeze", message="ENC_POS", start_s=0.005, duration_s=0.003),
        FaultConfig(kind="corrupt_crc", message="DRV2_STATUS", probability=1.0),
        FaultConfig(kind="delay", message="DRV1_STATUS", delay_s=0.0025),
    )
    rig = Rig(scenario(faults=faults), CODEC, lockstep=False, release="start")
    counters = []
    by_time: list[tuple[int, str, bytes]] = []
    for j in range(300):  # one sub-step at a time, as the realtime shell wakes for delayed frames
        frames = rig.advance_to(j)
        if j % 10 == 0:
            frames += rig.boundary()
        for f in frames:
            by_time.append((rig.j, rig.name_of(f.arbitration_id), f.data))
            if rig.name_of(f.arbitration_id) == "ENC_POS":
                counters.append(f.data[6] & 15)
    assert counters[:12] == [0, 1, 2, 3, 4, 4, 4, 4, 5, 6, 7, 8]
    rx = CODEC.receiver("CTRL")
    drv2 = [d for _, n, d in by_time if n == "DRV2_STATUS"]
    assert drv2
    for data in drv2:
        with pytest.raises(CrcError):
            rx.unpack(CODEC.frame_id("DRV2_STATUS"), data)
    drv1_times = [j for j, n, _ in by_time if n == "DRV1_STATUS"]
    assert drv1_times[:3] == [25, 125, 225]  # 2.5 ms late, at the sub-step


def test_encoder_velocity_estimate_and_saturation():
    sc = scenario()
    rig = Rig(sc, CODEC, lockstep=False, release="start")
    client = Client()
    vel = None
    for k in range(600):
        frames = rig.advance_to(10 * k) + rig.boundary()
        for f in frames:
            if rig.name_of(f.arbitration_id) == "ENC_POS":
                _, vel, status = client.rx.unpack(f.arbitration_id, f.data)[1]
    true = rig.x[S.OMEGA]
    assert vel is not None and abs(true) > 1.0  # the unpowered inverted pendulum falls
    assert vel == pytest.approx(true, rel=0.05)
    assert status == EncoderStatus.OK


# ---------------------------------------------------------------- E2E burst: PROTOCOL

CMD1_ID = CODEC.frame_id("DRV1_CMD")


class Stream:
    """A good controller against a realtime rig at explicit plant times.

    Period ``k`` (plant time ``k`` ms): integrate to it, take the boundary's
    frames, a heartbeat every 100 ms, then a valid TORQUE pair. Bad frames are
    fed in between by the test, with :meth:`bad1`.
    """

    def __init__(self, **kw) -> None:
        self.rig = Rig(scenario(**kw), CODEC, lockstep=False, release="start")
        self.client = Client()
        self.k = 0
        self.good1 = b""
        self.status1: list[tuple[float, tuple]] = []
        self.period()
        assert [d.state for d in self.rig.drives] == [DriveState.ARMED, DriveState.ARMED]

    def period(self, mode: int = TORQUE) -> None:
        rig, c = self.rig, self.client
        rig.advance_to(self.k * rig.n_sub)
        seen = c.read(rig.boundary())
        if "DRV1_STATUS" in seen:
            self.status1.append((rig.t, seen["DRV1_STATUS"]))
        if self.k % 100 == 0:
            rig.receive(c.heartbeat.frame_id, c.heartbeat.pack(2))
        self.good1 = c.cmd1.pack(0.1, mode)
        rig.receive(CMD1_ID, self.good1)
        rig.receive(c.cmd2.frame_id, c.cmd2.pack(0.1, mode))
        self.k += 1

    def periods(self, n: int) -> None:
        for _ in range(n):
            self.period()

    def bad1(self, data: bytes) -> None:
        self.rig.receive(CMD1_ID, data)

    def corrupted1(self) -> bytes:
        """The last good DRV1_CMD with its CRC byte spoiled."""
        data = bytearray(self.good1)
        data[CODEC.message("DRV1_CMD").crc_byte] ^= 0x5A
        return bytes(data)

    @property
    def states(self) -> list[DriveState]:
        return [d.state for d in self.rig.drives]


def test_five_corrupted_drv1_commands_within_100_ms_fault_drv1_only_with_protocol():
    st = Stream()
    for i in range(5):  # one corrupted frame every 20 ms: five within 80 ms
        st.periods(20)
        assert st.states == [DriveState.ARMED, DriveState.ARMED], i
        st.bad1(st.corrupted1())
    t_trip = st.rig.t
    assert st.states == [DriveState.FAULT, DriveState.ARMED]
    assert st.rig.drives[0].faults == DriveFault.PROTOCOL and st.rig.drives[0].output == 0.0
    (tr,) = (tr for tr in st.rig.transitions if tr.new is DriveState.FAULT)
    assert (tr.drive, tr.cause, tr.t) == ("DRV1", "protocol", t_trip)
    assert tr.faults == DriveFault.PROTOCOL
    assert t_trip == pytest.approx(0.100)  # the 5th at 100 ms, 80 ms after the 1st
    assert any("[protocol] 5 rejected commands in 80.0 ms" in text for _, text in st.rig.log_lines)
    st.periods(30)  # the good TORQUE stream goes on: latched, never re-armed by it
    assert st.states == [DriveState.FAULT, DriveState.ARMED]
    after = [v for t, v in st.status1 if t > t_trip]
    assert after and all(v[0] == DriveState.FAULT and v[1] == DriveFault.PROTOCOL for v in after)
    summary = st.rig.summary()
    assert summary.rejected["DRV1_CMD"] == Rejections(crc=5)
    assert summary.rejected["DRV2_CMD"].total == 0
    assert summary.fault_trips == {"DRV1": {"PROTOCOL": 1}, "DRV2": {}}
    assert summary.watchdog_trips["DRV1"] == WatchdogTrips(0, 0)
    assert summary.drives["DRV1"].fault_names == "PROTOCOL"
    assert summary.drives["DRV2"].state is DriveState.ARMED
    assert RigCounts.from_dict(json.loads(json.dumps(summary.to_dict()))) == summary
    st.period(DISABLE)  # disable, then enable
    assert st.states == [DriveState.IDLE, DriveState.IDLE]
    st.period()
    assert st.states == [DriveState.ARMED, DriveState.ARMED]


def test_four_corrupted_commands_within_100_ms_are_only_counted():
    st = Stream()
    for _ in range(4):
        st.periods(20)
        st.bad1(st.corrupted1())
    st.periods(200)
    assert st.states == [DriveState.ARMED, DriveState.ARMED]
    summary = st.rig.summary()
    assert summary.rejected["DRV1_CMD"] == Rejections(crc=4)
    assert summary.fault_trips == {"DRV1": {}, "DRV2": {}}


def test_five_corrupted_commands_spread_over_one_second_are_only_counted():
    st = Stream()
    for _ in range(5):  # at 0, 250, 500, 750, 1000 ms
        st.bad1(st.corrupted1())
        st.periods(250)
    assert st.rig.t == pytest.approx(1.25)
    assert st.states == [DriveState.ARMED, DriveState.ARMED]
    summary = st.rig.summary()
    assert summary.rejected["DRV1_CMD"] == Rejections(crc=5)  # or this checks nothing
    assert summary.fault_trips == {"DRV1": {}, "DRV2": {}}


def test_stale_replays_interleaved_at_2000_per_s_fault_the_drive():
    st = Stream()
    st.periods(10)
    first = None
    while st.states[0] is DriveState.ARMED and st.k < 100:
        st.period()
        first = st.rig.t if first is None else first
        st.bad1(st.good1)  # two replays of each good frame: stale, 2000 per second
        st.bad1(st.good1)
    assert st.states == [DriveState.FAULT, DriveState.ARMED]
    (tr,) = (tr for tr in st.rig.transitions if tr.new is DriveState.FAULT)
    assert first is not None and tr.t - first == pytest.approx(0.002)  # 5th replay, 3rd period
    assert st.rig.drives[0].faults == DriveFault.PROTOCOL
    assert st.rig.summary().rejected["DRV1_CMD"] == Rejections(stale=6)
    assert st.rig.summary().received["DRV1_CMD"] == 11 + 3


def test_every_rejection_reason_counts_for_its_own_drive_only():
    st = Stream()
    c = st.client
    st.bad1(st.good1[:7])  # DLC
    st.period()
    st.bad1(st.corrupted1())  # CRC
    st.period()
    st.bad1(st.good1)  # stale
    for _ in range(5):  # not addressed to a drive: count towards no burst
        bad = bytearray(c.heartbeat.pack(2))
        bad[CODEC.message("CTRL_HEARTBEAT").crc_byte] ^= 0x01
        st.rig.receive(c.heartbeat.frame_id, bytes(bad))
    for _ in range(4):  # DRV2's: below its burst, and not DRV1's
        st.rig.receive(c.cmd2.frame_id, b"")
    st.period()
    st.bad1(b"")  # DLC 0
    assert st.states == [DriveState.ARMED, DriveState.ARMED]
    forger = CODEC.encoder("DRV1_CMD")
    forger.reset((c.cmd1.counter + 4) & 15)  # 5 ahead of the last accepted: a jump
    st.bad1(forger.pack(0.4, TORQUE))
    assert st.states == [DriveState.FAULT, DriveState.ARMED]
    summary = st.rig.summary()
    assert summary.rejected["DRV1_CMD"] == Rejections(dlc=2, crc=1, stale=1, counter_jump=1)
    assert summary.rejected["DRV2_CMD"] == Rejections(dlc=4)
    assert summary.rejected["CTRL_HEARTBEAT"] == Rejections(crc=5)
    assert summary.fault_trips == {"DRV1": {"PROTOCOL": 1}, "DRV2": {}}


def test_corrupt_pairs_fault_both_drives_with_protocol_at_the_fifth_period_in_lockstep():
    rig = Rig(scenario(), CODEC, lockstep=True)
    client = Client()
    arm(rig, client)
    for _ in range(10):
        client.pair(rig, 0.1, 0.1)
        rig.step_period()
    t_first = rig.t
    for _ in range(80):
        for name, enc in (("DRV1_CMD", client.cmd1), ("DRV2_CMD", client.cmd2)):
            bad = bytearray(enc.pack(0.3, TORQUE))
            bad[CODEC.message(name).crc_byte] ^= 0x5A
            rig.receive(enc.frame_id, bytes(bad))
        rig.step_period()
    faults = [tr for tr in rig.transitions if tr.new is DriveState.FAULT]
    assert [(tr.drive, tr.cause) for tr in faults] == [("DRV1", "protocol"), ("DRV2", "protocol")]
    assert [tr.t for tr in faults] == pytest.approx([t_first + 0.004] * 2)
    summary = rig.summary()
    assert summary.fault_trips == {"DRV1": {"PROTOCOL": 1}, "DRV2": {"PROTOCOL": 1}}
    assert summary.watchdog_trips["DRV1"] == WatchdogTrips(0, 0)  # FAULT before 50 ms
    assert summary.rejected["DRV1_CMD"].crc == 80


def test_frames_withdrawn_before_their_send_give_their_counters_back():
    """The realtime shell withdraws a period's frames that a host stall made stale:
    they are not counted as sent, and the next ENC_POS takes the withdrawn counter
    (no receiver saw it, so the controller sees a step of one, not a lost frame)."""
    rig = Rig(scenario(), CODEC, lockstep=False)
    counter = CODEC.counter_reader("ENC_POS")
    enc_id = CODEC.frame_id("ENC_POS")
    first = [f for f in rig.boundary() if f.arbitration_id == enc_id]
    rig.advance_to(rig.n_sub)
    stale = rig.boundary()
    (stale_enc,) = [f for f in stale if f.arbitration_id == enc_id]
    assert counter(stale_enc.data) == (counter(first[0].data) + 1) & 15
    rig.withdraw(stale)
    assert rig.sent["ENC_POS"] == 1
    rig.advance_to(5 * rig.n_sub)  # the periods the stall took
    (fresh,) = [f for f in rig.boundary() if f.arbitration_id == enc_id]
    assert counter(fresh.data) == counter(stale_enc.data)
    assert rig.sent["ENC_POS"] == 2
