"""The firmware emulator as a real process on a unixcan bus, driven by a scripted client.

The client is not the controller: it sends DBC frames made with the codec and
records every frame the emulator sends. Lockstep runs give exact plant times
(the client counts ENC_POS frames: the k-th one is plant time k * period);
realtime runs use the unixcan frame timestamps (the sender's clock at send), at
the rate this host holds (the ``rt`` fixture, tests/conftest.py): what they check
is behaviour in wall time (a 50 ms watchdog, a 100 ms silence), whatever the rate.
"""

from __future__ import annotations

import contextlib
import itertools
import queue
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import pytest
from emulator_process import Emulator, assert_clean_exit, start_emulator

from dadhil.protocol.codec import Codec
from dadhil.protocol.errors import CrcError
from dadhil.protocol.values import DriveFault, DriveMode, DriveState

pytestmark = pytest.mark.integration

CODEC = Codec.load()
ID = {name: CODEC.frame_id(name) for name in CODEC.messages}
NAME = {fid: name for name, fid in ID.items()}
PERIOD = 0.001  # lockstep runs: the scenario's 1 kHz
TORQUE = int(DriveMode.TORQUE)
DISABLE = int(DriveMode.DISABLE)
INIT, RUNNING = 0, 2  # ControllerState values


@dataclass
class Frame:
    stamp: float  # sender's time.time() at send (unixcan)
    k: int  # index of the last ENC_POS received before it (plant period in lockstep)
    name: str
    data: bytes

    def raw(self) -> dict[str, Any]:
        """Signal values without the E2E check (to look at corrupted frames too)."""
        return dict(CODEC.database.decode_message(ID[self.name], self.data, decode_choices=False))


@dataclass
class Client:
    """A scripted bus client: sends with the codec, records what the emulator sends."""

    base: str
    channel: str
    frames: list[Frame] = field(default_factory=list)

    def __post_init__(self) -> None:
        # Reliable delivery (the sender waits while the emulator's queue is full): a
        # command pair lost to a full queue would stall a lockstep exchange for good, and
        # on a slow host the emulator still starting leaves its queue full of hellos.
        self.bus = can.Bus(
            interface="unixcan", channel=self.channel, base_dir=self.base, delivery="reliable"
        )
        self.tx = {n: CODEC.encoder(n) for n in ("DRV1_CMD", "DRV2_CMD", "CTRL_HEARTBEAT", "ESTOP")}
        self.enc: queue.Queue[Frame] = queue.Queue()
        self.sent_at: dict[str, float] = {}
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
            if msg is None or msg.arbitration_id not in NAME:
                continue
            name = NAME[msg.arbitration_id]
            if name == "ENC_POS":
                self._k += 1
            frame = Frame(msg.timestamp, self._k, name, bytes(msg.data))
            self.frames.append(frame)
            if name == "ENC_POS":
                self.enc.put(frame)

    def next_enc(self, timeout: float = 30.0) -> Frame:
        return self.enc.get(timeout=timeout)

    def send(self, name: str, *values: Any) -> bytes:
        data = self.tx[name].pack(*values)
        self.send_raw(name, data)
        return data

    def send_raw(self, name: str, data: bytes) -> None:
        self.sent_at[name] = time.time()
        self.bus.send(can.Message(arbitration_id=ID[name], data=data, is_extended_id=False), 5.0)

    def hello(self) -> None:
        """A CTRL_HEARTBEAT INIT if the emulator has room for it (none while it starts)."""
        data = self.tx["CTRL_HEARTBEAT"].pack(INIT)
        msg = can.Message(arbitration_id=ID["CTRL_HEARTBEAT"], data=data, is_extended_id=False)
        with contextlib.suppress(can.CanOperationError):
            self.bus.send(msg, 0.05)

    def pair(self, t1: float, t2: float, mode: int = TORQUE) -> None:
        self.send("DRV1_CMD", t1, mode)
        self.send("DRV2_CMD", t2, mode)

    def bad_pair(self) -> None:
        """A command pair whose CRCs are wrong: a lockstep tick that must never act."""
        for name in ("DRV1_CMD", "DRV2_CMD"):
            data = bytearray(self.tx[name].pack(0.4, TORQUE))
            data[7] ^= 0x55
            self.send_raw(name, bytes(data))

    def of(self, name: str) -> list[Frame]:
        return [f for f in self.frames if f.name == name]

    def close(self) -> None:
        self._stop = True
        self._thread.join(2)
        self.bus.shutdown()


