"""The E2E codec (dadhil.protocol.codec): equivalence with cantools, E2E checks, fuzzing."""

from __future__ import annotations

import json
import math
import random
import subprocess
import sys
from pathlib import Path
from typing import Any

import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dadhil.errors import ProtocolError
from dadhil.protocol import crc
from dadhil.protocol.codec import Codec
from dadhil.protocol.dbc import MessageSpec, SignalSpec
from dadhil.protocol.errors import (
    CounterJumpError,
    CrcError,
    DlcError,
    FrameError,
    SignalRangeError,
    SignalValueError,
    StaleCounterError,
    UnknownIdError,
)
from dadhil.protocol.values import (
    ControllerState,
    DriveCommand,
    DriveFault,
    DriveMode,
    DriveState,
    DriveStatus,
    EncoderPosition,
    EncoderStatus,
    Estop,
    EstopReason,
    Heartbeat,
    Node,
    enum_name,
)

ROOT = Path(__file__).resolve().parents[2]
DBC = ROOT / "dbc" / "dadhil.dbc"

# IDs come from the DBC, like everywhere else.
_CODEC = Codec.load()
ALL = sorted(_CODEC.messages)
ENC_ID = _CODEC.frame_id("ENC_POS")
CMD1_ID = _CODEC.frame_id("DRV1_CMD")
CMD2_ID = _CODEC.frame_id("DRV2_CMD")
ESTOP_ID = _CODEC.frame_id("ESTOP")

# An extra message with an awkward layout (unaligned, offset, sign extension
# across bytes, CRC in the middle), appended to the real DBC, so the generic
# code generator is checked beyond the shapes the real messages happen to use.
ODD_MESSAGE = """
BO_ 1000 ODD: 8 CTRL
 SG_ A : 3|13@1- (0.5,-3) [-2051|2044.5] "" DRV1
 SG_ B : 16|7@1+ (1,0) [0|127] "" DRV1
 SG_ C : 23|17@1- (0.25,0) [-16384|16383.75] "" DRV1
 SG_ Counter : 44|4@1+ (1,0) [0|15] "" DRV1
 SG_ CRC : 48|8@1+ (1,0) [0|255] "" DRV1
 SG_ D : 56|8@1- (1,10) [-118|137] "" DRV1
 SG_ E : 0|3@1+ (2,1) [1|15] "" DRV1
"""


@pytest.fixture(scope="module")
def codec() -> Codec:
    return Codec.load()


@pytest.fixture(scope="module")
def odd_codec() -> Codec:
    text = DBC.read_text()
    head, sep, tail = text.partition("\n\nBO_TX_BU_")
    return Codec.from_string(head + "\n" + ODD_MESSAGE + sep + tail, source="odd.dbc")


def _reference_db(codec: Codec) -> Any:
    return codec.database


def _value_strategy(sig: SignalSpec) -> st.SearchStrategy[Any]:
    if sig.choices:
        return st.sampled_from(sorted(sig.choices))
    if sig.is_identity:
        return st.integers(min_value=math.ceil(sig.minimum), max_value=math.floor(sig.maximum))
    return st.floats(min_value=sig.minimum, max_value=sig.maximum, allow_nan=False)


def _cantools_encode(db: Any, spec: MessageSpec, values: dict[str, Any], counter: int) -> bytes:
    data = bytearray(
        db.encode_message(spec.name, {**values, "Counter": counter, "CRC": 0}, strict=True)
    )
    data[spec.crc_byte] = crc.e2e_crc(spec.frame_id, data, spec.crc_byte)
    return bytes(data)


def _all_names(codec: Codec) -> list[str]:
    return sorted(codec.messages)


# ---------------------------------------------------------------- equivalence


def _check_encode_matches(codec: Codec, name: str, data: st.DataObject) -> None:
    spec = codec.message(name)
    values = {f: data.draw(_value_strategy(spec.signals[f]), label=f) for f in spec.fields}
    counter = data.draw(st.integers(0, 15), label="counter")
    encoder = codec.encoder(name)
    encoder.reset(counter)
    ours = encoder.pack(*(values[f] for f in spec.fields))
    assert ours == _cantools_encode(codec.database, spec, values, counter)
    assert encoder.counter == (counter + 1) & 15


