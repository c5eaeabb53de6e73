"""The controller node's drive profiles (dadhil.node.drives), fed bytes by hand."""

from __future__ import annotations

import pytest

from dadhil.config import load_scenario
from dadhil.node.drives import Frame, NativeDrives, OdriveDrives, drive_profile
from dadhil.protocol import odrive as od
from dadhil.protocol.codec import Codec
from dadhil.protocol.errors import CrcError, FrameError
from dadhil.protocol.values import DriveFault, DriveMode, DriveState

CODEC = Codec.load()


def test_each_scenario_gets_its_profile() -> None:
    paper = load_scenario("paper")
    assert isinstance(drive_profile(paper, CODEC, CODEC.receiver("CTRL")), NativeDrives)
    rig = paper.with_drive(profile="odrive", odrive_node1=4, odrive_node2=5)
    drives = drive_profile(rig, CODEC, CODEC.receiver("CTRL"))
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
    assert drives.request(1, DriveMode.TORQUE) == [Frame(f, d) for f, d in od.axis_request(2, True)]
    assert drives.request(1, DriveMode.DISABLE) == [
        Frame(f, d) for f, d in od.axis_request(2, False)
    ]
    assert drives.estop_frames() == [(0x22, b""), (0x42, b"")]
    assert drives.pack[1](0.5, 0) == od.set_input_torque(0.5)