def start(base: str, channel: str, *args: str) -> Emulator:
    return start_emulator(base, channel, *args)


def scenario_file(base: str, name: str, text: str) -> str:
    path = Path(base) / f"{name}.toml"
    path.write_text(f'base = "paper"\nname = "{name}"\n{text}')
    return str(path)


def run_lockstep(
    base: str,
    channel: str,
    periods: int,
    policy: Callable[[int, Frame, Client], None],
    *args: str,
    wait_s: float = 30.0,
) -> tuple[Client, Emulator]:
    """Answer ENC_POS(k) with ``policy(k, frame, client)`` for ``periods`` periods.

    ``wait_s``: how long one ENC_POS may take (the host's scale applied by the caller).
    """
    client = Client(base, channel)
    emulator = start(base, channel, "--timing", "lockstep", *args)
    k = -1
    try:
        # Lockstep starts at the first frame the emulator hears: say hello until it does.
        give_up = time.monotonic() + wait_s
        while client.enc.empty():
            assert time.monotonic() < give_up, "no ENC_POS from the emulator"
            assert emulator.proc.poll() is None, emulator.finish(None).stderr
            client.hello()
            time.sleep(0.02)
        for k in range(periods):
            frame = client.next_enc(wait_s)
            assert frame.k == k
            policy(k, frame, client)
        k = periods
        client.next_enc(wait_s)  # the answer to the last pair
        time.sleep(0.05)
    except queue.Empty:
        lost = k
    else:
        lost = None
    finally:
        emulator.finish()
        client.close()
    if lost is not None:
        # A lockstep exchange that lost a frame waits forever: say where, and what each
        # end counted (a unixcan drop, a rejection), not just that a queue was empty.
        raise AssertionError(
            f"no ENC_POS {lost} within {wait_s:.0f} s; client bus: {client.bus.stats}; "
            f"emulator exit {emulator.returncode}, stderr: {emulator.stderr[-1500:]}"
        )
    return client, emulator


def statuses(client: Client, name: str) -> list[tuple[int, dict[str, Any]]]:
    return [(f.k, f.raw()) for f in client.of(name)]


# --------------------------------------------------------------------------- lockstep session


def session_policy(k: int, frame: Frame, c: Client) -> None:
    """Boot, arm, starve the watchdog, re-arm with rejected frames and a clamp, ESTOP."""
    if k % 100 == 0 or k == 250:
        c.send("CTRL_HEARTBEAT", RUNNING if k >= 250 else INIT)  # RUNNING releases the brake
    if k < 250:
        c.pair(0.0, 0.0, DISABLE)  # waiting for the boot (200 ms)
    elif k < 300:
        c.pair(0.1, 0.1)  # armed; the last valid command is at k = 299
    elif k < 400:
        c.bad_pair()  # ticks the clock, never valid: the watchdog must trip at k = 349
    elif k == 400:
        c.pair(0.0, 0.0, DISABLE)  # clears the fault
    elif k < 460:
        if k == 420:
            c.send_raw("DRV1_CMD", c.tx["DRV1_CMD"].pack(0.3, TORQUE)[:6])  # wrong DLC
        if k == 421:
            stale = c.send("DRV1_CMD", 1.0, TORQUE)
            c.send_raw("DRV1_CMD", stale)  # repeated counter: stale
            c.send("DRV2_CMD", 0.1, TORQUE)
            return
        if 430 <= k < 440:
            data = bytearray(c.tx["DRV2_CMD"].pack(0.4, TORQUE))
            data[7] ^= 0x0F
            c.send_raw("DRV2_CMD", bytes(data))  # bad CRC, torque 0.4: must not act
        c.pair(1.0, 0.1)  # drive 1 asks for twice its 0.5 N m limit
    else:
        if k == 460:
            c.send("ESTOP", 0, 1)  # EXTERNAL, OPERATOR
        c.pair(0.1, 0.1)


