"""The slcan adapter's pure protocol core, checked against python-can's own slcan codec.

The oracle: python-can's ``slcan`` interface on pyserial's ``loop://`` port
(what is written comes back), so its real reader and parser see the lines the
core writes, and the core sees the lines python-can's ``send`` writes.
"""

from __future__ import annotations

from collections.abc import Iterator

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dadhil.bus.slcan_adapter import (
    BELL,
    BITRATES,
    OK,
    Mode,
    SlcanProtocol,
    encode_frame,
    parse_frame,
)
from dadhil.errors import BusError

PYTHON_CAN_OPEN = b"C\rS8\r\rO\rO\r"  # what can.Bus(interface="slcan", bitrate=1000000) writes


def opened(**kwargs: object) -> SlcanProtocol:
    p = SlcanProtocol(**kwargs)  # type: ignore[arg-type]
    assert p.feed(b"O\r").out == OK
    return p


def msg(
    arbitration_id: int, data: bytes = b"", *, ext: bool = False, remote: bool = False, dlc=None
) -> can.Message:
    return can.Message(
        arbitration_id=arbitration_id,
        data=None if remote else data,
        is_extended_id=ext,
        is_remote_frame=remote,
        dlc=len(data) if dlc is None else dlc,
    )


def same_frame(a: can.Message, b: can.Message) -> bool:
    return (
        a.arbitration_id == b.arbitration_id
        and a.is_extended_id == b.is_extended_id
        and a.is_remote_frame == b.is_remote_frame
        and a.dlc == b.dlc
        and (a.is_remote_frame or bytes(a.data) == bytes(b.data))
    )


# --- commands ---------------------------------------------------------------


def test_python_cans_opening_sequence_is_answered_without_a_bell():
    p = SlcanProtocol()
    reply = p.feed(PYTHON_CAN_OPEN)
    assert reply.out == OK * 5  # C, S8, the empty line of the data bit rate, O, O
    assert p.mode is Mode.OPEN and p.bitrate == 1_000_000
    assert p.stats().errors == 0 and p.stats().lines == 5


@pytest.mark.parametrize(("digit", "rate"), sorted(BITRATES.items()))
def test_every_bitrate_command_sets_its_rate_while_closed(digit, rate):
    p = SlcanProtocol(default_bitrate=None)
    assert p.feed(f"S{digit}\r".encode()).out == OK
    assert p.bitrate == rate
    assert p.feed(b"O\r").out == OK


def test_bitrate_table_is_lawicels_s0_to_s8():
    assert [BITRATES[str(n)] for n in range(9)] == [
        10_000, 20_000, 50_000, 100_000, 125_000, 250_000, 500_000, 800_000, 1_000_000,
    ]  # fmt: skip


def test_bitrate_and_timestamp_commands_are_refused_while_open():
    p = opened()
    assert p.feed(b"S6\rs0014\rZ1\r").out == BELL * 3
    assert p.bitrate == 1_000_000 and not p.timestamps
    assert p.stats().errors == 3 and p.stats().malformed == 0  # refused, not malformed


def test_btr_command_sets_registers_and_opens():
    p = SlcanProtocol(default_bitrate=None)
    assert p.feed(b"s031c\rO\r").out == OK * 2
    assert p.btr == "031C" and p.bitrate is None and p.is_open


def test_strict_open_refuses_until_a_bitrate_is_set_as_lawicel():
    p = SlcanProtocol(default_bitrate=None)
    assert p.feed(b"O\r").out == BELL
    assert p.mode is Mode.CLOSED
    assert p.feed(b"S8\rO\r").out == OK * 2
    assert p.mode is Mode.OPEN


def test_default_open_uses_the_default_bitrate_as_canable():
    p = SlcanProtocol(default_bitrate=500_000)
    assert p.feed(b"O\r").out == OK
    assert p.bitrate == 500_000


def test_open_close_listen_transitions():
    p = SlcanProtocol()
    assert p.feed(b"C\r").out == OK  # closing a closed channel: CANable answers CR
    assert p.feed(b"L\r").out == OK and p.mode is Mode.LISTEN
    assert p.feed(b"O\r").out == BELL and p.mode is Mode.LISTEN  # no mode change while open
    assert p.feed(b"C\rO\r").out == OK * 2 and p.mode is Mode.OPEN
    assert p.feed(b"C\r").out == OK and p.mode is Mode.CLOSED


def test_version_serial_number_and_flags():
    p = SlcanProtocol(version="1013", serial_number="B777")
    assert p.feed(b"V\r").out == b"V1013\r"
    assert p.feed(b"N\r").out == b"NB777\r"
    assert p.feed(b"F\r").out == BELL  # status flags only while open, as LAWICEL
    p.feed(b"O\r")
    assert p.feed(b"F\r").out == b"F00\r"


@pytest.mark.parametrize("bad", ["101", "10134", "1.13", ""])
def test_version_strings_are_checked_up_front(bad):
    with pytest.raises(BusError, match="version"):
        SlcanProtocol(version=bad)


