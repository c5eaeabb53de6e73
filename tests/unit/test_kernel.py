"""The compiled cycle kernel equals the pure-Python reference, event by event, bit for bit.

Two supervisors, one with :class:`~dadhil.node.kernel.CycleKernel` and one without,
each with its own emulated rig in lockstep, are fed the same frames with the same
perturbations (frames dropped, corrupted, repeated, carrying a value out of range,
late by the bus's clock) and the same timer calls; every :class:`Output` must be
equal in its ``repr`` (which shows every float exactly, -0.0 included), and so the
rigs' frames too. Over every packaged scenario, both drive profiles, the three
observers and the PID law, each run long enough to hand over many times (on every
perturbation and every heartbeat) and to end (STOPPING, STOPPED).
"""

from __future__ import annotations

import random
import zlib
from typing import Any

import pytest

from dadhil.config import Scenario, load_scenario
from dadhil.node.events import NOTHING, Output, Phase, SupervisorOptions
from dadhil.node.kernel import CycleKernel
from dadhil.node.supervisor import Supervisor
from dadhil.protocol import crc
from dadhil.protocol.codec import Codec
from dadhil.protocol.values import EstopReason, Node
from firmware_sim.rig import Rig

CODEC = Codec.load()
ENC_ID = CODEC.frame_id("ENC_POS")
SCENARIOS = ("paper", "hanging", "step")
DESIGNS = {
    "luenberger": {"observer": "luenberger"},
    "kalman": {"observer": "kalman"},
    "none": {"observer": "none"},
    "pid": {"law": "pid"},
}


def variant(name: str, profile: str, design: str) -> Scenario:
    sc = load_scenario(name).with_controller(**DESIGNS[design])
    if profile == "odrive":
        sc = sc.with_drive(profile="odrive")
    return sc


class Side:
    """One supervisor (kernel or reference) and the rig it drives."""

    def __init__(self, scenario: Scenario, options: SupervisorOptions, kernel: bool) -> None:
        drive = scenario.drive
        self.rig = Rig(
            scenario,
            CODEC,
            lockstep=True,
            release="running",
            profile=drive.profile,
            odrive_nodes=(drive.odrive_node1, drive.odrive_node2),
        )
        self.sup = Supervisor(scenario, options, codec=CODEC, use_kernel=kernel)

    def feed(self, out: Output) -> None:
        for f in (*(out.commands or ()), *out.frames):
            if self.rig.receives(f.arbitration_id):
                self.rig.receive(f.arbitration_id, f.data)


def _with_crc(data: bytearray) -> bytes:
    spec = CODEC.message("ENC_POS")
    data[spec.crc_byte] = crc.e2e_crc(ENC_ID, data, spec.crc_byte)
    return bytes(data)


def perturbed(rng: random.Random, data: bytes, last: bytes | None) -> bytes | None:
    """The frame as the bus delivers it: None (lost), corrupted, stale, out of range.

    One frame in 50 on average, fewer than the E2E burst rule (5 in 100 ms) tolerates.
    """
    x = rng.random() * 2.5
    if x < 0.02:
        return None
    if x < 0.03:
        bad = bytearray(data)
        bad[rng.randrange(8)] ^= 1 << rng.randrange(8)
        return bytes(bad)
    if x < 0.04 and last is not None:
        return last  # repeated: a stale counter
    if x < 0.045:
        bad = bytearray(data)
        bad[6] = (bad[6] & 0x0F) | 0xF0  # Status 15: outside [0, 3]
        return _with_crc(bad)
    if x < 0.05:
        return data[:7]  # a short frame
    return data


def jumped(data: bytes, counts: int) -> bytes:
    """ENC_POS with its position moved by ``counts`` (a valid frame: CRC recomputed)."""
    moved = bytearray(data)
    position = int.from_bytes(moved[0:4], "little", signed=True) + counts
    moved[0:4] = position.to_bytes(4, "little", signed=True)
    return _with_crc(moved)


