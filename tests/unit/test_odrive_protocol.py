"""ODrive CAN Simple codec (dadhil.protocol.odrive) and dbc/odrive-cansimple.dbc vs the vendor's.

The oracle is the vendor's ``odrive-cansimple-0.6.10.dbc`` shipped by the
``odrive-can`` package (MIT), read with cantools: our DBC must describe the same
frames, our packers' bytes must decode there to what we packed, and frames
encoded there must parse with our parsers. Skipped only when odrive-can is not
installed (it is in the ``dev`` extra).
"""

from __future__ import annotations

import contextlib
import importlib.resources
import math
import struct
from pathlib import Path
from typing import Any

import cantools
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from dadhil.errors import ProtocolError
from dadhil.protocol import odrive as od
from dadhil.protocol.codec import Codec
from dadhil.protocol.errors import (
    DlcError,
    FrameError,
    SignalRangeError,
    SignalValueError,
    UnknownIdError,
)

odrive_can = pytest.importorskip("odrive_can")

ROOT = Path(__file__).resolve().parents[2]
OUR_DBC = ROOT / "dbc" / "odrive-cansimple.dbc"
VENDOR_FILE = importlib.resources.files("odrive_can") / "dbc" / "odrive-cansimple-0.6.10.dbc"

OURS = cantools.database.load_file(str(OUR_DBC), strict=True)
VENDOR = cantools.database.load_string(VENDOR_FILE.read_text(), database_format="dbc")
VENDOR_AXES = 8  # the vendor DBC spells out Axis0..Axis7
VENDOR_PREFIX = "Axis0_"
# The one value the vendor tables have and we leave out: SENSORLESS_CONTROL was
# removed in firmware 0.5.2 (odrive_can.enums adds it back as a legacy value).
LEGACY_AXIS_STATE = {5: "SENSORLESS_CONTROL"}
VENDOR_ONLY_CHOICES = {"Axis_State": LEGACY_AXIS_STATE, "Axis_Requested_State": LEGACY_AXIS_STATE}

FLOAT32_MAX = float(np.finfo(np.float32).max)
float32s = st.floats(width=32, allow_nan=False, allow_infinity=False)
node_ids = st.integers(min_value=0, max_value=od.MAX_NODE_ID)
u32s = st.integers(min_value=0, max_value=0xFFFFFFFF)


def vendor_message(node_id: int, cmd: od.OdriveCmd) -> Any:
    """The vendor message of ``cmd`` for ``node_id``, looked up by the ID we compute.

    Nodes above 7 are not spelled out in the vendor DBC; their layout is node
    0's, so they get Axis0's message after checking that only the node bits differ.
    """
    arbitration_id = od.frame_id(node_id, cmd)
    if node_id < VENDOR_AXES:
        msg = VENDOR.get_message_by_frame_id(arbitration_id)
        assert msg.name == f"Axis{node_id}_{od.MESSAGE_NAMES[cmd]}"
        return msg
    msg = VENDOR.get_message_by_name(VENDOR_PREFIX + od.MESSAGE_NAMES[cmd])
    assert arbitration_id & 0x1F == msg.frame_id and arbitration_id >> 5 == node_id
    return msg


def choices(signal: Any) -> dict[int, str]:
    return {int(value): str(name) for value, name in (signal.choices or {}).items()}


def members(kind: Any) -> dict[int, str]:
    # __members__, not iteration: iterating an IntFlag skips NONE (0).
    return {int(m.value): name for name, m in kind.__members__.items()}


# ---------------------------------------------------------------- the DBC itself


def test_vendor_dbc_is_the_0_6_10_file():
    assert VENDOR.version == "0.6.10"
    assert len(VENDOR.messages) > 100  # the whole protocol for 8 axes, or this checks nothing