# The session's 100 bad pairs are there to starve the command watchdog: with the
# drives' E2E burst rule at its default (5 within 100 ms) PROTOCOL would trip at the
# fifth, so the session raises it out of reach; the burst has its own test below.
SESSION_SCENARIO = """
[protocol]
e2e_burst = 1000
"""


@pytest.fixture(scope="module")
def session(host_plan: Any) -> Iterator[tuple[Client, Emulator, str, str]]:
    base = tempfile.mkdtemp(prefix="dht")
    try:
        path = scenario_file(base, "session", SESSION_SCENARIO)
        client, emulator = run_lockstep(
            base, "sess", 480, session_policy, "--scenario", path, wait_s=host_plan.timeout(30)
        )
        yield client, emulator, base, "sess"
    finally:
        shutil.rmtree(base, ignore_errors=True)


def state_at(client: Client, name: str, k: int) -> dict[str, Any]:
    return dict(statuses(client, name))[k]


def test_lockstep_arming_sequence_boot_idle_armed(session):
    client, emulator, base, channel = session
    assert_clean_exit(emulator, base, channel)
    seen = [(k, s["State"]) for k, s in statuses(client, "DRV1_STATUS")]
    assert [s for k, s in seen if k < 200] == [DriveState.BOOT] * 20
    assert {s for k, s in seen if 200 <= k < 250} == {DriveState.IDLE}
    # The status of k = 250 goes out before the arming pair of k = 250 is read.
    assert state_at(client, "DRV1_STATUS", 250)["State"] == DriveState.IDLE
    assert state_at(client, "DRV1_STATUS", 260)["State"] == DriveState.ARMED
    assert state_at(client, "DRV2_STATUS", 260)["State"] == DriveState.ARMED
    assert emulator.summary["released_at_s"] == pytest.approx(0.250)


def test_lockstep_watchdog_trips_50_ms_after_the_last_valid_command(session):
    client, emulator, _, _ = session
    trips = [t for t in emulator.summary["transitions"] if t["cause"] == "watchdog"]
    assert [t["drive"] for t in trips] == ["DRV1", "DRV2"]
    last_valid = 299 * PERIOD
    for trip in trips:
        assert 0.050 - 1e-9 <= trip["t"] - last_valid <= 0.050 + 2 * PERIOD
    assert state_at(client, "DRV1_STATUS", 340)["State"] == DriveState.ARMED
    after = state_at(client, "DRV1_STATUS", 350)
    assert after["State"] == DriveState.FAULT and after["Fault"] == DriveFault.TIMEOUT
    assert emulator.summary["watchdog_trips"]["DRV1"]["TIMEOUT"] == 1
    assert "t=0.3490 s DRV1: ARMED -> FAULT (TIMEOUT) [watchdog]" in emulator.stderr


def test_lockstep_clamp_is_flagged_while_armed(session):
    client, _, _, _ = session
    for k in (430, 440, 450):
        drv1 = state_at(client, "DRV1_STATUS", k)
        assert drv1["State"] == DriveState.ARMED  # a flag, not a FAULT
        assert drv1["Fault"] == DriveFault.CLAMP
        assert drv1["TorqueMeas"] == pytest.approx(0.5, abs=2e-3)
        drv2 = state_at(client, "DRV2_STATUS", k)
        assert drv2["Fault"] == DriveFault.NONE


def test_lockstep_rejected_frames_are_counted_and_never_applied(session):
    client, emulator, _, _ = session
    rejected = emulator.summary["rejected"]
    assert rejected["DRV1_CMD"] == {"dlc": 1, "crc": 100, "stale": 1, "counter_jump": 0}
    assert rejected["DRV2_CMD"]["crc"] == 110
    # The ten bad frames asked for 0.4 N m; drive 2 kept delivering its valid 0.1 N m.
    for k in (440, 450):
        assert state_at(client, "DRV2_STATUS", k)["TorqueMeas"] == pytest.approx(0.1, abs=2e-3)
    # During the 100 corrupt pairs the drives were never re-armed by them.
    for k in range(360, 400, 10):
        assert state_at(client, "DRV1_STATUS", k)["State"] == DriveState.FAULT
    assert emulator.summary["received"]["DRV1_CMD"] == 480 - 100 - 1 + 1


