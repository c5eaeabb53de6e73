"""The drives' side of the bus (docs/design.md §4.7): one profile interface, one link.

A :class:`DriveProfile` says, for one kind of drive, what a controller's decisions
look like on the bus (the commands, a mode asked apart from them, the stop) and
what a drive's report means. A :class:`DriveLink` keeps two drives of one profile
as a controller sees them: what each reports, what each was asked, and the frames
that ask again. The supervisor (:mod:`dadhil.node.supervisor`) and ``dadhil
check``'s jog both speak to the drives through a link; both are pure here: bytes
in, frames out, no clock, no bus.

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
from typing import NamedTuple, Protocol

from dadhil.config import DriveConfig
from dadhil.protocol import odrive
from dadhil.protocol.codec import Codec, Receiver
from dadhil.protocol.frame import Frame
from dadhil.protocol.values import DriveMode, DriveState, fault_names

Pack = Callable[[float, int], bytes]
"""A command packer: (torque N m, DriveMode as an int) -> payload."""


class DriveReport(NamedTuple):
    """What one report frame says of its drive."""

    state: DriveState
    fault: int  # DriveFault bits (dadhil) or the axis error bits (odrive)
    detail: str  # the SAFE cause's text, should the state be FAULT


class DriveProfile(Protocol):
    """One kind of drive on the bus; drive ``index`` is 0 (DRV1) or 1 (DRV2)."""

    name: str
    asks_modes: bool  # the mode is asked apart from the commands (request())
    cmd_ids: tuple[int, int]
    pack: tuple[Pack, Pack]
    report_ids: tuple[int, int]
    report_names: tuple[str, str]
    confirm_s: float  # how long a drive may take to report a disarm (its report period)

    def read(self, index: int, data: bytes | bytearray) -> DriveReport:
        """A report frame of drive ``index``. Raises FrameError."""
        ...

    def request(self, index: int, mode: DriveMode) -> list[Frame]:
        """The frames that ask drive ``index`` for ``mode`` (none: the command carries it)."""
        ...

    def estop_frames(self) -> list[Frame]:
        """The profile's own stop, sent with the DBC's ESTOP."""
        ...

    def filters(self) -> list[int]:
        """IDs the node reads for its drives beyond its CTRL receiver's own."""
        ...


def _odrive_torque(tau: float, _mode: int) -> bytes:
    """Set_Input_Torque: the ODrive's command (its mode is set by Set_Axis_State)."""
    return odrive.set_input_torque(tau)


class NativeDrives:
    """``dadhil``: DRV1 and DRV2 of our DBC."""

    name = "dadhil"
    asks_modes = False  # the mode travels in every command
    confirm_s = 0.05  # DRVn_STATUS comes every 10 ms

    def __init__(self, codec: Codec, rx: Receiver) -> None:
        self.cmd_ids = (codec.frame_id("DRV1_CMD"), codec.frame_id("DRV2_CMD"))
        # the encoders' alive counters are handed to and from the cycle kernel
        self.encoders = (
            codec.encoder("DRV1_CMD", saturate=True),
            codec.encoder("DRV2_CMD", saturate=True),
        )
        self.pack: tuple[Pack, Pack] = (self.encoders[0].pack, self.encoders[1].pack)
        self.report_ids = (codec.frame_id("DRV1_STATUS"), codec.frame_id("DRV2_STATUS"))
        self.report_names = ("DRV1_STATUS", "DRV2_STATUS")
        self._unpack = (rx.unpacker("DRV1_STATUS"), rx.unpacker("DRV2_STATUS"))

    def read(self, index: int, data: bytes | bytearray) -> DriveReport:
        """A DRVn_STATUS frame (E2E checked). Raises FrameError."""
        state, fault, _torque, _vel = self._unpack[index](data)
        drive_state = _DRIVE_STATE.get(state)
        if drive_state is None:
            drive_state = DriveState(state)  # raises as before for a value no state has
        # the text only for a FAULT: naming the bits costs more than the frame (200 per s)
        detail = f"DRV{index + 1} FAULT ({fault_names(fault)})" if drive_state is _FAULT else ""
        return DriveReport(drive_state, int(fault), detail)

    def request(self, index: int, mode: DriveMode) -> list[Frame]:
        return []

    def estop_frames(self) -> list[Frame]:
        return []

    def filters(self) -> list[int]:
        return []


