"""``dadhil check``'s passive part: listen, send nothing, judge what was heard.

:func:`listen` reads every frame for a while into a :class:`Tally`; its
:class:`Observation` is judged item by item (:func:`judge_passive`): which nodes
were heard, each message's rate against its DBC cycle time, the E2E health, the
drives' states and fault bits (and, for the ``odrive`` profile, each axis's
Heartbeat, state, errors and estimates), the encoder's angle and noise, the bus
load, and whether another controller is on the bus. The judging functions are pure
(figures in, an :class:`~dadhil.app.verdict.Item` out); what each judges and why
is in :mod:`dadhil.app.check`'s docstring.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import can

from dadhil.app.verdict import Item, Verdict
from dadhil.bus.busload import bus_load, message_bits
from dadhil.config import DriveConfig, Scenario
from dadhil.errors import DadhilError
from dadhil.protocol import odrive
from dadhil.protocol.codec import Codec
from dadhil.protocol.encoder import TWO_PI, counts_to_rad
from dadhil.protocol.errors import FrameError
from dadhil.protocol.odrive import AxisError, AxisState, OdriveCmd
from dadhil.protocol.values import ControllerState, DriveState, enum_name, fault_names

log = logging.getLogger("dadhil.check")

DEFAULT_BITRATE = 1_000_000

RATE_WARN = 0.10  # a cyclic message 10 % off its DBC rate is a WARN, 50 % a FAIL
RATE_FAIL = 0.50
BUS_LOAD_WARN = 0.5
BUS_LOAD_FAIL = 0.8
NOISE_WARN_COUNTS = 3.0  # beyond the scenario's noise plus quantization


class CheckError(DadhilError):
    """Bad input to ``dadhil check`` (refused before anything is sent)."""


@dataclass
class AxisObservation:
    """What the passive listen heard of one ODrive axis (the ``odrive`` profile)."""

    node_id: int
    heartbeats: int = 0
    malformed: int = 0  # Heartbeat / Get_Encoder_Estimates frames that do not parse
    estimates: int = 0  # Get_Encoder_Estimates (informative: the load angle is ENC_POS)
    state: int | None = None  # AxisState of the last Heartbeat (None: not heard)
    error: int = 0  # OR of the Axis_Error bits seen
    commands: int = 0  # Set_Input_Torque / Set_Axis_State / Set_Controller_Mode heard for it


@dataclass(frozen=True)
class Observation:
    """What the passive listen saw, as plain numbers (the input of :func:`judge_passive`)."""

    window_s: float
    counts: dict[str, int]  # accepted frames per message name
    rejected: dict[str, int]  # E2E rejections by reason
    drive_state: dict[int, int | None]  # last DriveState value per drive (None: not heard)
    drive_fault: dict[int, int]  # OR of the fault bits seen per drive
    encoder_counts: list[int]
    heartbeat_states: list[int]  # CTRL_HEARTBEAT states heard from another controller
    busy_s: float  # bus time of every frame heard
    bitrate: int
    profile: str = "dadhil"
    axes: dict[int, AxisObservation] = field(default_factory=dict)  # odrive: drive -> its axis


class Tally:
    """The passive listen's counting, frame by frame: frames in, an :class:`Observation` out.

    Pure (no clock, no bus): :func:`listen` feeds it what the bus delivers. DBC
    frames go through the codec's E2E receiver; with the ``odrive`` profile the
    frames of the two axes' node IDs are parsed with :mod:`dadhil.protocol.odrive`
    (CAN Simple has no E2E), every other ID only counts for the bus load.
    """

    def __init__(self, codec: Codec, scenario: Scenario, bitrate: int) -> None:
        self.bitrate = bitrate
        self.profile = scenario.drive.profile
        self.rx = codec.receiver(None)
        self.names = {codec.frame_id(n): n for n in codec.messages}
        self.counts: dict[str, int] = {}
        self.state: dict[int, int | None] = {1: None, 2: None}
        self.faults = {1: 0, 2: 0}
        self.enc: list[int] = []
        self.hbs: list[int] = []
        self.busy = 0.0
        self.axes: dict[int, AxisObservation] = {}
        self._axis_of: dict[int, int] = {}  # ODrive node ID -> drive
        if self.profile == "odrive":
            for k, node in enumerate(odrive_nodes(scenario.drive), start=1):
                self.axes[k] = AxisObservation(node)
                self._axis_of[node] = k

    def add(self, msg: can.Message) -> None:
        bits = message_bits(msg)
        self.busy += bits.duration(self.bitrate)
        if msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame:
            return
        fid = msg.arbitration_id
        k = self._axis_of.get(fid >> odrive.CMD_BITS)
        if k is not None:
            self._axis(self.axes[k], fid & ((1 << odrive.CMD_BITS) - 1), bytes(msg.data), fid)
            return
        if fid not in self.names:
            return
        try:
            name, values = self.rx.unpack(fid, msg.data)
        except FrameError:
            return
        self.counts[name] = self.counts.get(name, 0) + 1
        if name == "ENC_POS":
            self.enc.append(values[0])
        elif name in ("DRV1_STATUS", "DRV2_STATUS"):
            k = 1 if name == "DRV1_STATUS" else 2
            self.state[k] = values[0]
            self.faults[k] |= values[1] & ~8  # CLAMP is a flag, not a fault
        elif name == "CTRL_HEARTBEAT":
            self.hbs.append(values[0])

    @staticmethod
    def _axis(axis: AxisObservation, cmd: int, data: bytes, fid: int) -> None:
        try:
            if cmd == OdriveCmd.HEARTBEAT:
                beat = odrive.parse_heartbeat(data, fid)
                axis.heartbeats += 1
                axis.state = int(beat.axis_state)
                axis.error |= int(beat.axis_error)
            elif cmd == OdriveCmd.GET_ENCODER_ESTIMATES:
                odrive.parse_encoder_estimates(data, fid)
                axis.estimates += 1
            elif cmd in _ODRIVE_COMMANDS:
                axis.commands += 1  # only a controller sends these, and we send nothing
        except FrameError:
            axis.malformed += 1

    def observation(self, window_s: float) -> Observation:
        return Observation(
            window_s=window_s,
            counts=dict(self.counts),
            rejected={k: v for k, v in self.rx.stats.by_reason().items() if k != "unknown_id"},
            drive_state=dict(self.state),
            drive_fault=dict(self.faults),
            encoder_counts=list(self.enc),
            heartbeat_states=list(self.hbs),
            busy_s=self.busy,
            bitrate=self.bitrate,
            profile=self.profile,
            axes={k: dataclasses.replace(a) for k, a in self.axes.items()},
        )


_ODRIVE_COMMANDS = (
    OdriveCmd.SET_INPUT_TORQUE,
    OdriveCmd.SET_AXIS_STATE,
    OdriveCmd.SET_CONTROLLER_MODE,
)


def odrive_nodes(drive: DriveConfig) -> tuple[int, int]:
    """CAN Simple node IDs of drive 1 and drive 2 (``[drive] odrive_node1/2``)."""
    return drive.odrive_node1, drive.odrive_node2


def check_profile(scenario: Scenario, codec: Codec) -> None:
    """Refuse (:class:`CheckError`) ODrive node IDs whose 32 frame IDs hold a DBC message."""
    if scenario.drive.profile != "odrive":
        return
    for k, node in enumerate(odrive_nodes(scenario.drive), start=1):
        if clash := codec.id_clash(*odrive.node_ids(node)):
            raise CheckError(f"drive.odrive_node{k} = {node} of {scenario.source}: its {clash}")


_SENDER = {
    "ENC_POS": ("ENC", "is the encoder node powered and on this bus"),
    "DRV1_STATUS": ("DRV1", "is drive 1 powered and on this bus"),
    "DRV2_STATUS": ("DRV2", "is drive 2 powered and on this bus"),
}


def judge_rate(
    name: str,
    count: int,
    window_s: float,
    cycle_s: float,
    bitrate: int,
    *,
    sender: tuple[str, str] | None = None,
    reference: str = "DBC",
    setting: str = "its cycle time setting",
) -> Item:
    """A cyclic message: heard at all, and at its rate (10 % off WARN, 50 % FAIL, after
    one frame's slack for the window's edges).

    ``cycle_s`` is the DBC's cycle time (``reference`` "DBC") or another
    documented one; ``sender``: (node, what to ask when it is silent), by
    default that of the DBC message ``name``; ``setting``: where the sender's
    rate is set.
    """
    node, question = _SENDER[name] if sender is None else sender
    expected = window_s / cycle_s
    figures = {"count": count, "rate_hz": count / window_s, "expected_rate_hz": 1.0 / cycle_s}
    if count == 0:
        return Item(
            name,
            Verdict.FAIL,
            "not heard",
            f"{name} not heard: {question} at {bitrate / 1e6:g} Mbit/s?",
            figures,
        )
    ratio = count / expected
    value = f"{count / window_s:.1f} Hz ({reference} {1.0 / cycle_s:g} Hz)"
    # A window holds one frame more or fewer than its length says, whatever the rate.
    off = max(abs(count - expected) - 1.0, 0.0) / expected
    if off > RATE_FAIL:
        return Item(
            name,
            Verdict.FAIL,
            value,
            f"{node} sends {name} at {ratio:.0%} of its {reference} rate: check {setting} "
            "and the bus load",
            figures,
        )
    if off > RATE_WARN:
        return Item(
            name,
            Verdict.WARN,
            value,
            f"{node} rate is {ratio:.0%} of the {reference}'s: frames lost or a slow host",
            figures,
        )
    return Item(name, Verdict.PASS, value, "", figures)


def judge_other_controller(states: Sequence[int], axis_commands: int = 0) -> Item:
    """A second controller on the bus while we send nothing: FAIL.

    ``states``: the CTRL_HEARTBEAT states heard; ``axis_commands``: the
    ``odrive`` profile's Set_Input_Torque / Set_Axis_State / Set_Controller_Mode
    frames heard for our two nodes.
    """
    if not states and not axis_commands:
        return Item("other controller", Verdict.PASS, "none", "")
    parts = []
    if states:
        names = sorted({enum_name(ControllerState, s) for s in states})
        parts.append(f"{len(states)} CTRL_HEARTBEAT ({', '.join(names)})")
    if axis_commands:
        parts.append(f"{axis_commands} ODrive commands to our nodes")
    return Item(
        "other controller",
        Verdict.FAIL,
        ", ".join(parts),
        "another controller is on the bus: stop it (dadhil run / hil, odrivetool, a script) "
        "before checking or running",
        {"heartbeats": len(states), "axis_commands": axis_commands},
    )


def judge_e2e(rejected: dict[str, int]) -> Item:
    """E2E rejections by reason: any CRC, DLC or value error is a FAIL, counter jumps a WARN."""
    total = sum(rejected.values())
    value = "none" if total == 0 else ", ".join(f"{k} {v}" for k, v in rejected.items() if v)
    hard = rejected.get("crc", 0) + rejected.get("dlc", 0) + rejected.get("value", 0)
    if hard:
        return Item(
            "E2E",
            Verdict.FAIL,
            value,
            "corrupted frames: check termination (60 ohm between CAN_H and CAN_L), "
            "wiring, and that every node uses this DBC",
            dict(rejected),
        )
    if total:
        return Item(
            "E2E",
            Verdict.WARN,
            value,
            "counter jumps or repeats: frames are lost or repeated (bus load, a slow host)",
            dict(rejected),
        )
    return Item("E2E", Verdict.PASS, value, "", dict(rejected))


def judge_drive(drive: int, state: int | None, faults: int) -> Item:
    """A drive's reported state: IDLE is ready, BOOT a WARN, ARMED or FAULT a FAIL."""
    name = f"DRV{drive} state"
    if state is None:
        return Item(name, Verdict.SKIP, "not heard", "")
    st = enum_name(DriveState, state)
    value = f"{st}, faults {fault_names(faults)}"
    figures = {"state": st, "faults": faults}
    if state == DriveState.FAULT:
        return Item(
            name,
            Verdict.FAIL,
            value,
            f"drive {drive} in FAULT ({fault_names(faults)}): fix the cause, a DISABLE "
            "command clears it",
            figures,
        )
    if state == DriveState.ARMED:
        return Item(
            name,
            Verdict.FAIL,
            value,
            f"drive {drive} is ARMED with no controller of ours: something else commands it",
            figures,
        )
    if state == DriveState.BOOT:
        return Item(name, Verdict.WARN, value, f"drive {drive} still booting: check again", figures)
    return Item(name, Verdict.PASS, value, "", figures)


