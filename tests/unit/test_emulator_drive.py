"""Drive firmware state machine (firmware_sim.drive), stepped with plant time, no processes."""

from __future__ import annotations

import math

import pytest

from dadhil.protocol.values import DriveFault, DriveMode, DriveState
from firmware_sim.drive import DriveFirmware, DriveTiming

TORQUE = DriveMode.TORQUE
DISABLE = DriveMode.DISABLE
TIMING = DriveTiming(boot_delay_s=0.2, command_watchdog_s=0.05, heartbeat_watchdog_s=0.35)


def booted(t: float = 0.2) -> DriveFirmware:
    drive = DriveFirmware("DRV1", TIMING)
    drive.tick(t)
    assert drive.state is DriveState.IDLE
    return drive


def armed(t: float = 0.2, torque: float = 0.1) -> DriveFirmware:
    drive = booted(t)
    drive.heartbeat(t)
    (tr,) = drive.command(t, TORQUE, torque)
    assert (tr.old, tr.new, tr.cause) == (DriveState.IDLE, DriveState.ARMED, "enable")
    return drive


def test_boot_then_idle_at_boot_delay_and_commands_ignored_while_booting():
    drive = DriveFirmware("DRV1", TIMING)
    assert drive.state is DriveState.BOOT
    assert drive.next_deadline() == pytest.approx(0.2)
    assert drive.command(0.1, TORQUE, 0.3) == []
    assert drive.state is DriveState.BOOT and drive.output == 0.0
    assert drive.tick(0.1999) == []
    (tr,) = drive.tick(0.2)
    assert (tr.old, tr.new, tr.cause, tr.t) == (DriveState.BOOT, DriveState.IDLE, "boot", 0.2)
    assert drive.next_deadline() == math.inf


def test_arming_applies_the_arming_torque_at_once():
    drive = armed(torque=0.25)
    assert drive.output == 0.25
    drive.command(0.201, TORQUE, -0.1)
    assert drive.output == -0.1


def test_idle_outputs_zero_and_disable_disarms():
    drive = booted()
    drive.command(0.2, DISABLE, 0.4)
    assert drive.state is DriveState.IDLE and drive.output == 0.0
    drive.command(0.21, TORQUE, 0.4)
    (tr,) = drive.command(0.22, DISABLE, 0.4)
    assert (tr.old, tr.new) == (DriveState.ARMED, DriveState.IDLE)
    assert drive.output == 0.0


def test_command_watchdog_trips_exactly_at_the_timeout():
    drive = armed(0.2)
    drive.command(0.23, TORQUE, 0.1)
    drive.heartbeat(0.24)
    assert drive.next_deadline() == pytest.approx(0.28)
    assert drive.tick(0.2799) == []
    assert drive.state is DriveState.ARMED
    (tr,) = drive.tick(0.3)  # late tick: the trip is dated at its deadline
    assert tr.new is DriveState.FAULT and tr.cause == "watchdog"
    assert tr.t == pytest.approx(0.28)
    assert tr.since_s == pytest.approx(0.05)
    assert drive.faults == DriveFault.TIMEOUT
    assert drive.output == 0.0
    assert drive.trips == {"TIMEOUT": 1}


def test_heartbeat_watchdog_counts_from_arming_then_from_each_heartbeat():
    drive = booted(0.2)
    drive.command(0.2, TORQUE, 0.1)  # armed without any heartbeat
    trips = []
    for k in range(1, 40):
        trips += drive.command(0.2 + 0.01 * k, TORQUE, 0.1)
    assert [tr.cause for tr in trips] == ["heartbeat"]
    assert trips[0].t == pytest.approx(0.55)
    assert drive.faults == DriveFault.HEARTBEAT

    drive2 = armed(0.2)
    for k in range(1, 65):
        t = 0.2 + 0.01 * k
        assert drive2.command(t, TORQUE, 0.1) == []
        if k == 30:
            drive2.heartbeat(t)  # at 0.5 s: alive until 0.85 s
    assert drive2.state is DriveState.ARMED
    out = drive2.command(0.86, TORQUE, 0.1)
    assert [tr.cause for tr in out] == ["heartbeat"]
    assert out[0].t == pytest.approx(0.85)
    assert out[0].since_s == pytest.approx(0.35)


def test_fault_latches_until_disable_then_enable():
    drive = armed()
    (tr,) = drive.estop(0.21, "operator")
    assert tr.new is DriveState.FAULT and drive.faults == DriveFault.ESTOP
    assert drive.command(0.22, TORQUE, 0.3) == []  # ignored: still FAULT
    assert drive.state is DriveState.FAULT and drive.output == 0.0
    (tr,) = drive.command(0.23, DISABLE, 0.0)
    assert (tr.old, tr.new, tr.cause) == (DriveState.FAULT, DriveState.IDLE, "disable")
    assert drive.faults == DriveFault.NONE
    (tr,) = drive.command(0.24, TORQUE, 0.3)
    assert tr.new is DriveState.ARMED and drive.output == 0.3


def test_estop_in_idle_and_during_boot_latches():
    drive = booted()
    (tr,) = drive.estop(0.3)
    assert (tr.old, tr.new) == (DriveState.IDLE, DriveState.FAULT)
    booting = DriveFirmware("DRV2", TIMING)
    (tr,) = booting.estop(0.1)
    assert tr.new is DriveState.BOOT and booting.faults == DriveFault.ESTOP
    (tr,) = booting.tick(0.2)
    assert tr.new is DriveState.FAULT  # leaves the boot into FAULT


def test_clamp_is_a_flag_only_while_armed():
    drive = armed()
    assert drive.status_fault(True) == DriveFault.CLAMP
    assert drive.state is DriveState.ARMED
    assert drive.status_fault(False) == DriveFault.NONE
    drive.command(0.21, DISABLE, 0.0)
    assert drive.status_fault(True) == DriveFault.NONE