def test_our_dbc_matches_the_vendor_layout_message_by_message():
    compared = 0
    assert len(OURS.messages) == len(od.OdriveCmd) == 7
    for ours in OURS.messages:
        vendor = VENDOR.get_message_by_name(VENDOR_PREFIX + ours.name)
        assert (ours.frame_id, ours.length) == (vendor.frame_id, vendor.length), ours.name
        assert ours.is_extended_frame is vendor.is_extended_frame is False
        assert {s.name for s in ours.signals} == {s.name for s in vendor.signals}, ours.name
        for sig in ours.signals:
            theirs = vendor.get_signal_by_name(sig.name)
            where = f"{ours.name}.{sig.name}"
            assert sig.start == theirs.start, where
            assert sig.length == theirs.length, where
            assert sig.byte_order == theirs.byte_order == "little_endian", where
            assert sig.is_signed == theirs.is_signed, where
            assert sig.is_float == theirs.is_float, where
            assert (sig.scale, sig.offset) == (theirs.scale, theirs.offset), where
            expected = choices(theirs)
            for value in VENDOR_ONLY_CHOICES.get(sig.name, {}):
                expected.pop(value, None)
            if sig.choices:
                assert choices(sig) == expected, where
            compared += 1
    assert compared == 11  # every signal of the seven messages, or this checks nothing


def test_float_signals_are_float32_and_the_rest_integers():
    floats = {(m.name, s.name) for m in OURS.messages for s in m.signals if s.is_float}
    assert floats == {
        ("Get_Encoder_Estimates", "Pos_Estimate"),
        ("Get_Encoder_Estimates", "Vel_Estimate"),
        ("Set_Input_Torque", "Input_Torque"),
    }
    assert all(s.length == 32 for m in OURS.messages for s in m.signals if s.is_float)


def test_every_vendor_axis_id_is_frame_id_of_node_and_cmd():
    seen = 0
    for node in range(VENDOR_AXES):
        for cmd in od.OdriveCmd:
            msg = VENDOR.get_message_by_name(f"Axis{node}_{od.MESSAGE_NAMES[cmd]}")
            assert msg.frame_id == od.frame_id(node, cmd)
            assert od.split_id(msg.frame_id) == odrive_can.extract_ids(msg.frame_id)
            assert od.split_id(msg.frame_id) == (node, cmd)
            seen += 1
    assert seen == VENDOR_AXES * 7


def test_module_tables_mirror_our_dbc():
    by_name = {m.name: m for m in OURS.messages}
    for cmd in od.OdriveCmd:
        msg = by_name[od.MESSAGE_NAMES[cmd]]
        assert msg.frame_id == cmd and msg.length == od.DLC[cmd]
    tables = {
        ("Heartbeat", "Axis_State"): od.AxisState,
        ("Set_Axis_State", "Axis_Requested_State"): od.AxisState,
        ("Heartbeat", "Procedure_Result"): od.ProcedureResult,
        ("Heartbeat", "Axis_Error"): od.AxisError,
        ("Set_Controller_Mode", "Control_Mode"): od.ControlMode,
        ("Set_Controller_Mode", "Input_Mode"): od.InputMode,
    }
    for (message, signal), kind in tables.items():
        table = choices(by_name[message].get_signal_by_name(signal))
        assert table == members(kind), (message, signal)


def test_enums_agree_with_the_odrive_can_package_enums():
    # A second vendor-side source: odrive_can.enums, generated from the firmware.
    from odrive_can import enums

    pairs = [
        (od.AxisState, enums.AxisState),
        (od.ControlMode, enums.ControlMode),
        (od.InputMode, enums.InputMode),
        (od.ProcedureResult, enums.ProcedureResult),
        (od.AxisError, enums.ODriveError),
    ]
    for ours, theirs in pairs:
        expected = members(theirs)
        if ours is od.AxisState:
            assert expected.pop(5) == "SENSORLESS_CONTROL"
        assert members(ours) == expected, ours.__name__
    assert od.AxisError.WATCHDOG_TIMER_EXPIRED == 0x1000000
    assert od.AxisError.ESTOP_REQUESTED == 0x2000000