def clear_errors_line(node_id: int, channel: str = "can0") -> str:
    """How an operator clears an axis' latched errors: odrivetool, or one ``cansend`` frame."""
    fid = odrive.frame_id(node_id, OdriveCmd.CLEAR_ERRORS)
    return (
        f"odrivetool: odrv0.clear_errors(), or `cansend {channel} "
        f"{fid:03X}#{odrive.clear_errors().hex().upper()}` (Clear_Errors)"
    )


def judge_axis(drive: int, axis: AxisObservation, channel: str = "can0") -> Item:
    """An ODrive axis' Heartbeat: IDLE is ready, an axis error or closed loop a FAIL.

    A state other than IDLE and CLOSED_LOOP_CONTROL (startup, a calibration)
    is a WARN. The advice for an error names the flags (:class:`AxisError`)
    and the operator's reset (Clear_Errors, :func:`clear_errors_line`):
    dadhil never clears an error itself.
    """
    name = f"DRV{drive} state"
    if axis.state is None:
        return Item(name, Verdict.SKIP, "not heard", "")
    st = enum_name(AxisState, axis.state)
    flags = axis_error_names(axis.error)
    value = f"{st}, axis error {flags} (ODrive node {axis.node_id})"
    figures = {"state": st, "axis_error": axis.error, "node_id": axis.node_id}
    if axis.error:
        return Item(
            name,
            Verdict.FAIL,
            value,
            f"drive {drive} (ODrive node {axis.node_id}) has latched {flags}: fix the cause, "
            f"then clear it ({clear_errors_line(axis.node_id, channel)}); it stays IDLE",
            figures,
        )
    if axis.state == AxisState.CLOSED_LOOP_CONTROL:
        return Item(
            name,
            Verdict.FAIL,
            value,
            f"drive {drive} is in CLOSED_LOOP_CONTROL with no controller of ours: something "
            "else commands it (or its startup sequence enters closed loop: turn that off)",
            figures,
        )
    if axis.state != AxisState.IDLE:
        return Item(
            name,
            Verdict.WARN,
            value,
            f"drive {drive} is in {st}, not IDLE: let it finish (startup, calibration), "
            "then check again",
            figures,
        )
    return Item(name, Verdict.PASS, value, "", figures)


