"""The emulator process with ``--profile odrive`` on a private unixcan bus, driven by a script.

The client is an ODrive master made of dadhil's own codecs: it arms both axes
with CAN Simple (``dadhil.protocol.odrive``), sends torque pairs, reads the
load encoder's ENC_POS with the DBC codec and the axes' heartbeats. Lockstep
gives exact plant times (the k-th ENC_POS is plant time k * period); the
silent-client run is realtime, where a watchdog is a matter of the clock.
"""

from __future__ import annotations

import itertools
import math
import queue
import shutil
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import can
import pytest
from emulator_process import Emulator, start_emulator
from emulator_process import assert_clean_exit as assert_clean_emulator_exit

from dadhil.config import load_scenario
from dadhil.protocol import odrive as od
from dadhil.protocol.codec import Codec
from dadhil.protocol.odrive import AxisError, AxisState, ControlMode, InputMode, OdriveCmd

pytestmark = pytest.mark.integration

CODEC = Codec.load()
ENC_POS = CODEC.frame_id("ENC_POS")
NODES = (1, 2)
PERIOD = 0.001
NAN = bytes.fromhex("0000c07f00000000")  # Set_Input_Torque with a float32 NaN


@dataclass
class Frame:
    stamp: float  # sender's time.time() at send (unixcan)
    k: int  # index of the last ENC_POS received before it (plant period in lockstep)
    frame_id: int
    data: bytes


@dataclass
class Master:
    """A scripted ODrive master: CAN Simple out, records what the emulator sends."""

    base: str
    channel: str
    frames: list[Frame] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.bus = can.Bus(interface="unixcan", channel=self.channel, base_dir=self.base)
        self.enc: queue.Queue[Frame] = queue.Queue()
        self.enc_rx = CODEC.receiver(messages=["ENC_POS"])
        self.last_torque_at = 0.0
        self._k = -1
        self._stop = False
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop:
            try:
                msg = self.bus.recv(0.2)
            except can.CanError:
                return
            if msg is None:
                continue
            if msg.arbitration_id == ENC_POS:
                self._k += 1
            frame = Frame(msg.timestamp, self._k, msg.arbitration_id, bytes(msg.data))
            self.frames.append(frame)
            if msg.arbitration_id == ENC_POS:
                self.enc.put(frame)

    def next_enc(self, timeout: float = 30.0) -> Frame:
        return self.enc.get(timeout=timeout)

    def counts(self, frame: Frame) -> int:
        """ENC_POS Position through the DBC codec, E2E checked (every frame is read)."""
        return int(self.enc_rx.unpack(frame.frame_id, frame.data)[1][0])

    def send(self, node: int, cmd: OdriveCmd, data: bytes) -> None:
        msg = can.Message(arbitration_id=od.frame_id(node, cmd), data=data, is_extended_id=False)
        self.bus.send(msg, 5.0)

    def modes(self) -> None:
        for node in NODES:
            modes = od.set_controller_mode(ControlMode.TORQUE_CONTROL, InputMode.PASSTHROUGH)
            self.send(node, OdriveCmd.SET_CONTROLLER_MODE, modes)

    def arm(self) -> None:
        self.modes()
        for node in NODES:
            state = od.set_axis_state(AxisState.CLOSED_LOOP_CONTROL)
            self.send(node, OdriveCmd.SET_AXIS_STATE, state)

    def torques(self, t1: float, t2: float) -> None:
        for node, torque in zip(NODES, (t1, t2), strict=True):
            self.send(node, OdriveCmd.SET_INPUT_TORQUE, od.set_input_torque(torque))
        self.last_torque_at = time.time()

    def nan_torques(self) -> None:
        for node in NODES:
            self.send(node, OdriveCmd.SET_INPUT_TORQUE, NAN)

    def heartbeats(self, node: int) -> list[tuple[Frame, od.Heartbeat]]:
        fid = od.frame_id(node, OdriveCmd.HEARTBEAT)
        return [(f, od.parse_heartbeat(f.data, fid)) for f in self.frames if f.frame_id == fid]

    def of(self, frame_id: int) -> list[Frame]:
        return [f for f in self.frames if f.frame_id == frame_id]

    def close(self) -> None:
        self._stop = True
        self._thread.join(2)
        self.bus.shutdown()


def start(base: str, channel: str, *args: str) -> Emulator:
    return start_emulator(base, channel, "--profile", "odrive", *args)


def assert_clean_exit(emulator: Emulator, base: str, channel: str) -> None:
    assert_clean_emulator_exit(emulator, base, channel)
    assert "(odrive drives)" in emulator.stdout
    assert emulator.summary["profile"] == "odrive"


# --------------------------------------------------------------------------- lockstep

ARM_K = 50  # both axes armed: the release
LAST_TORQUE_K = 299  # then NaN pairs: they tick the clock, the watchdog trips at k = 349
PERIODS = 420


def policy(k: int, master: Master) -> None:
    if k == ARM_K:
        master.arm()  # before the torques of the same period
    if k <= LAST_TORQUE_K:
        # Idle axes ignore the torques; armed, drive 2 pushes the load negative.
        master.torques(0.05, 0.45)
    else:
        master.nan_torques()