def test_empty_lines_are_answered_with_cr():
    p = SlcanProtocol()
    assert p.feed(b"\r\r\r").out == OK * 3
    assert p.stats().errors == 0


@pytest.mark.parametrize("end", [b"\r", b"\n", b"\r\n"])
def test_each_line_end_kind_ends_one_line(end):
    p = SlcanProtocol()
    assert p.feed(b"V" + end + b"N" + end).out == b"V1013\rNA123\r"
    assert p.stats().lines == 2  # CR-LF is one line end, not an empty line after


def test_lf_cr_is_two_line_ends():
    assert SlcanProtocol().feed(b"\n\r").out == OK * 2


def test_a_line_may_span_feeds_and_bytes():
    whole = opened().feed(b"t1232ABCD\rV\r")
    p = opened()
    pieces = [p.feed(bytes([b])) for b in b"t1232ABCD\rV\r"]
    assert b"".join(r.out for r in pieces) == whole.out == b"z\rV1013\r"
    frames = [f for r in pieces for f in r.frames]
    assert len(frames) == 1 and same_frame(frames[0], whole.frames[0])


MALFORMED = [
    b"t12",  # too short
    b"t1239",  # DLC 9
    b"t1232AA",  # data shorter than DLC
    b"t1231AABB",  # data longer than DLC
    b"t8000",  # standard ID above 0x7FF
    b"T200000000",  # extended ID above 0x1FFFFFFF
    b"tG230",  # not hex
    b"t1_230",  # int(.., 16) would take the underscore
    b"t+120",
    b"t 120",
    b"t1231+1",
    b"r1231AA",  # a remote frame has no data
    b"R1234567",  # short extended remote
    b"d1230",  # CAN FD: this is a classic adapter
    b"B123456780",
    b"X",
    b"S",
    b"SA",
    b"S10",
    b"s12",
    b"s12GZ",
    b"O1",
    b"C0",
    b"V1",
    b"N0",
    b"Z2",
    b"\x00\xff\x80",
    b"A" * 200,  # over-long line
]


@pytest.mark.parametrize("line", MALFORMED)
def test_malformed_lines_get_a_bell_and_are_counted(line):
    p = opened()
    reply = p.feed(line + b"\r")
    assert reply.out == BELL
    assert reply.frames == ()
    assert p.stats().malformed == 1 and p.stats().errors == 1
    # the adapter goes on as before
    assert p.feed(b"t1230\r").out == b"z\r"


def test_an_overlong_line_is_one_bell_whatever_its_length():
    p = opened()
    assert p.feed(b"t" * 10_000 + b"\rV\r").out == BELL + b"V1013\r"


# --- frames, host to bus ----------------------------------------------------


@pytest.mark.parametrize("dlc", range(9))
@pytest.mark.parametrize(
    ("letter", "ident", "ext", "remote", "ack"),
    [
        ("t", "7FF", False, False, b"z\r"),
        ("T", "1FFFFFFF", True, False, b"Z\r"),
        ("r", "000", False, True, b"z\r"),
        ("R", "00ABCDEF", True, True, b"Z\r"),
    ],
)
def test_host_frames_reach_the_bus_with_lawicel_acks(letter, ident, ext, remote, ack, dlc):
    data = bytes(range(0xA0, 0xA0 + dlc))
    line = f"{letter}{ident}{dlc}" + ("" if remote else data.hex().upper())
    p = opened()
    reply = p.feed(line.encode() + b"\r")
    assert reply.out == ack
    (frame,) = reply.frames
    assert frame.arbitration_id == int(ident, 16)
    assert frame.is_extended_id is ext and frame.is_remote_frame is remote
    assert frame.dlc == dlc
    assert bytes(frame.data) == (b"" if remote else data)
    assert p.stats().frames_to_bus == 1


def test_lower_case_hex_is_accepted():
    (frame,) = opened().feed(b"t7ff2abcd\r").frames
    assert frame.arbitration_id == 0x7FF and bytes(frame.data) == b"\xab\xcd"


def test_frames_are_refused_while_closed_or_listen_only():
    p = SlcanProtocol()
    assert p.feed(b"t1230\r") == p.feed(b"t1230\r")  # deterministic
    assert p.feed(b"t1230\r").out == BELL and p.stats().malformed == 0
    p.feed(b"L\r")
    reply = p.feed(b"t1230\r")
    assert reply.out == BELL and reply.frames == ()
    assert p.stats().frames_to_bus == 0


def test_frames_keep_their_order_within_one_feed():
    reply = opened().feed(b"".join(f"t{i:03X}1{i:02X}\r".encode() for i in range(50)))
    assert [f.arbitration_id for f in reply.frames] == list(range(50))
    assert reply.out == b"z\r" * 50


# --- frames, bus to host ----------------------------------------------------