def _check_decode_matches(codec: Codec, name: str, data: st.DataObject) -> None:
    spec = codec.message(name)
    payload = bytearray(data.draw(st.binary(min_size=spec.length, max_size=spec.length)))
    payload[spec.crc_byte] = crc.e2e_crc(spec.frame_id, payload, spec.crc_byte)
    unpack = codec.receiver(messages=[name]).unpacker(name)
    ref = codec.database.decode_message(name, bytes(payload), decode_choices=False)
    # cantools' own reading of the DBC ranges decides what a receiver must refuse.
    signals = {s.name: s for s in codec.database.get_message_by_name(name).signals}
    outside = [
        f
        for f in spec.fields
        if (signals[f].minimum is not None and ref[f] < signals[f].minimum - 1e-9)
        or (signals[f].maximum is not None and ref[f] > signals[f].maximum + 1e-9)
    ]
    if outside:
        with pytest.raises(SignalValueError, match=outside[0]):
            unpack(bytes(payload))
        return
    ours = unpack(bytes(payload))
    expected = tuple(ref[f] for f in spec.fields)
    assert ours == expected
    assert [type(v) for v in ours] == [type(v) for v in expected]


@pytest.mark.parametrize("name", ALL)
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_encode_matches_cantools(codec: Codec, name: str, data: st.DataObject) -> None:
    _check_encode_matches(codec, name, data)


@pytest.mark.parametrize("name", ALL)
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_decode_matches_cantools(codec: Codec, name: str, data: st.DataObject) -> None:
    _check_decode_matches(codec, name, data)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_odd_layout_matches_cantools(odd_codec: Codec, data: st.DataObject) -> None:
    _check_encode_matches(odd_codec, "ODD", data)
    _check_decode_matches(odd_codec, "ODD", data)


def test_odd_layout_crc_in_the_middle(odd_codec: Codec) -> None:
    spec = odd_codec.message("ODD")
    assert spec.crc_byte == 6
    encoder = odd_codec.encoder("ODD")
    values = {"A": 0.5, "B": 3, "C": -1.25, "D": 137, "E": 15}
    frame = encoder.pack(*(values[f] for f in encoder.fields))
    assert frame[6] == crc.e2e_crc(spec.frame_id, frame, 6)
    decoded = odd_codec.receiver(messages=["ODD"]).unpacker("ODD")(frame)
    assert dict(zip(encoder.fields, decoded, strict=True)) == values


@settings(max_examples=200, deadline=None)
@given(
    torque=st.floats(min_value=-3.2768, max_value=3.2767, allow_nan=False),
    mode=st.sampled_from(list(DriveMode)),
)
def test_round_trip_within_half_a_step(codec: Codec, torque: float, mode: DriveMode) -> None:
    frame = codec.encoder("DRV1_CMD").pack(torque, mode)
    name, value = codec.receiver("DRV1").decode(CMD1_ID, frame)
    assert name == "DRV1_CMD"
    assert isinstance(value, DriveCommand)
    assert abs(value.torque_nm - torque) <= 0.5e-4 + 1e-12
    assert value.mode is mode


def test_layout_comes_from_the_dbc(tmp_path: Path) -> None:
    # Change the torque scale in the DBC only: the codec must follow it.
    text = DBC.read_text().replace(
        'SG_ Torque : 0|16@1- (0.0001,0) [-3.2768|3.2767] "N m" DRV1',
        'SG_ Torque : 0|16@1- (0.001,0) [-32.768|32.767] "N m" DRV1',
    )
    path = tmp_path / "scaled.dbc"
    path.write_text(text)
    scaled = Codec.load(path)
    frame = scaled.encoder("DRV1_CMD").pack(1.0, 1)
    assert int.from_bytes(frame[0:2], "little", signed=True) == 1000
    assert Codec.load().encoder("DRV1_CMD").pack(1.0, 1)[0:2] == (10000).to_bytes(2, "little")


# ---------------------------------------------------------------- E2E


def _enc_frames(codec: Codec, count: int, start: int = 0) -> list[bytes]:
    encoder = codec.encoder("ENC_POS")
    encoder.reset(start)
    return [encoder.pack(i, 0.001 * i, 0) for i in range(count)]


def test_first_frame_accepted_with_any_counter(codec: Codec) -> None:
    for start in (0, 7, 15):
        rx = codec.receiver("CTRL")
        frame = _enc_frames(codec, 1, start)[0]
        assert frame[6] & 15 == start
        assert rx.unpack(ENC_ID, frame) == ("ENC_POS", (0, 0.0, 0))
        assert rx.stats.accepted == 1


def test_counter_wraps_15_to_0(codec: Codec) -> None:
    frames = _enc_frames(codec, 40, start=13)
    counters = [f[6] & 15 for f in frames]
    assert counters[:4] == [13, 14, 15, 0]
    rx = codec.receiver("CTRL")
    for frame in frames:
        rx.unpack(ENC_ID, frame)
    assert rx.stats.accepted == 40
    assert rx.stats.rejected == 0


