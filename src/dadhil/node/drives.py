"""The controller node's drive profiles (docs/design.md §4.7): the drives' side of the bus.

The supervisor decides (phases, SAFE, coasting, the ESTOP rule); a profile says
what its decisions look like on the bus for one kind of drive, and what a drive's
report means. Both profiles are pure: bytes in, frames out, no clock, no bus.

``dadhil``
    Our DBC: DRVn_CMD (torque and mode, E2E) every cycle; the mode in the command
    is the arming (TORQUE) and the disarm (DISABLE); DRVn_STATUS says the state
    and the fault bits; nothing is asked besides the commands, and the stop is our
    ESTOP alone.
``odrive``
    ODrive CAN Simple 0.6 (:mod:`dadhil.protocol.odrive`): Set_Input_Torque to each
    node every cycle (it feeds the axis watchdog); a change of the mode asked is
    Set_Controller_Mode (TORQUE_CONTROL, PASSTHROUGH) then Set_Axis_State
    (CLOSED_LOOP_CONTROL), or Set_Axis_State (IDLE), asked again with each
    heartbeat until the axis reports it; the Heartbeat says the state and the axis
    error; the stop adds each axis's Estop (which latches ESTOP_REQUESTED until the
    operator's Clear_Errors).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

from dadhil.config import Scenario
from dadhil.protocol import odrive
from dadhil.protocol.codec import Codec, Receiver
from dadhil.protocol.values import DriveMode, DriveState, fault_names

Pack = Callable[[float, int], bytes]
"""A command packer: (torque N m, DriveMode as an int) -> payload."""


class Frame(NamedTuple):
    """A frame to send: 11-bit ID and payload."""

    frame_id: int
    data: bytes


class DriveReport(NamedTuple):
    """What one report frame says of its drive."""

    state: DriveState
    fault: int  # DriveFault bits (dadhil) or the axis error bits (odrive)
    detail: str  # the SAFE cause's text, should the state be FAULT


def _odrive_torque(tau: float, _mode: int) -> bytes:
    """Set_Input_Torque: the ODrive's command (its mode is set by Set_Axis_State)."""
    return odrive.set_input_torque(tau)


class NativeDrives:
    """``dadhil``: DRV1 and DRV2 of our DBC."""

    name = "dadhil"
    asks_modes = False  # the mode travels in every command

    def __init__(self, codec: Codec, rx: Receiver) -> None:
        self.cmd_ids = (codec.frame_id("DRV1_CMD"), codec.frame_id("DRV2_CMD"))
        self.pack: tuple[Pack, Pack] = (
            codec.encoder("DRV1_CMD", saturate=True).pack,
            codec.encoder("DRV2_CMD", saturate=True).pack,
        )
        self.report_ids = (codec.frame_id("DRV1_STATUS"), codec.frame_id("DRV2_STATUS"))
        self.report_names = ("DRV1_STATUS", "DRV2_STATUS")
        self._unpack = (rx.unpacker("DRV1_STATUS"), rx.unpacker("DRV2_STATUS"))

    def read(self, index: int, data: bytes | bytearray) -> DriveReport:
        """A DRVn_STATUS frame (E2E checked). Raises FrameError."""
        state, fault, _torque, _vel = self._unpack[index](data)
        return DriveReport(
            DriveState(state), int(fault), f"DRV{index + 1} FAULT ({fault_names(fault)})"
        )

    def request(self, index: int, mode: DriveMode) -> list[Frame]:
        return []

    def estop_frames(self) -> list[Frame]:
        return []

    def filters(self) -> list[int]:
        """IDs the node reads for its drives beyond its CTRL receiver's own: none."""
        return []


class OdriveDrives:
    """``odrive``: two ODrive axes at the scenario's node IDs."""

    name = "odrive"
    asks_modes = True  # the axis state is asked apart from the torque

    def __init__(self, nodes: tuple[int, int]) -> None:
        self.nodes = nodes
        self.cmd_ids = tuple(odrive.frame_id(n, odrive.OdriveCmd.SET_INPUT_TORQUE) for n in nodes)
        self.pack: tuple[Pack, Pack] = (_odrive_torque, _odrive_torque)
        self.report_ids = tuple(odrive.frame_id(n, odrive.OdriveCmd.HEARTBEAT) for n in nodes)
        self.report_names = ("DRV1 Heartbeat", "DRV2 Heartbeat")

    def read(self, index: int, data: bytes | bytearray) -> DriveReport:
        """A Heartbeat: an axis error is FAULT, CLOSED_LOOP_CONTROL ARMED. Raises FrameError."""
        beat = odrive.parse_heartbeat(bytes(data))
        error = int(beat.axis_error)
        names = odrive.AxisError(error).name or f"0x{error:x}"
        detail = (
            f"DRV{index + 1} (ODrive node {self.nodes[index]}) axis error 0x{error:x} ({names})"
        )
        return DriveReport(odrive.drive_state(beat), error, detail)

    def request(self, index: int, mode: DriveMode) -> list[Frame]:
        """The frames that ask axis ``index`` for ``mode`` (TORQUE: closed loop)."""
        closed_loop = mode is DriveMode.TORQUE
        return [Frame(f, d) for f, d in odrive.axis_request(self.nodes[index], closed_loop)]

    def estop_frames(self) -> list[Frame]:
        """Each axis's own Estop (it latches an error: the operator clears it)."""
        return [
            Frame(odrive.frame_id(n, odrive.OdriveCmd.ESTOP), odrive.estop()) for n in self.nodes
        ]

    def filters(self) -> list[int]:
        """The axes' heartbeats: IDs outside our DBC that the node reads."""
        return list(self.report_ids)


def drive_profile(scenario: Scenario, codec: Codec, rx: Receiver) -> NativeDrives | OdriveDrives:
    """The profile of the scenario's ``[drive] profile``."""
    if scenario.drive.profile == "odrive":
        return OdriveDrives((scenario.drive.odrive_node1, scenario.drive.odrive_node2))
    return NativeDrives(codec, rx)