def test_lockstep_estop_disarms_both_drives_at_once(session):
    client, emulator, _, _ = session
    for name in ("DRV1_STATUS", "DRV2_STATUS"):
        assert state_at(client, name, 460)["State"] == DriveState.ARMED
        after = state_at(client, name, 470)
        assert after["State"] == DriveState.FAULT and after["Fault"] & DriveFault.ESTOP
        assert state_at(client, name, 479 - 9)["State"] == DriveState.FAULT  # TORQUE ignored
    estops = [t for t in emulator.summary["transitions"] if t["cause"] == "estop"]
    assert [t["t"] for t in estops] == pytest.approx([0.460, 0.460])


def test_lockstep_waits_for_a_frame_it_receives_not_a_foreign_one(bus_dir):
    """On a shared bus a foreign ID (0x555) is counted as ignored and does not start the clock."""
    client = Client(bus_dir, "fgn")
    emulator = start(bus_dir, "fgn", "--timing", "lockstep")
    foreign = can.Message(arbitration_id=0x555, data=bytes(8), is_extended_id=False)
    try:
        give_up = time.monotonic() + 30
        assert emulator.proc.stderr is not None
        head = []
        while not head or "lockstep run" not in head[-1]:  # it waits for the controller now
            head.append(emulator.proc.stderr.readline())
            assert head[-1], "".join(head)  # exited before its run
        for _ in range(50):
            client.bus.send(foreign, 5.0)
            time.sleep(0.02)
        time.sleep(1.0)
        assert client.of("ENC_POS") == [], "a foreign frame started the lockstep clock"
        hello = time.time()
        while client.enc.empty():
            assert time.monotonic() < give_up, "no ENC_POS after the heartbeat"
            client.hello()
            time.sleep(0.02)
    finally:
        emulator.finish()
        client.close()
    assert_clean_exit(emulator, bus_dir, "fgn")
    assert client.of("ENC_POS")[0].stamp >= hello
    assert emulator.summary["ignored_frames"] == 50  # it heard them all: or this checks nothing


# --------------------------------------------------------------------------- determinism


def closed_loop_policy(k: int, frame: Frame, c: Client) -> None:
    """A deterministic answer that depends on what the emulator sent (a closed loop)."""
    if k % 50 == 0 or k == 210:
        c.send("CTRL_HEARTBEAT", RUNNING if k >= 210 else INIT)
    if k < 210:
        c.pair(0.0, 0.0, DISABLE)
        return
    position = int.from_bytes(frame.data[0:4], "little", signed=True)
    u = max(-0.2, min(0.2, -0.002 * (position - 200)))
    c.pair(0.05 + max(u, 0.0), 0.05 + max(-u, 0.0))


DETERMINISM_FAULTS = (
    "--fault",
    "drop:message=DRV1_STATUS,probability=0.3",
    "--fault",
    "corrupt_crc:message=ENC_POS,probability=0.1",
    "--fault",
    "delay:message=DRV2_STATUS,delay_s=0.002,jitter_s=0.004",
    "--fault",
    "drop:message=DRV1_CMD,probability=0.05",
    "--fault",
    "encoder_noise:value=0.001",
)