def test_bad_crc(codec: Codec) -> None:
    rx = codec.receiver("CTRL")
    frame = bytearray(_enc_frames(codec, 1)[0])
    frame[2] ^= 0x10
    with pytest.raises(CrcError) as exc:
        rx.unpack(ENC_ID, bytes(frame))
    assert exc.value.message_name == "ENC_POS"
    assert exc.value.arbitration_id == ENC_ID
    frame = bytearray(_enc_frames(codec, 1)[0])
    frame[7] ^= 0x01
    with pytest.raises(CrcError):
        rx.unpack(ENC_ID, bytes(frame))
    stats = rx.stats
    assert (stats.crc, stats.accepted) == (2, 0)
    assert stats.per_message["ENC_POS"].crc == 2


def test_same_payload_under_another_id_fails_crc(codec: Codec) -> None:
    frame = codec.encoder("DRV1_CMD").pack(0.1, 1)
    rx = codec.receiver(["DRV1", "DRV2"])
    with pytest.raises(CrcError):
        rx.unpack(CMD2_ID, frame)  # data ID differs


@pytest.mark.parametrize("length", [0, 1, 7, 9, 64])
def test_wrong_dlc(codec: Codec, length: int) -> None:
    rx = codec.receiver("CTRL")
    frame = (_enc_frames(codec, 1)[0] + bytes(64))[:length]
    with pytest.raises(DlcError):
        rx.unpack(ENC_ID, frame)
    assert rx.stats.dlc == 1
    assert rx.stats.accepted == 0


def test_stale_counter(codec: Codec) -> None:
    rx = codec.receiver("CTRL")
    frames = _enc_frames(codec, 2)
    rx.unpack(ENC_ID, frames[0])
    with pytest.raises(StaleCounterError):
        rx.unpack(ENC_ID, frames[0])
    rx.unpack(ENC_ID, frames[1])  # the sequence goes on
    assert (rx.stats.stale, rx.stats.accepted) == (1, 2)


def test_counter_jump_and_resync(codec: Codec) -> None:
    rx = codec.receiver("CTRL")  # default max step 3
    frames = _enc_frames(codec, 20)
    rx.unpack(ENC_ID, frames[0])
    rx.unpack(ENC_ID, frames[3])  # step 3: two frames lost, tolerated
    with pytest.raises(CounterJumpError):
        rx.unpack(ENC_ID, frames[7])  # step 4
    rx.unpack(ENC_ID, frames[8])  # re-synchronised on 7
    stats = rx.stats
    assert (stats.accepted, stats.counter_jump) == (3, 1)


def test_counter_jump_tolerance_is_configurable(codec: Codec) -> None:
    frames = _enc_frames(codec, 4)
    strict = codec.receiver("CTRL", max_counter_jump=1)
    strict.unpack(ENC_ID, frames[0])
    with pytest.raises(CounterJumpError):
        strict.unpack(ENC_ID, frames[2])
    loose = codec.receiver("CTRL", max_counter_jump=15)
    loose.unpack(ENC_ID, frames[0])
    loose.unpack(ENC_ID, _enc_frames(codec, 1, start=15)[0])  # step 15
    with pytest.raises(ValueError):
        codec.receiver("CTRL", max_counter_jump=0)
    with pytest.raises(ValueError):
        codec.receiver("CTRL", max_counter_jump=16)


def test_reset_makes_next_frame_a_first_frame(codec: Codec) -> None:
    rx = codec.receiver("CTRL")
    frames = _enc_frames(codec, 10)
    rx.unpack(ENC_ID, frames[0])
    rx.reset("ENC_POS")
    rx.unpack(ENC_ID, frames[9])  # would be a jump without the reset
    rx.reset()
    rx.unpack(ENC_ID, frames[9])  # would be stale without the reset
    rx.clear_stats()
    assert rx.stats.accepted == 0


def test_unknown_id(codec: Codec) -> None:
    rx = codec.receiver("CTRL")
    with pytest.raises(UnknownIdError, match="not in the CAN database"):
        rx.unpack(0x555, bytes(8))  # not in the DBC
    with pytest.raises(UnknownIdError, match="DRV1_CMD not handled"):
        rx.unpack(CMD1_ID, bytes(8))
    assert rx.stats.unknown_id == 2
    assert not rx.accepts(CMD1_ID)
    assert rx.accepts(ENC_ID)


def test_each_rejection_has_its_own_type() -> None:
    kinds = [UnknownIdError, DlcError, CrcError, StaleCounterError, CounterJumpError]
    for kind in kinds:
        assert issubclass(kind, FrameError)
        assert issubclass(kind, ProtocolError)
        assert not any(issubclass(kind, other) for other in kinds if other is not kind)