@pytest.fixture(scope="module")
def lockstep_run() -> Iterator[tuple[Master, Emulator, str, str, list[int]]]:
    base = tempfile.mkdtemp(prefix="dho")
    channel = "odls"
    master = Master(base, channel)
    emulator = start(base, channel, "--timing", "lockstep")
    counts: list[int] = []
    try:
        # Lockstep starts at the first frame the emulator acts on: say hello until it does.
        give_up = time.monotonic() + 30
        while master.enc.empty():
            assert time.monotonic() < give_up, "no ENC_POS from the emulator"
            assert emulator.proc.poll() is None, emulator.finish(None).stderr
            master.modes()
            time.sleep(0.02)
        for k in range(PERIODS):
            frame = master.next_enc()
            assert frame.k == k
            counts.append(master.counts(frame))
            policy(k, master)
        counts.append(master.counts(master.next_enc()))  # the answer to the last pair
        time.sleep(0.05)
    finally:
        emulator.finish()
        master.close()
    try:
        yield master, emulator, base, channel, counts
    finally:
        shutil.rmtree(base, ignore_errors=True)


def test_lockstep_arming_releases_and_the_load_moves_with_the_torques(lockstep_run):
    _, emulator, base, channel, counts = lockstep_run
    assert_clean_exit(emulator, base, channel)
    # Held by the brake until both axes are in closed loop (the odrive release).
    assert set(counts[: ARM_K + 1]) == {counts[0]}
    assert emulator.summary["released_at_s"] == pytest.approx(ARM_K * PERIOD)
    # Drive 2 pushes 0.4 N m more than drive 1: 4 N m on the load, against 0.05 of gravity.
    cpr = load_scenario("paper").encoder.counts_per_rev
    assert counts[LAST_TORQUE_K] - counts[0] < -0.2 * cpr / (2 * math.pi)  # beyond -0.2 rad
    moving = counts[ARM_K + 5 : LAST_TORQUE_K + 2]
    assert all(b <= a for a, b in itertools.pairwise(moving))
    axes = emulator.summary["axes"]
    for name in ("DRV1", "DRV2"):
        assert axes[name]["ignored"] == ARM_K  # torques before the arming, counted
        assert axes[name]["rejected"] == {"SignalValueError": PERIODS - 1 - LAST_TORQUE_K}


def test_lockstep_heartbeats_follow_the_axes_and_report_the_watchdog(lockstep_run):
    master, emulator, _, _, _ = lockstep_run
    for node in NODES:
        beats = [(f.k, hb) for f, hb in master.heartbeats(node)]
        assert [k for k, _ in beats] == [0, 100, 200, 300, 400]  # every 100 ms of plant time
        states = [(hb.axis_state, hb.axis_error) for _, hb in beats]
        assert states[0] == (AxisState.IDLE, AxisError.NONE)
        assert states[1:4] == [(AxisState.CLOSED_LOOP_CONTROL, AxisError.NONE)] * 3
        assert states[4] == (AxisState.IDLE, AxisError.WATCHDOG_TIMER_EXPIRED)
        estimates = master.of(od.frame_id(node, OdriveCmd.GET_ENCODER_ESTIMATES))
        assert [f.k for f in estimates] == list(range(0, PERIODS + 1, 10))
    axes = emulator.summary["axes"]
    for name, node in (("DRV1", 1), ("DRV2", 2)):
        axis = axes[name]
        assert axis["node_id"] == node and axis["state"] == "IDLE"
        assert axis["axis_error"] == int(AxisError.WATCHDOG_TIMER_EXPIRED)
        assert axis["trips"]["watchdog"] == 1
    trip = "t=0.3490 s odrive1: CLOSED_LOOP_CONTROL -> IDLE"
    assert trip in emulator.stderr  # 50 ms after the last valid torque at k = 299
    assert "DRV1_STATUS" not in emulator.summary["sent"]


# --------------------------------------------------------------------------- realtime


def test_realtime_silent_master_trips_the_watchdog(bus_dir, rt):
    channel = "odrt"
    master = Master(bus_dir, channel)
    emulator = start(bus_dir, channel, *rt.rate_args, "--timing", "realtime")
    try:
        give_up = time.monotonic() + rt.timeout(30)
        while not master.heartbeats(1):
            assert time.monotonic() < give_up, "no heartbeat from the emulator"
            assert emulator.proc.poll() is None, emulator.finish(None).stderr
            time.sleep(0.01)
        master.arm()
        armed = time.monotonic()
        while time.monotonic() - armed < 0.3:  # 300 ms of torques, then silence
            master.next_enc(5)
            master.torques(0.05, 0.05)
        last = master.last_torque_at
        time.sleep(0.35)
    finally:
        emulator.finish()
        master.close()
    assert_clean_exit(emulator, bus_dir, channel)
    for node in NODES:
        before = [hb for f, hb in master.heartbeats(node) if f.stamp <= last]
        assert before[-1].axis_state is AxisState.CLOSED_LOOP_CONTROL
        after = [(f.stamp, hb) for f, hb in master.heartbeats(node) if f.stamp > last]
        # A heartbeat every 100 ms: the first one after the silence may still be armed,
        # the first one that is not says why, at most one heartbeat period after the trip.
        stamp, tripped = next((s, hb) for s, hb in after if hb.axis_state is AxisState.IDLE)
        assert tripped.axis_error is AxisError.WATCHDOG_TIMER_EXPIRED
        assert 0.050 <= stamp - last <= 0.050 + 2 * rt.period_s + 0.100 + 0.010
    for name in ("DRV1", "DRV2"):
        axis = emulator.summary["axes"][name]
        assert axis["state"] == "IDLE" and axis["trips"]["watchdog"] == 1
    assert emulator.summary["released_at_s"] is not None