def axis_error_names(error: int) -> str:
    """``Axis_Error`` bits by name (``NONE`` for 0; unnamed bits in hex)."""
    if not error:
        return "NONE"
    known = AxisError(error)
    names = [flag.name for flag in AxisError if flag and flag in known and flag.name]
    rest = error & ~sum(int(f) for f in AxisError)
    if rest:
        names.append(f"0x{rest:x}")
    return "|".join(names)


def judge_axis_link(drive: int, axis: AxisObservation, window_s: float, bitrate: int) -> Item:
    """An axis' Heartbeat rate against the firmware default (and its malformed frames)."""
    node = axis.node_id
    name = f"DRV{drive} Heartbeat"
    if axis.malformed:
        return Item(
            name,
            Verdict.FAIL,
            f"{axis.malformed} malformed frames from node {node}",
            f"ODrive node {node} sends frames that are not CAN Simple 0.6 (firmware 0.6.x?), "
            "or another device uses its IDs",
            {"malformed": axis.malformed},
        )
    return judge_rate(
        name,
        axis.heartbeats,
        window_s,
        odrive.HEARTBEAT_CYCLE_S,
        bitrate,
        sender=(
            f"ODrive node {node}",
            f"is drive {drive}'s ODrive powered, on this bus, at node ID {node} "
            f"(drive.odrive_node{drive}) and",
        ),
        reference="ODrive default",
        setting="axis.config.can.heartbeat_msg_rate_ms",
    )