def test_senders_keep_separate_counters(codec: Codec) -> None:
    one, two = codec.encoder("DRV1_CMD"), codec.encoder("DRV1_CMD")
    assert one.pack(0.0, 0)[6] == two.pack(0.0, 0)[6] == 0
    assert one.pack(0.0, 0)[6] == 1


def test_estop_state_is_per_source(codec: Codec) -> None:
    rx = codec.receiver("DRV1")
    from_ctrl = codec.encoder("ESTOP")
    from_drv2 = codec.encoder("ESTOP")
    for _ in range(3):
        rx.decode(ESTOP_ID, from_ctrl.encode(Estop(Node.CTRL, EstopReason.OPERATOR)))
        rx.decode(ESTOP_ID, from_drv2.encode(Estop(Node.DRV2, EstopReason.FAULT)))
    assert rx.stats.per_message["ESTOP"].accepted == 6
    frame = from_drv2.encode(Estop(Node.DRV2, EstopReason.FAULT))
    rx.decode(ESTOP_ID, frame)
    with pytest.raises(StaleCounterError):
        rx.decode(ESTOP_ID, frame)


# ---------------------------------------------------------------- encoding rules


def test_out_of_range_raises_and_keeps_counter(codec: Codec) -> None:
    encoder = codec.encoder("DRV1_CMD")
    for bad in (3.5, -3.3, math.inf, math.nan):
        with pytest.raises(SignalRangeError, match=r"DRV1_CMD\.Torque"):
            encoder.pack(bad, 1)
    with pytest.raises(SignalRangeError, match=r"DRV1_CMD\.Mode"):
        encoder.pack(0.0, 2)
    assert encoder.counter == 0


def test_saturate_clamps_to_dbc_range(codec: Codec) -> None:
    encoder = codec.encoder("DRV1_CMD", saturate=True)
    low, high = codec.limits("DRV1_CMD", "Torque")
    rx = codec.receiver("DRV1")
    for value, expected in ((10.0, high), (-10.0, low), (math.inf, high), (-math.inf, low)):
        _, decoded = rx.decode(CMD1_ID, encoder.pack(value, 1))
        assert isinstance(decoded, DriveCommand)
        assert decoded.torque_nm == pytest.approx(expected, abs=1e-4)
    with pytest.raises(SignalRangeError):
        encoder.pack(math.nan, 1)
    with pytest.raises(SignalRangeError):
        encoder.pack(0.0, 5)  # value-table signals never saturate


def test_typed_round_trip_all_messages(codec: Codec) -> None:
    cases = [
        ("DRV1_CMD", "DRV1", DriveCommand(-0.25, DriveMode.TORQUE)),
        ("DRV2_CMD", "DRV2", DriveCommand(0.5, DriveMode.DISABLE)),
        ("ENC_POS", "CTRL", EncoderPosition(-(2**31), 12.345, EncoderStatus.VELOCITY_SATURATED)),
        (
            "DRV1_STATUS",
            "CTRL",
            DriveStatus(DriveState.FAULT, DriveFault.TIMEOUT | DriveFault.CLAMP, 0.1, -300.0),
        ),
        ("DRV2_STATUS", "CTRL", DriveStatus(DriveState.ARMED, DriveFault.NONE, -0.5, 3.0)),
        ("CTRL_HEARTBEAT", "ENC", Heartbeat(ControllerState.RUNNING)),
        ("ESTOP", "CTRL", Estop(Node.ENC, EstopReason.LIMIT)),
    ]
    for name, node, value in cases:
        frame = codec.encoder(name).encode(value)
        got_name, got = codec.receiver(node).decode(codec.frame_id(name), frame)
        assert got_name == name
        assert type(got) is type(value)
        for a, b in zip(got, value, strict=True):
            assert float(a) == pytest.approx(float(b), abs=0.01)
            assert type(a) is type(b)


def test_typed_encode_checks_type(codec: Codec) -> None:
    with pytest.raises(TypeError):
        codec.encoder("DRV1_CMD").encode(Heartbeat(ControllerState.INIT))


def test_unknown_enum_value_is_a_value_error(codec: Codec) -> None:
    spec = codec.message("DRV1_STATUS")
    frame = bytearray(8)
    frame[0] = 9  # no such DriveState
    frame[spec.crc_byte] = crc.e2e_crc(spec.frame_id, frame, spec.crc_byte)
    rx = codec.receiver("CTRL")
    with pytest.raises(SignalValueError, match=r"State 9 outside \[0, 3\]"):
        rx.decode(spec.frame_id, bytes(frame))
    # The fast path refuses it too: a value outside the DBC range is a protocol
    # error like a bad CRC, whatever API reads the frame.
    fast = codec.receiver("CTRL").unpacker("DRV1_STATUS")
    with pytest.raises(SignalValueError):
        fast(bytes(frame))
    assert rx.stats.value == 1
    assert rx.stats.accepted == 0
    assert rx.stats.by_reason()["value"] == 1


