"""Drive firmware state machine (firmware_sim.drive), stepped with plant time, no processes."""

from __future__ import annotations

import math

import pytest

from dadhil.protocol.codec import DriveFault, DriveMode, DriveState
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