def run_pair(
    scenario: Scenario,
    *,
    slots: bool,
    seed: int,
    cycles: int = 700,
    quiet: int = 0,
    event: str | None = None,
) -> dict[str, Any]:
    """Both sides over ``cycles`` RUNNING cycles; ``quiet``: RUNNING cycles before the first
    perturbation; ``event``: what happens at RUNNING cycle 300 (``signal``: SIGINT;
    ``estop``: an ESTOP from DRV1; ``jump``: the encoder jumps, a sensor rule)."""
    options = SupervisorOptions(
        duration_s=cycles * scenario.period_s,
        ramp_s=0.02,
        settle_s=0.01,
        bus_time_is_plant_time=slots,
        encoder_may_skip=slots,
    )
    a = Side(scenario, options, kernel=True)
    b = Side(scenario, options, kernel=False)
    assert isinstance(a.sup.kernel, CycleKernel)
    assert b.sup.kernel is None
    rng = random.Random(seed)
    period = scenario.period_s
    t = 0.0
    events = 0
    kernel_cycles = 0
    last_enc: bytes | None = None
    first_a, first_b = a.sup.start(t), b.sup.start(t)
    assert repr(first_a) == repr(first_b)
    a.feed(first_a)
    b.feed(first_b)
    pending_a, pending_b = a.rig.boundary(), b.rig.boundary()
    steps = 0
    while not (a.sup.done and b.sup.done) and steps < cycles * 3:
        steps += 1
        assert [(f.arbitration_id, f.data) for f in pending_a] == [
            (f.arbitration_id, f.data) for f in pending_b
        ], f"the rigs' frames differ at t={t:.4f}"
        for f in pending_a:
            data: bytes | None = f.data
            bus = 1000.0 + t if slots else None
            if f.arbitration_id == ENC_ID and b.sup._k_run == 300 and event == "jump":
                data = jumped(f.data, 4000)
            elif f.arbitration_id == ENC_ID and b.sup._k_run >= quiet:
                data = perturbed(rng, f.data, last_enc)
                last_enc = f.data
                if data is None:
                    continue
                if slots and rng.random() < 0.01:
                    bus = 1000.0 + t + 1.5 * period  # late by the bus's clock
            assert data is not None
            running = a.sup.phase is Phase.RUNNING and a.sup.kernel is not None
            before = a.sup.kernel.cycles if a.sup.kernel else 0
            out_a = a.sup.on_frame(t, f.arbitration_id, data, bus)
            out_b = b.sup.on_frame(t, f.arbitration_id, data, bus)
            if running and a.sup.kernel is not None and a.sup.kernel.cycles > before:
                kernel_cycles += 1
            assert repr(out_a) == repr(out_b), f"event {events} at t={t:.4f}"
            events += 1
            a.feed(out_a)
            b.feed(out_b)
        if b.sup._k_run == 300 and event in ("signal", "estop") and not a.sup.safe:
            if event == "signal":
                ev_a, ev_b = a.sup.on_signal(t, "SIGINT"), b.sup.on_signal(t, "SIGINT")
            else:
                stop = CODEC.encoder("ESTOP").pack(int(Node.DRV1), int(EstopReason.OPERATOR))
                ev_a, ev_b = a.sup.on_estop(t, stop), b.sup.on_estop(t, stop)
            assert repr(ev_a) == repr(ev_b)
            a.feed(ev_a)
            b.feed(ev_b)
        t += period
        tim_a, tim_b = a.sup.on_timer(t), b.sup.on_timer(t)
        assert repr(tim_a) == repr(tim_b), f"timer at t={t:.4f}"
        if tim_a is not NOTHING:
            a.feed(tim_a)
            b.feed(tim_b)
        pending_a = a.rig.step_period() if a.rig.pair_complete else a.rig.boundary()
        pending_b = b.rig.step_period() if b.rig.pair_complete else b.rig.boundary()
    a.sup.publish()
    for attr in ("phase", "done", "estop_sent", "_k_run", "_held"):
        assert getattr(a.sup, attr) == getattr(b.sup, attr), attr
    ra, rb = a.sup.reading, b.sup.reading
    for attr in ("ticks", "lost_frames", "sequence_gaps", "skipped_periods", "last_bus"):
        assert getattr(ra, attr) == getattr(rb, attr), attr
    assert a.sup.rx.stats == b.sup.rx.stats
    ca, cb = a.sup.controller, b.sup.controller
    for attr in ("u", "error", "speed", "r", "disturbance", "innovation"):
        assert repr(getattr(ca, attr)) == repr(getattr(cb, attr)), attr
    return {
        "events": events,
        "kernel_cycles": kernel_cycles,
        "phase": a.sup.phase,
        "safe": a.sup.safe,
    }


@pytest.mark.parametrize("design", sorted(DESIGNS))
@pytest.mark.parametrize("profile", ["dadhil", "odrive"])
@pytest.mark.parametrize("name", SCENARIOS)
def test_kernel_equals_the_reference_event_by_event(name: str, profile: str, design: str) -> None:
    scenario = variant(name, profile, design)
    # The Kalman filter's gain converges in about 730 cycles when no reading is missing
    # meanwhile: the kernel takes over then, until the first lost frame (the covariance
    # form runs again from the steady-state prior and is slow to meet the tolerance).
    kalman = design == "kalman"
    seed = zlib.crc32(f"{name}{profile}{design}".encode())
    got = run_pair(
        scenario, slots=False, seed=seed, cycles=1300 if kalman else 700, quiet=900 * kalman
    )
    assert got["phase"] is Phase.STOPPED
    # the kernel ran most cycles and handed over on every perturbation and heartbeat
    assert got["kernel_cycles"] > (100 if kalman else 300), got


@pytest.mark.parametrize("profile", ["dadhil", "odrive"])
@pytest.mark.parametrize("design", ["luenberger", "pid"])
def test_kernel_equals_the_reference_with_bus_time_slots(profile: str, design: str) -> None:
    got = run_pair(variant("paper", profile, design), slots=True, seed=7)
    assert got["phase"] is Phase.STOPPED
    assert got["kernel_cycles"] > 300, got


@pytest.mark.parametrize(
    ("event", "cause"),
    [("signal", "signal"), ("estop", "estop"), ("jump", "encoder_jump")],
)
@pytest.mark.parametrize("profile", ["dadhil", "odrive"])
def test_a_rare_event_while_the_kernel_runs_takes_the_reference_to_safe(
    profile: str, event: str, cause: str
) -> None:
    got = run_pair(variant("paper", profile, "luenberger"), slots=True, seed=3, event=event)
    assert got["phase"] is Phase.SAFE
    assert got["safe"].cause.value == cause
    assert got["kernel_cycles"] > 200, got


def test_the_reference_alone_where_asked_or_where_the_kernel_does_not_apply(monkeypatch):
    options = SupervisorOptions(duration_s=1.0)
    paper = load_scenario("paper")
    assert Supervisor(paper, options, codec=CODEC).kernel is not None
    assert Supervisor(paper, options, codec=CODEC, use_kernel=False).kernel is None
    motor = paper.with_drive(profile="odrive", angle_source="motor")
    assert Supervisor(motor, options, codec=CODEC).kernel is None  # a motor-side reading
    monkeypatch.setenv("DADHIL_KERNEL", "0")
    assert Supervisor(paper, options, codec=CODEC).kernel is None