def judge_estimates(
    drive: int,
    axis: AxisObservation,
    window_s: float,
    bitrate: int = DEFAULT_BITRATE,
    needed_period_s: float | None = None,
) -> Item:
    """Get_Encoder_Estimates: informative when the load angle is the ENC_POS node's;
    with a motor-side ``angle_source`` (``needed_period_s``: the loop period) they are
    the controller's reading and must come every period."""
    name = f"DRV{drive} encoder estimates"
    if needed_period_s is not None:
        node = axis.node_id
        return judge_rate(
            name,
            axis.estimates,
            window_s,
            needed_period_s,
            bitrate,
            sender=(
                f"ODrive node {node}",
                f"the controller reads its angle from them (drive.angle_source): is node "
                f"{node} sending Get_Encoder_Estimates",
            ),
            reference="loop",
            setting=f"axis.config.can.encoder_msg_rate_ms = {needed_period_s * 1e3:g}",
        )
    rate = axis.estimates / window_s
    figures = {"count": axis.estimates, "rate_hz": rate}
    if not axis.estimates:
        return Item(
            name, Verdict.SKIP, "not heard (informative: the jog reads ENC_POS)", "", figures
        )
    default = 1.0 / odrive.ENCODER_ESTIMATES_CYCLE_S
    return Item(name, Verdict.PASS, f"{rate:.1f} Hz (ODrive default {default:g} Hz)", "", figures)


def encoder_stats(counts: Sequence[int], counts_per_rev: int) -> tuple[float, float]:
    """Mean angle (rad, the middle of the mean count) and std (counts) of the readings."""
    if not counts:
        return math.nan, math.nan
    mean = statistics.fmean(counts)
    std = statistics.pstdev(counts) if len(counts) > 1 else 0.0
    return counts_to_rad(0, counts_per_rev) + mean * TWO_PI / counts_per_rev, std