def test_cycle_times_are_the_odrive_defaults():
    assert OURS.get_message_by_name("Heartbeat").cycle_time == 100
    assert OURS.get_message_by_name("Get_Encoder_Estimates").cycle_time == 10


# ---------------------------------------------------------------- ours -> vendor


@given(node_ids, float32s)
def test_set_input_torque_decodes_on_the_vendor_dbc(node, torque):
    msg = vendor_message(node, od.OdriveCmd.SET_INPUT_TORQUE)
    data = od.set_input_torque(torque)
    assert len(data) == msg.length
    assert msg.decode(data, decode_choices=False) == {"Input_Torque": torque}


@given(st.floats(min_value=-FLOAT32_MAX, max_value=FLOAT32_MAX))
def test_set_input_torque_rounds_a_double_to_the_nearest_float32(torque):
    msg = vendor_message(0, od.OdriveCmd.SET_INPUT_TORQUE)
    decoded = msg.decode(od.set_input_torque(torque))["Input_Torque"]
    assert decoded == float(np.float32(torque))


@given(node_ids, st.sampled_from(od.AxisState))
def test_set_axis_state_decodes_on_the_vendor_dbc(node, state):
    msg = vendor_message(node, od.OdriveCmd.SET_AXIS_STATE)
    decoded = msg.decode(od.set_axis_state(state), decode_choices=False)
    assert decoded == {"Axis_Requested_State": int(state)}
    assert msg.decode(od.set_axis_state(state))["Axis_Requested_State"] == state.name


@given(node_ids, st.sampled_from(od.ControlMode), st.sampled_from(od.InputMode))
def test_set_controller_mode_decodes_on_the_vendor_dbc(node, control, input_mode):
    msg = vendor_message(node, od.OdriveCmd.SET_CONTROLLER_MODE)
    decoded = msg.decode(od.set_controller_mode(control, input_mode))
    assert decoded == {"Control_Mode": control.name, "Input_Mode": input_mode.name}


@given(node_ids, st.booleans())
def test_clear_errors_and_estop_decode_on_the_vendor_dbc(node, identify):
    clear = vendor_message(node, od.OdriveCmd.CLEAR_ERRORS)
    assert clear.decode(od.clear_errors(identify)) == {"Identify": int(identify)}
    stop = vendor_message(node, od.OdriveCmd.ESTOP)
    assert stop.length == len(od.estop()) == 0


@given(
    node_ids,
    u32s,
    st.sampled_from(od.AxisState),
    st.sampled_from(od.ProcedureResult),
    st.booleans(),
)
def test_heartbeat_decodes_on_the_vendor_dbc(node, error, state, result, done):
    msg = vendor_message(node, od.OdriveCmd.HEARTBEAT)
    data = od.heartbeat(error, state, result, done)
    assert len(data) == msg.length
    assert msg.decode(data, decode_choices=False) == {
        "Axis_Error": error,
        "Axis_State": int(state),
        "Procedure_Result": int(result),
        "Trajectory_Done_Flag": int(done),
    }


@given(node_ids, float32s, float32s)
def test_encoder_estimates_decode_on_the_vendor_dbc(node, pos, vel):
    msg = vendor_message(node, od.OdriveCmd.GET_ENCODER_ESTIMATES)
    decoded = msg.decode(od.encoder_estimates(pos, vel))
    assert decoded == {"Pos_Estimate": pos, "Vel_Estimate": vel}


# ---------------------------------------------------------------- vendor -> ours


@given(node_ids, u32s, st.sampled_from(od.AxisState), st.sampled_from(od.ProcedureResult))
def test_vendor_heartbeat_parses(node, error, state, result):
    for done in (0, 1):
        msg = vendor_message(node, od.OdriveCmd.HEARTBEAT)
        data = msg.encode(
            {
                "Axis_Error": error,
                "Axis_State": int(state),
                "Procedure_Result": int(result),
                "Trajectory_Done_Flag": done,
            }
        )
        beat = od.parse_heartbeat(data, msg.frame_id)
        assert beat == (error, state, result, bool(done))
        assert type(beat.axis_state) is od.AxisState
        assert type(beat.axis_error) is od.AxisError