def test_injected_fault_and_bad_injection():
    drive = armed()
    (tr,) = drive.inject(0.22, DriveFault.OVERTEMP)
    assert tr.new is DriveState.FAULT and tr.cause == "injected"
    assert drive.faults == DriveFault.OVERTEMP
    with pytest.raises(ValueError):
        drive.inject(0.23, DriveFault.CLAMP)


def test_time_must_not_go_backwards():
    drive = booted(0.3)
    with pytest.raises(ValueError):
        drive.tick(0.1)


def test_describe_names_state_faults_and_cause():
    drive = armed()
    (tr,) = drive.tick(0.26)
    text = tr.describe()
    assert "DRV1: ARMED -> FAULT (TIMEOUT) [watchdog]" in text
    assert text.startswith("t=0.2500 s")


# ---------------------------------------------------------------- E2E burst: PROTOCOL


def fed(drive: DriveFirmware, t: float) -> None:
    """A valid command and heartbeat at ``t``: the watchdogs stay quiet."""
    drive.heartbeat(t)
    drive.command(t, TORQUE, 0.1)


def test_five_rejected_commands_within_100_ms_latch_protocol_until_disable_then_enable():
    drive = armed(0.2)
    out = []
    for i in range(5):  # at 0.2 ... 0.3 s: the window's both ends count
        t = 0.2 + 0.025 * i
        fed(drive, t)
        assert drive.state is DriveState.ARMED, i
        out += drive.rejected(t, "CrcError")
    (tr,) = out
    assert (tr.old, tr.new, tr.cause) == (DriveState.ARMED, DriveState.FAULT, "protocol")
    assert tr.t == pytest.approx(0.3)
    assert drive.faults == DriveFault.PROTOCOL and drive.output == 0.0
    assert drive.trips == {"PROTOCOL": 1}
    assert "DRV1: ARMED -> FAULT (PROTOCOL) [protocol] 5 rejected commands in 100.0 ms" in (
        tr.describe()
    )
    assert "last: CrcError" in tr.describe()
    assert drive.command(0.31, TORQUE, 0.3) == []  # latched: TORQUE is ignored
    assert drive.state is DriveState.FAULT and drive.output == 0.0
    (tr,) = drive.command(0.32, DISABLE, 0.0)
    assert (tr.new, tr.cause, drive.faults) == (DriveState.IDLE, "disable", DriveFault.NONE)
    (tr,) = drive.command(0.33, TORQUE, 0.3)
    assert tr.new is DriveState.ARMED and drive.output == 0.3


@pytest.mark.parametrize(
    "times",
    [
        [0.2, 0.21, 0.22, 0.23],  # four within 30 ms
        [0.2, 0.45, 0.7, 0.95, 1.2],  # five spread over 1 s
        [0.2, 0.225, 0.25, 0.275, 0.3001],  # five, the first 0.1 ms outside the window
    ],
    ids=["four-within-the-window", "five-over-one-second", "five-just-too-slow"],
)
def test_rejections_below_the_burst_do_not_fault(times):
    drive = armed(0.2)
    t = 0.2
    for at in times:
        while t < at:  # the good stream goes on meanwhile
            fed(drive, t)
            t = round(t + 0.01, 6)
        assert drive.rejected(at, "StaleCounterError") == []
    assert drive.state is DriveState.ARMED and drive.trips == {}


def test_a_burst_is_used_up_by_its_trip_and_counts_in_idle_and_fault_not_in_boot():
    drive = DriveFirmware("DRV2", TIMING)
    for i in range(10):  # booting: commands and their rejections are ignored
        assert drive.rejected(0.01 * i) == []
    (tr,) = drive.tick(0.2)
    assert tr.new is DriveState.IDLE and drive.trips == {}
    trips = []
    for i in range(12):  # IDLE: the fifth trips; the rest, latched, trip nothing
        trips += drive.rejected(0.2 + 0.001 * i)
    assert [(tr.old, tr.new, tr.cause) for tr in trips] == [
        (DriveState.IDLE, DriveState.FAULT, "protocol")
    ]
    assert drive.trips == {"PROTOCOL": 1}
    drive.command(0.22, DISABLE, 0.0)  # cleared while the flood goes on:
    (tr,) = drive.rejected(0.221)  # the last five span 10 ms, it faults again at once
    assert tr.new is DriveState.FAULT and drive.trips == {"PROTOCOL": 2}

    timed_out = armed(0.2)
    (tr,) = timed_out.tick(0.25)
    assert timed_out.faults == DriveFault.TIMEOUT
    out = []
    for i in range(5):
        out += timed_out.rejected(0.26 + 0.001 * i)
    (tr,) = out  # already FAULT: the bit is added, the state stays
    assert (tr.old, tr.new, tr.cause) == (DriveState.FAULT, DriveState.FAULT, "protocol")
    assert timed_out.faults == DriveFault.TIMEOUT | DriveFault.PROTOCOL


def test_the_burst_rule_comes_from_the_timing():
    strict = DriveFirmware("DRV1", DriveTiming(boot_delay_s=0.0, e2e_burst=2, e2e_window_s=0.01))
    strict.tick(0.0)
    assert strict.rejected(0.0) == []
    assert strict.rejected(0.0101) == []  # 10.1 ms apart: no burst of two
    (tr,) = strict.rejected(0.02)
    assert tr.cause == "protocol" and strict.faults == DriveFault.PROTOCOL
    default = DriveTiming()
    assert (default.e2e_burst, default.e2e_window_s) == (5, 0.1)  # [protocol]'s defaults
