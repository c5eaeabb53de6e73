"""The rig's compiled kernel equals the reference, bit for bit, event by event.

Every packaged scenario with both drive profiles runs twice over the same command
stream (a lockstep or realtime-style Supervisor answering the rig): once with the
kernel (:mod:`firmware_sim.kernel`) and once with it off; every frame sent (ID and
bytes) and the final summary must be equal. The fault plans make the kernel hand
over and take over again (drops and corruptions both ways, encoder offset and
noise, a delay, a counter freeze and a drive fault between them).
"""

from __future__ import annotations

import dataclasses

import pytest

from dadhil.config import FaultConfig, Scenario, builtin_scenarios, load_scenario
from dadhil.node.events import SupervisorOptions
from dadhil.node.supervisor import Supervisor
from dadhil.protocol.codec import Codec
from firmware_sim.kernel import KERNEL_ENV, kernel_enabled
from firmware_sim.rig import Rig
from firmware_sim.summary import RigCounts

CODEC = Codec.load()
RUN_S = 1.4  # plant time of each case: boot, preload, arming, RUNNING and the faults


def _fault(kind: str, start: float, duration: float, **fields) -> FaultConfig:
    return FaultConfig(kind=kind, start_s=start, duration_s=duration, **fields)


FAULTS = (
    _fault("drop", 0.05, 0.3, message="ENC_POS", probability=0.05),
    _fault("corrupt_crc", 0.1, 0.3, message="DRV1_CMD", probability=0.05),
    _fault("drop", 0.1, 0.4, message="DRV2_CMD", probability=0.03),
    _fault("corrupt_crc", 0.0, 0.0, message="DRV2_STATUS", probability=0.02),
    _fault("drop", 0.2, 0.1, message="CTRL_HEARTBEAT", probability=0.2),
    _fault("encoder_offset", 0.15, 0.1, value=0.002),
    _fault("encoder_noise", 0.3, 0.2, value=0.0005),
    _fault("delay", 0.42, 0.01, message="ENC_POS", delay_s=0.0005, jitter_s=0.0004),
    _fault("counter_freeze", 0.5, 0.004, message="DRV1_STATUS"),
)


def _cases() -> list[tuple[str, str]]:
    return [(name, profile) for name in builtin_scenarios() for profile in ("dadhil", "odrive")]


def _scenario(name: str, profile: str) -> Scenario:
    sc = load_scenario(name)
    if profile == "odrive":
        sc = sc.with_drive(profile="odrive")
    # The odrive profile sends and receives no DBC message but ENC_POS.
    faults = (
        FAULTS if profile == "dadhil" else tuple(f for f in FAULTS if f.message in ("", "ENC_POS"))
    )
    return dataclasses.replace(sc, faults=faults)


Sent = list[tuple[int, bytes]]


def _frames(sent: Sent, frames) -> None:
    sent.extend((f.arbitration_id, bytes(f.data)) for f in frames)


def _realtime_run(sc: Scenario, kernel: bool) -> tuple[Sent, RigCounts, int, int]:
    """As the realtime shell drives the rig: commands land a few sub-steps into each period."""
    rig = Rig(sc, CODEC, lockstep=False, profile=sc.drive.profile, kernel=kernel)
    sup = Supervisor(sc, SupervisorOptions(duration_s=RUN_S), codec=CODEC)
    sent: Sent = []
    engaged = 0
    n_sub = rig.n_sub
    commands = list(sup.start(0.0).frames)
    for k in range(round(2 * RUN_S / sc.period_s)):
        b = k * n_sub
        for index, c in enumerate(commands):
            _frames(sent, rig.advance_to(b + min(n_sub - 1, 2 + index)))
            rig.receive(c.arbitration_id, c.data)
        _frames(sent, rig.advance_to(b + n_sub))
        frames = rig.boundary()
        _frames(sent, frames)
        engaged += rig.kernel_engaged
        commands = []
        t = (k + 1) * sc.period_s
        for f in frames:
            out = sup.on_frame(t, f.arbitration_id, f.data, None)
            commands += [*(out.commands or ()), *out.frames]
        if sup.done:
            break
    return sent, rig.summary(), engaged, rig._kernel.hand_overs if rig._kernel else 0


def _lockstep_run(sc: Scenario, kernel: bool) -> tuple[Sent, RigCounts, int, int]:
    """The lockstep shell's order: a complete pair steps the period."""
    rig = Rig(sc, CODEC, lockstep=True, profile=sc.drive.profile, kernel=kernel)
    sup = Supervisor(sc, SupervisorOptions(duration_s=RUN_S), codec=CODEC)
    sent: Sent = []
    engaged = 0
    t = 0.0
    for f in sup.start(t).frames:
        rig.receive(f.arbitration_id, f.data)
    pending = rig.boundary()
    for _ in range(round(2 * RUN_S / sc.period_s)):
        _frames(sent, pending)
        for f in pending:
            out = sup.on_frame(t, f.arbitration_id, f.data, None)
            for c in (*(out.commands or ()), *out.frames):
                rig.receive(c.arbitration_id, c.data)
        engaged += rig.kernel_engaged
        if sup.done or not rig.pair_complete:
            break
        t += sc.period_s
        pending = rig.step_period()
    return sent, rig.summary(), engaged, rig._kernel.hand_overs if rig._kernel else 0


@pytest.mark.parametrize("timing", ["realtime", "lockstep"])
@pytest.mark.parametrize(("name", "profile"), _cases())
def test_kernel_equals_the_reference_frame_by_frame(name, profile, timing):
    sc = _scenario(name, profile)
    run = _realtime_run
    if timing == "lockstep":  # a lost ENC_POS stalls a lockstep run: its client never answers
        sc = dataclasses.replace(sc, faults=tuple(f for f in sc.faults if f.message != "ENC_POS"))
        run = _lockstep_run
    fast, fast_summary, engaged, hand_overs = run(sc, True)
    ref, ref_summary, never, _ = run(sc, False)
    assert never == 0
    assert len(fast) == len(ref) > 100
    for k, (a, b) in enumerate(zip(fast, ref, strict=True)):
        assert a == b, f"frame {k}: kernel {a[0]:#x} {a[1].hex()}, reference {b[0]:#x} {b[1].hex()}"
    assert fast_summary == ref_summary
    if profile == "odrive":  # the kernel leaves the odrive profile to the reference
        assert engaged == 0
    else:  # or this test checks nothing: the kernel ran most periods and handed over
        assert engaged > len(fast) // 8 and hand_overs >= 3
        assert sum(ref_summary.faults_injected.get("dropped", {}).values()) > 0


def test_the_kernel_is_off_by_environment(monkeypatch):
    monkeypatch.setenv(KERNEL_ENV, "0")
    assert not kernel_enabled()
    assert Rig(load_scenario("paper"), CODEC, lockstep=True)._kernel is None
    monkeypatch.delenv(KERNEL_ENV)
    assert kernel_enabled()
    assert Rig(load_scenario("paper"), CODEC, lockstep=True)._kernel is not None
