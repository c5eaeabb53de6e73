"""The controller node's drive profiles (dadhil.node.drives), fed bytes by hand."""

from __future__ import annotations

import pytest

from dadhil.config import load_scenario
from dadhil.node.drives import DriveLink, NativeDrives, OdriveDrives, drive_profile
from dadhil.protocol import odrive as od
from dadhil.protocol.codec import Codec
from dadhil.protocol.errors import CrcError, FrameError
from dadhil.protocol.frame import Frame
from dadhil.protocol.values import DriveFault, DriveMode, DriveState

CODEC = Codec.load()


def test_each_scenario_gets_its_profile() -> None:
    paper = load_scenario("paper")
    assert isinstance(drive_profile(paper.drive, CODEC, CODEC.receiver("CTRL")), NativeDrives)
    rig = paper.with_drive(profile="odrive", odrive_node1=4, odrive_node2=5)
    drives = drive_profile(rig.drive, CODEC, CODEC.receiver("CTRL"))
    assert isinstance(drives, OdriveDrives) and drives.nodes == (4, 5)
    assert drives.cmd_ids == (4 << 5 | 0x0E, 5 << 5 | 0x0E)  # Set_Input_Torque of each node


def test_native_reports_are_the_dbc_status_with_its_e2e() -> None:
    drives = NativeDrives(CODEC, CODEC.receiver("CTRL"))
    status = CODEC.encoder("DRV2_STATUS").pack(
        int(DriveState.FAULT), int(DriveFault.OVERTEMP), 0.0, 0.0
    )
    report = drives.read(1, status)
    assert report.state is DriveState.FAULT and report.fault == DriveFault.OVERTEMP
    assert report.detail == "DRV2 FAULT (OVERTEMP)"
    bad = bytearray(status)
    bad[CODEC.message("DRV2_STATUS").crc_byte] ^= 0xFF
    with pytest.raises(CrcError):
        drives.read(1, bytes(bad))
    assert drives.request(0, DriveMode.TORQUE) == [] and drives.estop_frames() == []
    assert drives.pack[0](0.25, int(DriveMode.TORQUE)) != drives.pack[0](0.0, int(DriveMode.TORQUE))


def test_odrive_reports_requests_and_estops() -> None:
    drives = OdriveDrives((1, 2))
    beat = od.heartbeat(od.AxisError.WATCHDOG_TIMER_EXPIRED, od.AxisState.IDLE)
    report = drives.read(0, beat)
    assert report.state is DriveState.FAULT
    assert report.detail == "DRV1 (ODrive node 1) axis error 0x1000000 (WATCHDOG_TIMER_EXPIRED)"
    armed = drives.read(1, od.heartbeat(0, od.AxisState.CLOSED_LOOP_CONTROL))
    assert armed.state is DriveState.ARMED and armed.fault == 0
    with pytest.raises(FrameError):
        drives.read(0, b"\x00\x01")
    assert drives.request(1, DriveMode.TORQUE) == od.axis_request(2, True)
    assert drives.request(1, DriveMode.DISABLE) == od.axis_request(2, False)
    assert all(isinstance(f, Frame) for f in drives.request(1, DriveMode.TORQUE))
    assert drives.estop_frames() == [(0x22, b""), (0x42, b"")]
    assert drives.pack[1](0.5, 0) == od.set_input_torque(0.5)


def test_an_odrive_heartbeat_reads_as_the_drive_state_the_supervisor_knows() -> None:
    def beat(err: int, st: od.AxisState) -> od.Heartbeat:
        return od.parse_heartbeat(od.heartbeat(err, st))

    assert od.drive_state(beat(0, od.AxisState.IDLE)) is DriveState.IDLE
    assert od.drive_state(beat(0, od.AxisState.CLOSED_LOOP_CONTROL)) is DriveState.ARMED
    assert od.drive_state(beat(0x40, od.AxisState.CLOSED_LOOP_CONTROL)) is DriveState.FAULT
    assert od.drive_state(beat(0, od.AxisState.STARTUP_SEQUENCE)) is DriveState.BOOT


def test_the_link_keeps_reports_and_asks_a_mode_once_then_again_until_reported() -> None:
    link = DriveLink(OdriveDrives((1, 2)))
    assert link.requests(DriveMode.TORQUE, DriveMode.DISABLE) == [
        *od.axis_request(1, True),
        *od.axis_request(2, False),
    ]
    assert link.requests(DriveMode.TORQUE, DriveMode.DISABLE) == []  # asked already
    assert link.again() == [*od.axis_request(1, True)]  # drive 1 reports nothing yet: BOOT
    link.report(0, od.heartbeat(0, od.AxisState.CLOSED_LOOP_CONTROL))
    link.report(1, od.heartbeat(0, od.AxisState.IDLE))
    assert link.again() == [] and link.armed and not link.disarm_confirmed
    assert link.disable_armed() == od.axis_request(1, False)  # drive 1 only: it is ARMED
    assert link.requested == [DriveMode.DISABLE, DriveMode.DISABLE]
    assert link.seen == [True, True]
    link.report(0, od.heartbeat(0, od.AxisState.IDLE))
    assert link.disarm_confirmed and not link.armed
    with pytest.raises(FrameError):
        link.report(1, b"\x00")
    assert link.state[1] is DriveState.IDLE  # a bad report changes nothing


def test_the_native_link_asks_nothing_apart_and_packs_the_mode_in_the_commands() -> None:
    link = DriveLink(NativeDrives(CODEC, CODEC.receiver("CTRL")))
    assert link.requests(DriveMode.TORQUE, DriveMode.TORQUE) == [] and link.again() == []
    link.report(0, CODEC.encoder("DRV1_STATUS").pack(int(DriveState.ARMED), 0, 0.0, 0.0))
    assert link.armed and link.disable_armed() == []  # the mode travels in the commands
    c1, c2 = link.commands(0.1, 0.0, DriveMode.TORQUE, DriveMode.DISABLE)
    rx = CODEC.receiver(None)
    assert rx.unpack(c1.arbitration_id, c1.data)[0] == "DRV1_CMD"
    _, (tau2, mode2) = rx.unpack(c2.arbitration_id, c2.data)
    assert mode2 == DriveMode.DISABLE and tau2 == 0.0
    assert not link.disarm_confirmed  # no drive spoke yet