def judge_encoder(counts: Sequence[int], counts_per_rev: int, noise_rad: float) -> Item:
    """Encoder noise over the window against the scenario's noise plus quantization."""
    if not counts:
        return Item("encoder", Verdict.SKIP, "no reading", "")
    mean, std = encoder_stats(counts, counts_per_rev)
    q = TWO_PI / counts_per_rev
    expected = math.hypot(noise_rad / q, math.sqrt(1 / 12))
    value = f"{mean:+.4f} rad, std {std:.2f} counts ({counts_per_rev} counts/rev)"
    figures = {"mean_rad": mean, "std_counts": std, "expected_std_counts": expected}
    if std > expected + NOISE_WARN_COUNTS:
        return Item(
            "encoder",
            Verdict.WARN,
            value,
            f"noisier than the scenario's {expected:.2f} counts: is the rig moving, "
            "or the encoder cable shielded?",
            figures,
        )
    return Item("encoder", Verdict.PASS, value, "", figures)


def judge_busload(load: float) -> Item:
    """Worst-case bus load over the window: 50 % WARN, 80 % FAIL."""
    value = f"{load:.1%}"
    figures = {"bus_load": load}
    if load > BUS_LOAD_FAIL:
        return Item(
            "bus load", Verdict.FAIL, value, "bus nearly saturated: raise the bitrate", figures
        )
    if load > BUS_LOAD_WARN:
        return Item(
            "bus load", Verdict.WARN, value, "little headroom left for the controller", figures
        )
    return Item("bus load", Verdict.PASS, value, "", figures)


def judge_passive(
    obs: Observation, codec: Codec, scenario: Scenario, channel: str = "can0"
) -> list[Item]:
    """Every passive item from one :class:`Observation`, in its drive profile's terms.

    ``channel``: the SocketCAN interface the ``cansend`` advice names.
    """
    # The encoder sends at the loop rate (the DBC's cycle time is its nominal 1 kHz).
    count = obs.counts.get("ENC_POS", 0)
    cycle = scenario.period_s
    nominal = codec.cycle_time_s("ENC_POS")
    assert nominal is not None  # cyclic by the DBC contract
    if abs(cycle - nominal) < 1e-9:
        items = [judge_rate("ENC_POS", count, obs.window_s, cycle, obs.bitrate)]
    else:
        items = [
            judge_rate(
                "ENC_POS",
                count,
                obs.window_s,
                cycle,
                obs.bitrate,
                reference="loop",
                setting="the encoder's rate against loop.rate_hz",
            )
        ]
    if obs.profile == "odrive":
        for k, axis in sorted(obs.axes.items()):
            items.append(judge_axis_link(k, axis, obs.window_s, obs.bitrate))
            source = scenario.drive.angle_source
            reads = source == "motor" or (source == "motor1" and k == 1)
            period = scenario.period_s if reads else None
            items.append(judge_estimates(k, axis, obs.window_s, obs.bitrate, period))
    else:
        for name in ("DRV1_STATUS", "DRV2_STATUS"):
            status_cycle = codec.cycle_time_s(name)
            assert status_cycle is not None
            count = obs.counts.get(name, 0)
            items.append(judge_rate(name, count, obs.window_s, status_cycle, obs.bitrate))
    commands = sum(a.commands for a in obs.axes.values())
    items.append(judge_other_controller(obs.heartbeat_states, commands))
    items.append(judge_e2e(obs.rejected))  # the DBC's frames (ENC_POS in both profiles)
    for drive in (1, 2):
        if obs.profile == "odrive":
            items.append(judge_axis(drive, obs.axes[drive], channel))
        else:
            state, faults = obs.drive_state.get(drive), obs.drive_fault.get(drive, 0)
            items.append(judge_drive(drive, state, faults))
    items.append(
        judge_encoder(
            obs.encoder_counts, scenario.encoder.counts_per_rev, scenario.encoder.noise_rad
        )
    )
    items.append(judge_busload(bus_load(obs.busy_s, obs.window_s)))
    return items


def listen(
    bus: can.BusABC, codec: Codec, scenario: Scenario, seconds: float, bitrate: int
) -> Observation:
    """The passive part: read every frame for ``seconds`` into a :class:`Tally`; send nothing."""
    tally = Tally(codec, scenario, bitrate)
    start = time.monotonic()
    end = start + seconds
    while (left := end - time.monotonic()) > 0:
        msg = bus.recv(min(left, 0.1))
        if msg is not None:
            tally.add(msg)
    return tally.observation(time.monotonic() - start)