def test_lockstep_is_byte_identical_for_identical_input(bus_dir):
    results: dict[str, tuple[Client, Emulator]] = {}

    def run(channel: str, *extra: str) -> None:
        results[channel] = run_lockstep(
            bus_dir, channel, 420, closed_loop_policy, *DETERMINISM_FAULTS, *extra
        )

    # Two runs side by side (they compete for the CPU: lockstep must not care).
    threads = [
        threading.Thread(target=run, args=("det1",)),
        threading.Thread(
            target=run,
            args=("det2",),
        ),
    ]
    for th in threads:
        th.start()
    for th in threads:
        th.join(120)
    run("wear", "--fault", "backlash_growth:value=0.5,start_s=0.1")
    stream = {ch: [(f.name, f.data) for f in c.frames] for ch, (c, _) in results.items()}
    assert len(stream["det1"]) > 421 + 40  # ENC_POS and most status frames
    assert stream["det1"] == stream["det2"]
    for _, emulator in results.values():
        assert emulator.returncode == 0, emulator.stderr
    summary = results["det1"][1].summary
    assert summary["faults_injected"]["dropped"]["DRV1_STATUS"] > 0
    assert summary["faults_injected"]["corrupted"]["ENC_POS"] > 0
    # The wear run agrees until 0.1 s after the release (k = 210), then the plant differs.
    wear = results["wear"][0].frames
    det = results["det1"][0].frames
    split = 210 + 100
    before = [(f.name, f.data) for f in det if f.k <= split]
    assert [(f.name, f.data) for f in wear if f.k <= split] == before
    # With the preloaded dual drive the load hardly notices the wear (the point of the
    # design), but both rotors must follow the widening gap: 0.5 rad/s load side, so
    # drive 2 reports a motor speed N * 0.5 = 5 rad/s higher (motor 1 mirrored alike).
    late = [
        (a.raw()["MotorVel"], b.raw()["MotorVel"])
        for a, b in zip(
            (f for f in det if f.name == "DRV2_STATUS"),
            (f for f in wear if f.name == "DRV2_STATUS"),
            strict=False,
        )
        if a.k > split + 20
    ]
    diffs = sorted(w - d for d, w in late)
    assert len(diffs) >= 5 and all(3.0 < x < 6.0 for x in diffs)
    assert diffs[len(diffs) // 2] == pytest.approx(5.0, abs=0.6)
    wear_summary = results["wear"][1].summary
    s_end = wear_summary["plant_time_s"] - wear_summary["released_at_s"]
    expected_gap = 0.02 + 0.5 * (s_end - 0.1)
    assert wear_summary["backlash_half_gap_rad"] == pytest.approx(expected_gap, abs=1e-3)


# --------------------------------------------------------------------------- injected faults


FAULT_SCENARIO = """
[emulator]
boot_delay_s = 0.02

[[fault]]
kind = "counter_freeze"
message = "ENC_POS"
start_s = 0.05
duration_s = 0.005

[[fault]]
kind = "corrupt_crc"
message = "DRV1_STATUS"
probability = 1.0
start_s = 0.1
duration_s = 0.03

[[fault]]
kind = "delay"
message = "DRV2_STATUS"
delay_s = 0.003
start_s = 0.15
duration_s = 0.02

[[fault]]
kind = "encoder_offset"
value = 0.05
start_s = 0.2
duration_s = 0.02

[[fault]]
kind = "encoder_stuck"
start_s = 0.25
duration_s = 0.02

[[fault]]
kind = "drive_fault"
drive = 2
start_s = 0.3
fault = "OVERTEMP"

[[fault]]
kind = "drop"
message = "DRV1_CMD"
probability = 1.0
start_s = 0.35
duration_s = 0.08
"""

RELEASE_K = 30  # armed and RUNNING at k = 30: scenario time s = (k - 30) ms


def fault_policy(k: int, frame: Frame, c: Client) -> None:
    if k % 50 == 0 or k == RELEASE_K:
        c.send("CTRL_HEARTBEAT", RUNNING if k >= RELEASE_K else INIT)
    if k < RELEASE_K:
        c.pair(0.0, 0.0, DISABLE)
    else:
        c.pair(0.1, 0.1)


def test_injected_faults_are_observable_on_the_bus(bus_dir):
    path = scenario_file(bus_dir, "faults", FAULT_SCENARIO)
    client, emulator = run_lockstep(bus_dir, "flt", 500, fault_policy, "--scenario", path)
    assert emulator.returncode == 0, emulator.stderr
    enc = client.of("ENC_POS")
    assert [f.k for f in enc] == list(range(501))
    counter = [f.data[6] & 15 for f in enc]
    position = [int.from_bytes(f.data[0:4], "little", signed=True) for f in enc]
    s0 = RELEASE_K
    # counter_freeze: ENC_POS repeats its counter for 5 ms from s = 50 ms.
    assert counter[s0 + 50 : s0 + 55] == [counter[s0 + 49]] * 5
    assert counter[s0 + 55] == (counter[s0 + 49] + 1) & 15
    # corrupt_crc: DRV1_STATUS fails its CRC check in [100, 130) ms, passes outside.
    rx = CODEC.receiver("CTRL")
    outcome = {}
    for f in client.of("DRV1_STATUS"):
        rx.reset()
        try:
            rx.unpack(ID["DRV1_STATUS"], f.data)
            outcome[f.k] = "ok"
        except CrcError:
            outcome[f.k] = "crc"
    assert [outcome[k] for k in (s0 + 90, s0 + 100, s0 + 110, s0 + 120, s0 + 130)] == [
        "ok", "crc", "crc", "crc", "ok",
    ]  # fmt: skip
    # delay: DRV2_STATUS due at 150 and 160 ms comes 3 periods late.
    drv2_k = [f.k for f in client.of("DRV2_STATUS")]
    assert s0 + 150 not in drv2_k and s0 + 153 in drv2_k and s0 + 163 in drv2_k
    assert s0 + 140 in drv2_k and s0 + 170 in drv2_k
    # encoder_offset: +0.05 rad (130 counts) in [200, 220) ms.
    step = 0.05 * 16384 / (2 * 3.141592653589793)
    assert position[s0 + 200] - position[s0 + 199] == pytest.approx(step, abs=6)
    assert position[s0 + 220] - position[s0 + 219] == pytest.approx(-step, abs=6)
    # encoder_stuck: the reading holds for 20 ms from 250 ms while the pendulum moves.
    assert len(set(position[s0 + 250 : s0 + 270])) == 1
    assert abs(position[s0 + 270] - position[s0 + 250]) >= 5
    # drive_fault: DRV2 enters FAULT with OVERTEMP at 300 ms.
    drv2 = dict(statuses(client, "DRV2_STATUS"))
    assert drv2[s0 + 290]["State"] == DriveState.ARMED
    assert drv2[s0 + 300]["State"] == DriveState.FAULT
    assert drv2[s0 + 300]["Fault"] == DriveFault.OVERTEMP
    # drop of received DRV1_CMD from 350 ms: the last one arrives at 349 ms, the
    # command watchdog trips 50 ms later.
    trip = next(t for t in emulator.summary["transitions"] if t["cause"] == "watchdog")
    assert trip["drive"] == "DRV1"
    assert trip["t"] == pytest.approx((s0 + 349) * PERIOD + 0.050)
    drv1 = dict(statuses(client, "DRV1_STATUS"))
    assert drv1[s0 + 400]["State"] == DriveState.FAULT
    assert drv1[s0 + 400]["Fault"] == DriveFault.TIMEOUT
    assert emulator.summary["faults_injected"]["dropped"]["DRV1_CMD"] == 80
    assert emulator.summary["received"]["DRV1_CMD"] == 500 - 80


def test_realtime_drop_and_bus_silence(bus_dir, rt):
    client = Client(bus_dir, "rtf")
    emulator = start(
        bus_dir, "rtf", *rt.rate_args,
        "--timing", "realtime", "--release", "start", "--duration", "1.2",
        "--fault", "drop:message=ENC_POS,probability=0.2,start_s=0.2,duration_s=0.4",
        "--fault", "bus_silence:start_s=0.7,duration_s=0.1",
    )  # fmt: skip
    try:
        emulator.finish(sig=None, timeout=rt.timeout(60))
    finally:
        client.close()
    assert_clean_exit(emulator, bus_dir, "rtf")
    rate = rt.rate_hz
    t0 = emulator.summary["realtime"]["epoch_t0"]
    enc = [(f.stamp - t0, f.data[6] & 15) for f in client.of("ENC_POS")]
    window = [c for t, c in enc if 0.2 <= t < 0.6]
    gaps = sum(((b - a) & 15) - 1 for a, b in itertools.pairwise(window))
    dropped = emulator.summary["faults_injected"]["dropped"]["ENC_POS"]
    # About 20 % of the 0.4 s window's periods (at 1 kHz: 80 of 400, bounds 40 and 130).
    assert 0.04 * rate <= dropped <= 0.13 * rate
    assert gaps == pytest.approx(dropped, abs=3)
    quiet = [f for f in client.frames if 0.7 <= f.stamp - t0 < 0.8]
    assert quiet == []
    around = [f.stamp - t0 for f in client.frames if 0.6 <= f.stamp - t0 < 0.9]
    assert max(b - a for a, b in itertools.pairwise(around)) >= 0.099
    silenced = emulator.summary["faults_injected"]["silenced"]["ENC_POS"]
    # 0.1 s of periods in the window: each silenced, or skipped by a host stall (then
    # never sent either; the run's skips are counted over the whole run, not per window).
    skipped = emulator.summary["realtime"]["skipped_periods"]
    assert 0.095 * rate - skipped <= silenced <= 0.1 * rate + 1, skipped
    stamps = [t for t, _ in enc if t < 0.2]
    intervals = sorted(b - a for a, b in itertools.pairwise(stamps))
    assert intervals[len(intervals) // 2] == pytest.approx(rt.period_s, abs=5e-5)


# --------------------------------------------------------------------------- realtime watchdog


def _watchdog_window_once(bus_dir, channel: str, rt: Any) -> tuple[float, float, float]:
    client = Client(bus_dir, channel)
    emulator = start(bus_dir, channel, *rt.rate_args, "--timing", "realtime")
    try:
        deadline = time.monotonic() + rt.timeout(30)
        while True:  # wait for the boot
            assert time.monotonic() < deadline, "the drives never became IDLE"
            frames = client.of("DRV1_STATUS")
            if frames and frames[-1].raw()["State"] == DriveState.IDLE:
                break
            time.sleep(0.01)
        client.send("CTRL_HEARTBEAT", RUNNING)
        start_t = time.monotonic()
        beat = start_t
        while time.monotonic() - start_t < 0.3:
            client.next_enc(5)
            client.pair(0.05, 0.05)
            if time.monotonic() - beat > 0.1:
                client.send("CTRL_HEARTBEAT", RUNNING)
                beat = time.monotonic()
        last = client.sent_at["DRV1_CMD"]
        time.sleep(0.15)
    finally:
        emulator.finish()
        client.close()
    assert_clean_exit(emulator, bus_dir, channel)
    after = [f for f in client.of("DRV1_STATUS") if f.stamp > last]
    states = [(f.stamp, f.raw()) for f in client.of("DRV1_STATUS") if f.stamp <= last]
    assert any(s["State"] == DriveState.ARMED for _, s in states)
    first_fault = next(f for f in after if f.raw()["State"] == DriveState.FAULT)
    assert first_fault.raw()["Fault"] == DriveFault.TIMEOUT
    trip = next(t for t in emulator.summary["transitions"] if t["cause"] == "watchdog")
    trip_wall = emulator.summary["realtime"]["epoch_t0"] + trip["t"]
    # How late the emulator ran is the benchmarks' subject (tools/bench_emulator.py).
    return first_fault.stamp - last, trip_wall - last, emulator.summary["realtime"]["lag"]["max_us"]


def test_realtime_arming_and_watchdog_window(bus_dir, rt):
    # The exact 50 ms window is checked in lockstep above; in real time this shared VM
    # can stall a process for milliseconds (README), so a window missed because of a
    # stall is tried again, up to three times.
    tries: list[object] = []
    for attempt in range(3):
        try:
            seen, trip, lag_max_us = _watchdog_window_once(bus_dir, f"rtw{attempt}", rt)
        except AssertionError as exc:  # a stall before the drive was seen ARMED: again
            tries.append(f"attempt {attempt}: {str(exc).splitlines()[0]}")
            continue
        tries.append((seen, trip, lag_max_us))
        # Status frames come every 10 ms: the first one showing the trip is at most
        # one status period (plus scheduling slack) after it.
        period = rt.period_s
        seen_ok = 0.050 <= seen <= 0.050 + 2 * period + 0.010 + 0.003
        # The emulator dates the trip to the sub-step; in the bus clock it is 50 ms and
        # at most two periods after the client sent its last command.
        trip_ok = 0.050 - 1e-4 <= trip <= 0.050 + 2 * period
        if seen_ok and trip_ok:
            return
    pytest.fail(f"watchdog window missed in every try (seen, trip, lag max us): {tries}")


# --------------------------------------------------------------------------- realtime E2E burst


def test_realtime_flood_of_stale_and_forged_drv1_commands_faults_drv1_with_protocol(bus_dir, rt):
    """A good stream with a replayed (stale) and a forged DRV1_CMD frame every period."""
    client = Client(bus_dir, "rtp")
    emulator = start(bus_dir, "rtp", *rt.rate_args, "--timing", "realtime")
    forger = CODEC.encoder("DRV1_CMD")
    first_bad = None
    try:
        deadline = time.monotonic() + rt.timeout(30)
        while True:  # wait for the boot
            assert time.monotonic() < deadline, "the drives never became IDLE"
            frames = client.of("DRV1_STATUS")
            if frames and frames[-1].raw()["State"] == DriveState.IDLE:
                break
            time.sleep(0.01)
        while not client.enc.empty():  # answer the encoder from now on, not its backlog
            client.enc.get_nowait()
        client.send("CTRL_HEARTBEAT", RUNNING)
        per_100ms = round(0.1 * rt.rate_hz)  # periods: the heartbeat's, the phases'
        for k in range(3 * per_100ms):
            client.next_enc(5)
            good = client.send("DRV1_CMD", 0.05, TORQUE)
            client.send("DRV2_CMD", 0.05, TORQUE)
            if k % per_100ms == 0:
                client.send("CTRL_HEARTBEAT", RUNNING)
            if k >= per_100ms:  # armed for 100 ms, then the flood
                if first_bad is None:
                    first_bad = time.time()
                client.send_raw("DRV1_CMD", good)  # a replay: stale
                forged = bytearray(forger.pack(0.5, TORQUE))
                forged[CODEC.message("DRV1_CMD").crc_byte] ^= 0xA5  # forged: bad CRC
                client.send_raw("DRV1_CMD", bytes(forged))
        last = client.sent_at["DRV2_CMD"]
        time.sleep(0.02)
    finally:
        emulator.finish()
        client.close()
    assert_clean_exit(emulator, bus_dir, "rtp")
    s = emulator.summary
    assert s["drives"]["DRV1"] == {"state": "FAULT", "faults": int(DriveFault.PROTOCOL)}
    assert s["fault_trips"]["DRV1"] == {"PROTOCOL": 1}
    (trip,) = (t for t in s["transitions"] if t["to"] == "FAULT" and t["drive"] == "DRV1")
    assert trip["cause"] == "protocol"
    # DRV2's own stream was clean: ARMED to the end of it (its watchdog may trip after).
    assert "PROTOCOL" not in s["fault_trips"]["DRV2"]
    drv2 = [f.raw()["State"] for f in client.of("DRV2_STATUS") if first_bad < f.stamp <= last]
    assert len(drv2) >= 15 and set(drv2) == {DriveState.ARMED}
    rejected = s["rejected"]["DRV1_CMD"]
    flood = 2 * per_100ms  # periods: one stale and one forged frame in each
    assert rejected["stale"] >= 0.95 * flood and rejected["crc"] >= 0.95 * flood
    # The 5th bad frame came within 3 periods of the 1st (bus clock; loose for a busy host).
    assert first_bad is not None
    assert 0.0 < s["realtime"]["epoch_t0"] + trip["t"] - first_bad < 10 * rt.period_s
    after = [f.raw() for f in client.of("DRV1_STATUS") if first_bad + 0.02 < f.stamp <= last]
    assert after and all(
        f["State"] == DriveState.FAULT and f["Fault"] == DriveFault.PROTOCOL for f in after
    )
    assert "fault trips: DRV1 PROTOCOL 1" in emulator.stdout
    assert "DRV1: ARMED -> FAULT (PROTOCOL) [protocol]" in emulator.stderr


def test_bad_fault_name_is_one_line_and_exit_2(bus_dir):
    emulator = start(bus_dir, "bad", "--fault", "drop:message=NOPE")
    emulator.finish(sig=None)
    assert emulator.returncode == 2
    lines = emulator.stderr.strip().splitlines()
    assert len(lines) == 1 and "NOPE" in lines[0] and "not in the CAN database" in lines[0]