# ---------------------------------------------------------------- node-aware API


def test_node_aware_helpers(codec: Codec) -> None:
    assert set(codec.encoders("CTRL")) == {"DRV1_CMD", "DRV2_CMD", "CTRL_HEARTBEAT", "ESTOP"}
    assert set(codec.encoders("ENC")) == {"ENC_POS", "ESTOP"}
    assert set(codec.receiver("CTRL").message_names) == {
        "ENC_POS",
        "DRV1_STATUS",
        "DRV2_STATUS",
        "ESTOP",
    }
    emulator = codec.receiver(["DRV1", "DRV2", "ENC"])
    assert {"DRV1_CMD", "DRV2_CMD", "CTRL_HEARTBEAT", "ESTOP"} <= set(emulator.message_names)
    filters = codec.receiver("DRV1").can_filters()
    expected = {codec.frame_id(n) for n in ("ESTOP", "DRV1_CMD", "CTRL_HEARTBEAT")}
    assert {f["can_id"] for f in filters} == expected
    with pytest.raises(ProtocolError):
        codec.receiver("NOPE")
    with pytest.raises(ProtocolError):
        codec.encoder("NOPE")


def test_cycle_times_from_the_dbc(codec: Codec) -> None:
    for name in codec.messages:
        ms = codec.database.get_message_by_name(name).cycle_time
        assert codec.cycle_time_s(name) == (None if ms is None else ms / 1000.0)
    assert codec.cycle_time_s("ENC_POS") == 0.001
    assert codec.encoder("CTRL_HEARTBEAT").cycle_time_s == 0.1


# ---------------------------------------------------------------- fuzz


def test_fuzz_only_protocol_errors(codec: Codec) -> None:
    rng = random.Random(20250101)
    rx = codec.receiver()
    known = [spec.frame_id for spec in codec.messages.values()]
    crc_byte = {spec.frame_id: spec.crc_byte for spec in codec.messages.values()}
    outcomes: dict[str, int] = {}
    n = 100_000
    for _ in range(n):
        frame_id = rng.choice(known) if rng.random() < 0.7 else rng.randrange(0x2000_0000)
        length = 8 if rng.random() < 0.7 else rng.randrange(65)
        data = bytearray(rng.randbytes(length))
        if frame_id in crc_byte and length == 8 and rng.random() < 0.5:
            data[crc_byte[frame_id]] = crc.e2e_crc(frame_id, data, crc_byte[frame_id])
        try:
            rx.decode(frame_id, bytes(data) if rng.random() < 0.5 else data)
            key = "ok"
        except ProtocolError as exc:
            key = type(exc).__name__
        outcomes[key] = outcomes.get(key, 0) + 1
    # Every path was exercised, and the counts agree with the receiver's.
    assert set(outcomes) == {
        "ok",
        "UnknownIdError",
        "DlcError",
        "CrcError",
        "StaleCounterError",
        "CounterJumpError",
        "SignalValueError",
    }, outcomes
    stats = rx.stats
    assert sum(outcomes.values()) == n
    assert stats.accepted == outcomes["ok"]
    assert stats.crc == outcomes["CrcError"]
    assert stats.dlc == outcomes["DlcError"]
    assert stats.stale == outcomes["StaleCounterError"]
    assert stats.counter_jump == outcomes["CounterJumpError"]
    assert stats.unknown_id == outcomes["UnknownIdError"]
    assert stats.value == outcomes["SignalValueError"]


# ---------------------------------------------------------------- bench tool


def test_bench_tool_writes_its_keys(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "tools" / "bench_codec.py"),
            "--json",
            str(out),
            "--iterations",
            "160",
            "--repeat",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(out.read_text())
    assert result["dadhil_cycle_us"] > 0
    assert result["cantools_cycle_us"] > 0
    assert "dadhil cycle" in proc.stdout


def test_reference_db_is_cantools(codec: Codec) -> None:
    assert isinstance(_reference_db(codec), cantools.database.can.Database)


def test_enum_name_shows_a_value_outside_the_table_as_its_number() -> None:
    assert enum_name(DriveState, int(DriveState.ARMED)) == "ARMED"
    assert enum_name(EstopReason, 99) == "99"