@given(node_ids, float32s, float32s)
def test_vendor_encoder_estimates_parse(node, pos, vel):
    msg = vendor_message(node, od.OdriveCmd.GET_ENCODER_ESTIMATES)
    data = msg.encode({"Pos_Estimate": pos, "Vel_Estimate": vel})
    assert od.parse_encoder_estimates(data) == (pos, vel)


@given(node_ids, float32s)
def test_vendor_set_input_torque_parses(node, torque):
    msg = vendor_message(node, od.OdriveCmd.SET_INPUT_TORQUE)
    assert od.parse_set_input_torque(msg.encode({"Input_Torque": torque})) == torque


@given(node_ids, st.sampled_from(od.AxisState))
def test_vendor_set_axis_state_parses(node, state):
    msg = vendor_message(node, od.OdriveCmd.SET_AXIS_STATE)
    parsed = od.parse_set_axis_state(msg.encode({"Axis_Requested_State": int(state)}))
    assert parsed is state


@given(node_ids, st.sampled_from(od.ControlMode), st.sampled_from(od.InputMode))
def test_vendor_set_controller_mode_parses(node, control, input_mode):
    msg = vendor_message(node, od.OdriveCmd.SET_CONTROLLER_MODE)
    data = msg.encode({"Control_Mode": int(control), "Input_Mode": int(input_mode)})
    assert od.parse_set_controller_mode(data) == (control, input_mode)


@given(node_ids, st.booleans())
def test_vendor_clear_errors_parses(node, identify):
    msg = vendor_message(node, od.OdriveCmd.CLEAR_ERRORS)
    assert od.parse_clear_errors(msg.encode({"Identify": int(identify)})) is identify


# ---------------------------------------------------------------- IDs


@given(node_ids, st.sampled_from(od.OdriveCmd))
def test_frame_id_and_split_id_are_inverse(node, cmd):
    arbitration_id = od.frame_id(node, cmd)
    assert 0 <= arbitration_id <= 0x7FF
    assert od.split_id(arbitration_id) == (node, cmd)


@pytest.mark.parametrize(("node", "cmd"), [(-1, 1), (64, 1), (0, 32), (0, -1)])
def test_frame_id_rejects_out_of_range_parts(node, cmd):
    with pytest.raises(ProtocolError, match="out of range"):
        od.frame_id(node, cmd)


def test_split_id_rejects_a_non_standard_id_as_a_frame_error():
    with pytest.raises(UnknownIdError):
        od.split_id(0x800)
    with pytest.raises(UnknownIdError):
        od.split_id(-1)


def test_a_node_s_32_ids_and_the_dadhil_messages_among_them():
    codec = Codec.load()

    def clash(node: int) -> tuple[int, int, list[str]]:
        lo, hi = od.node_ids(node)
        return lo, hi, codec.messages_between(lo, hi)

    assert clash(1) == (0x020, 0x03F, [])  # the default nodes are clear
    assert clash(2) == (0x040, 0x05F, [])
    assert clash(8) == (0x100, 0x11F, ["DRV1_CMD", "DRV2_CMD"])
    assert clash(0) == (0x000, 0x01F, ["ESTOP"])
    assert codec.id_clash(*od.node_ids(8)) == "IDs 0x100..0x11F hold DRV1_CMD, DRV2_CMD of the DBC"
    assert codec.id_clash(*od.node_ids(1)) == ""
    with pytest.raises(ProtocolError):
        od.node_ids(od.MAX_NODE_ID + 1)


# ---------------------------------------------------------------- garbage