class OdriveDrives:
    """``odrive``: two ODrive axes at the scenario's node IDs."""

    name = "odrive"
    asks_modes = True  # the axis state is asked apart from the torque
    confirm_s = 3 * odrive.HEARTBEAT_CYCLE_S  # IDLE shows in the next Heartbeat

    def __init__(self, nodes: tuple[int, int]) -> None:
        self.nodes = nodes
        n1, n2 = nodes
        torque, beat = odrive.OdriveCmd.SET_INPUT_TORQUE, odrive.OdriveCmd.HEARTBEAT
        self.cmd_ids = (odrive.frame_id(n1, torque), odrive.frame_id(n2, torque))
        self.pack: tuple[Pack, Pack] = (_odrive_torque, _odrive_torque)
        self.report_ids = (odrive.frame_id(n1, beat), odrive.frame_id(n2, beat))
        self.report_names = ("DRV1 Heartbeat", "DRV2 Heartbeat")

    def read(self, index: int, data: bytes | bytearray) -> DriveReport:
        """A Heartbeat: an axis error is FAULT, CLOSED_LOOP_CONTROL ARMED. Raises FrameError."""
        beat = odrive.parse_heartbeat(bytes(data))
        error = int(beat.axis_error)
        detail = ""
        if error:
            names = odrive.AxisError(error).name or f"0x{error:x}"
            node = self.nodes[index]
            detail = f"DRV{index + 1} (ODrive node {node}) axis error 0x{error:x} ({names})"
        return DriveReport(odrive.drive_state(beat), error, detail)

    def request(self, index: int, mode: DriveMode) -> list[Frame]:
        """The frames that ask axis ``index`` for ``mode`` (TORQUE: closed loop)."""
        return odrive.axis_request(self.nodes[index], mode is DriveMode.TORQUE)

    def estop_frames(self) -> list[Frame]:
        """Each axis's own Estop (it latches an error: the operator clears it)."""
        return [
            Frame(odrive.frame_id(n, odrive.OdriveCmd.ESTOP), odrive.estop()) for n in self.nodes
        ]

    def filters(self) -> list[int]:
        """The axes' heartbeats: IDs outside our DBC that the node reads."""
        return list(self.report_ids)


def drive_profile(drive: DriveConfig, codec: Codec, rx: Receiver) -> DriveProfile:
    """The profile of ``[drive] profile``."""
    if drive.profile == "odrive":
        return OdriveDrives((drive.odrive_node1, drive.odrive_node2))
    return NativeDrives(codec, rx)


_WIRE_MODE = {mode: int(mode) for mode in DriveMode}  # the packers want plain ints
_DRIVE_STATE = {int(s): s for s in DriveState}  # DriveState(v) costs ~1 us, a dict ~50 ns
_FAULT = DriveState.FAULT


class DriveLink:
    """Two drives of one profile as a controller keeps them: reports in, frames out.

    :meth:`report` reads a drive's report into :attr:`state` / :attr:`fault`
    (:attr:`seen` once it spoke); :meth:`commands` are the two commands of a
    cycle; :meth:`requests` ask a drive for a mode it was not asked last (with a
    profile that asks modes apart), :meth:`again` asks once more a drive that
    does not report what it was asked (with each controller heartbeat), and
    :meth:`disable_armed` one that still reports ARMED (with each disarm).
    """

    def __init__(self, profile: DriveProfile) -> None:
        self.profile = profile
        self.state = [DriveState.BOOT, DriveState.BOOT]
        self.fault = [0, 0]  # the last report's fault bits (DriveFault; ODrive: axis error)
        self.detail = ["", ""]  # the last report's FAULT text
        self.seen = [False, False]
        self.requested: list[DriveMode | None] = [None, None]

    def report(self, index: int, data: bytes | bytearray) -> DriveReport:
        """Drive ``index``'s report frame. Raises FrameError (the state is kept)."""
        report = self.profile.read(index, data)
        self.state[index] = report.state
        self.fault[index] = report.fault
        self.detail[index] = report.detail
        self.seen[index] = True
        return report

    def commands(
        self, tau1: float, tau2: float, mode1: DriveMode, mode2: DriveMode
    ) -> tuple[Frame, Frame]:
        """The two commands of one cycle (DRV1, DRV2)."""
        id1, id2 = self.profile.cmd_ids
        pack1, pack2 = self.profile.pack
        wire = _WIRE_MODE
        return Frame(id1, pack1(tau1, wire[mode1])), Frame(id2, pack2(tau2, wire[mode2]))

    def requests(self, mode1: DriveMode, mode2: DriveMode) -> list[Frame]:
        """Ask each drive for its mode if it was asked another one last (or none)."""
        out: list[Frame] = []
        if self.profile.asks_modes:
            for index, mode in ((0, mode1), (1, mode2)):
                if mode is not self.requested[index]:
                    out += self.ask(index, mode)
        return out

    def ask(self, index: int, mode: DriveMode) -> list[Frame]:
        """Ask drive ``index`` for ``mode`` now, and remember it."""
        self.requested[index] = mode
        return self.profile.request(index, mode)

    def again(self) -> list[Frame]:
        """Ask again each drive that does not report what it was asked."""
        out: list[Frame] = []
        if self.profile.asks_modes:
            for index in (0, 1):
                want = self.requested[index]
                armed = self.state[index] is DriveState.ARMED
                if want is not None and (want is DriveMode.TORQUE) != armed:
                    out += self.ask(index, want)
        return out

    def disable_armed(self) -> list[Frame]:
        """Ask DISABLE again of each drive that still reports ARMED (a profile that asks
        modes apart), whatever it was asked last."""
        out: list[Frame] = []
        if self.profile.asks_modes:
            for index in (0, 1):
                if self.state[index] is DriveState.ARMED:
                    out += self.ask(index, DriveMode.DISABLE)
        return out

    @property
    def armed(self) -> bool:
        """A drive reports ARMED."""
        return DriveState.ARMED in self.state

    @property
    def disarm_confirmed(self) -> bool:
        """Every drive that spoke reports it is not ARMED (and one spoke at all)."""
        seen, state = self.seen, self.state
        return any(seen) and all(not seen[i] or state[i] is not DriveState.ARMED for i in (0, 1))