def test_bus_frames_are_written_only_while_open():
    p = SlcanProtocol()
    frame = msg(0x123, b"\x01\x02")
    assert p.from_bus(frame) == b""
    p.feed(b"L\r")  # listen-only still receives
    assert p.from_bus(frame) == b"t1232" + b"0102\r"
    p.feed(b"C\r")
    assert p.from_bus(frame) == b""
    assert p.stats().frames_to_host == 1


@pytest.mark.parametrize(
    ("frame", "line"),
    [
        (msg(0x0, b""), b"t0000\r"),
        (msg(0x7FF, bytes(range(8))), b"t7FF80001020304050607\r"),
        (msg(0x1ABCDEF, b"\xff", ext=True), b"T01ABCDEF1FF\r"),
        (msg(0x12, remote=True, dlc=3), b"r0123\r"),
        (msg(0x1FFFFFFF, ext=True, remote=True, dlc=8), b"R1FFFFFFF8\r"),
    ],
)
def test_encode_frame_examples(frame, line):
    assert encode_frame(frame) == line


def test_fd_and_error_frames_are_skipped_and_counted():
    p = opened()
    fd = can.Message(arbitration_id=1, data=bytes(12), is_fd=True, is_extended_id=False)
    err = can.Message(arbitration_id=0x20000004, is_error_frame=True, data=bytes(8))
    assert p.from_bus(fd) == b"" and p.from_bus(err) == b""
    assert p.stats().bus_skipped == 2 and p.stats().frames_to_host == 0


def test_timestamps_are_the_frames_own_milliseconds_modulo_60000():
    p = SlcanProtocol()
    assert p.feed(b"Z1\rO\r").out == OK * 2
    frame = msg(0x123, b"\x55")
    frame.timestamp = 61.2345  # 61234 ms -> 1234 = 0x04D2
    assert p.from_bus(frame) == b"t123155" + b"04D2\r"


def test_parse_frame_alone():
    assert parse_frame(b"") is None
    assert parse_frame(b"x12345678") is None
    parsed = parse_frame(b"T000000010")
    assert parsed is not None and parsed.is_extended_id and parsed.dlc == 0


# --- python-can's own slcan codec as the oracle -----------------------------


@pytest.fixture(scope="module")
def loop_bus() -> Iterator[can.BusABC]:
    """python-can's slcan interface on pyserial's loop:// port: writes come back."""
    bus = can.Bus(interface="slcan", channel="loop://", sleep_after_open=0, timeout=0.01)
    yield bus
    bus.shutdown()


frames = st.builds(
    lambda ext, remote, ident, data, dlc: msg(
        ident if ext else ident & 0x7FF, data, ext=ext, remote=remote, dlc=dlc if remote else None
    ),
    st.booleans(),
    st.booleans(),
    st.integers(0, 0x1FFFFFFF),
    st.binary(max_size=8),
    st.integers(0, 8),
)


@settings(max_examples=300, deadline=None)
@given(frame=frames, stamps=st.booleans())
def test_lines_the_core_writes_parse_in_python_can_to_the_same_frame(loop_bus, frame, stamps):
    line = encode_frame(frame, timestamp=stamps)
    assert line is not None
    loop_bus.flush()
    loop_bus.serialPortOrig.write(line)
    parsed = loop_bus.recv(1.0)
    assert parsed is not None, "python-can parsed nothing, or this test checks nothing"
    assert same_frame(parsed, frame), (line, parsed)


@settings(max_examples=300, deadline=None)
@given(frame=frames)
def test_lines_python_can_writes_parse_in_the_core_to_the_same_frame(loop_bus, frame):
    loop_bus.flush()
    loop_bus.send(frame)
    written = loop_bus.serialPortOrig.read(64)
    assert written.endswith(b"\r"), written
    p = opened()
    reply = p.feed(written)
    assert len(reply.frames) == 1, (written, reply)
    assert same_frame(reply.frames[0], frame)
    assert reply.out == (b"Z\r" if frame.is_extended_id else b"z\r")


def test_the_oracle_rejects_a_wrong_line(loop_bus):
    """The oracle can tell frames apart (or the property tests check nothing)."""
    loop_bus.flush()
    loop_bus.serialPortOrig.write(b"t1231AA\r")
    parsed = loop_bus.recv(1.0)
    assert parsed is not None and not same_frame(parsed, msg(0x123, b"\xab"))


@settings(max_examples=500, deadline=None)
@given(st.lists(st.binary(max_size=40) | st.sampled_from([b"\r", b"\n", b"\r\n", b"O\r"])))
def test_any_bytes_get_one_answer_per_line_end_and_never_raise(chunks):
    p = SlcanProtocol()
    data = b"".join(chunks)
    out = b"".join(p.feed(c).out for c in chunks)
    line_ends = data.count(b"\r") + data.count(b"\n") - data.count(b"\r\n")
    assert out.count(b"\r") + out.count(BELL) == line_ends
    assert p.stats().lines == line_ends