PARSERS = {
    od.OdriveCmd.HEARTBEAT: od.parse_heartbeat,
    od.OdriveCmd.ESTOP: od.parse_estop,
    od.OdriveCmd.SET_AXIS_STATE: od.parse_set_axis_state,
    od.OdriveCmd.GET_ENCODER_ESTIMATES: od.parse_encoder_estimates,
    od.OdriveCmd.SET_CONTROLLER_MODE: od.parse_set_controller_mode,
    od.OdriveCmd.SET_INPUT_TORQUE: od.parse_set_input_torque,
    od.OdriveCmd.CLEAR_ERRORS: od.parse_clear_errors,
}


def test_every_message_has_a_parser():
    assert set(PARSERS) == set(od.OdriveCmd)


@pytest.mark.parametrize("cmd", list(od.OdriveCmd))
def test_a_wrong_length_is_a_dlc_error_naming_the_frame(cmd):
    good = od.DLC[cmd]
    for length in (good - 1, good + 1, 0, 8):
        if length < 0 or length == good:
            continue
        with pytest.raises(DlcError) as info:
            PARSERS[cmd](bytes(length), od.frame_id(5, cmd))
        assert info.value.arbitration_id == od.frame_id(5, cmd)
        assert info.value.message_name == od.MESSAGE_NAMES[cmd]


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_torque_and_estimates_are_rejected_both_ways(bad):
    with pytest.raises(SignalValueError):
        od.parse_set_input_torque(struct.pack("<f4x", bad))
    with pytest.raises(SignalValueError):
        od.parse_encoder_estimates(struct.pack("<ff", 0.0, bad))
    with pytest.raises(SignalRangeError):
        od.set_input_torque(bad)
    with pytest.raises(SignalRangeError):
        od.encoder_estimates(bad, 0.0)


def test_a_finite_double_beyond_float32_cannot_be_packed():
    with pytest.raises(SignalRangeError, match="float32"):
        od.set_input_torque(1e39)


def test_values_outside_their_tables_are_signal_value_errors():
    with pytest.raises(SignalValueError, match="Axis_Requested_State 5"):
        od.parse_set_axis_state(od.set_axis_state(5))
    with pytest.raises(SignalValueError, match="Control_Mode"):
        od.parse_set_controller_mode(od.set_controller_mode(9, od.InputMode.PASSTHROUGH))
    with pytest.raises(SignalValueError, match="Procedure_Result"):
        od.parse_heartbeat(od.heartbeat(0, od.AxisState.IDLE, 200))


def test_out_of_range_integers_cannot_be_packed():
    with pytest.raises(SignalRangeError):
        od.set_axis_state(-1)
    with pytest.raises(SignalRangeError):
        od.set_controller_mode(1 << 32, 1)
    with pytest.raises(SignalRangeError):
        od.heartbeat(0, 256)


@given(st.sampled_from(od.OdriveCmd), st.binary(max_size=9))
def test_random_bytes_never_raise_anything_but_a_frame_error(cmd, data):
    with contextlib.suppress(FrameError):
        PARSERS[cmd](data)


def test_axis_requests_read_as_the_vendor_dbc_says_they_should():
    """What the controller and dadhil check send to arm and disarm an axis, read with the
    vendor's DBC: torque control in passthrough, then closed loop; IDLE to rest."""
    arm = od.axis_request(3, closed_loop=True)
    rest = od.axis_request(3, closed_loop=False)
    decoded = [
        (
            VENDOR.get_message_by_frame_id(fid).name,
            VENDOR.decode_message(fid, data, decode_choices=False),
        )
        for fid, data in arm + rest
    ]
    assert decoded == [
        ("Axis3_Set_Controller_Mode", {"Control_Mode": 1, "Input_Mode": 1}),
        ("Axis3_Set_Axis_State", {"Axis_Requested_State": 8}),
        ("Axis3_Set_Axis_State", {"Axis_Requested_State": 1}),
    ]
