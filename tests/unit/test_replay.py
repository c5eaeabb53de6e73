"""``dadhil replay``'s schedule (pure: frames, offsets, passes) and its shell with a stub bus.

The schedule is built from ``(log_time_ns, message)`` lists as
:meth:`McapReader.frames` yields them, with explicit times; the frames' senders
come from the packaged DBC, the IDs from the codec (never typed here). The
shell (:func:`replay`) is driven with a stub bus at ``--speed max`` (no clock
involved) and at 1x with short offsets; the timing against a real bus is
checked in ``tests/integration/test_replay.py``.
"""

from __future__ import annotations

import argparse
import itertools
import struct
import threading
from pathlib import Path
from typing import Any

import can
import pytest

from dadhil.app.replay import (
    SPEED_MAX,
    ReplayError,
    Schedule,
    add_replay_command,
    build_schedule,
    parse_ids,
    parse_speed,
    read_frames,
    replay,
    senders_of,
)
from dadhil.bus.mcaplog import McapLogError, McapWriter, ns_from_timestamp
from dadhil.options import EXIT_USAGE, OneLineParser
from dadhil.protocol.codec import Codec

MS = 1_000_000
T0_NS = 1_765_000_000_123_456_789


@pytest.fixture(scope="module")
def codec() -> Codec:
    return Codec.load()


def frame(
    t_ns: int, arbitration_id: int, data: bytes = b"\0" * 8, channel: str = "bench0", **kw: Any
) -> tuple[int, can.Message]:
    return t_ns, can.Message(
        timestamp=t_ns / 1e9,
        arbitration_id=arbitration_id,
        is_extended_id=False,
        data=data,
        channel=channel,
        **kw,
    )


def periodic(n: int, ids: list[int], period_ns: int = MS, channel: str = "bench0") -> list[Any]:
    """``n`` frames, one per period, the IDs in turn; frame k carries k."""
    return [
        frame(T0_NS + k * period_ns, ids[k % len(ids)], struct.pack("<Q", k), channel)
        for k in range(n)
    ]


def payload_numbers(schedule: Schedule) -> list[int]:
    return [struct.unpack("<Q", bytes(m.data))[0] for m in schedule.messages]


# --------------------------------------------------------------------------- offsets and speed


def test_offsets_are_the_recorded_ones_from_the_first_frame() -> None:
    frames = [frame(T0_NS, 0x300), frame(T0_NS + MS, 0x301), frame(T0_NS + 2_500_123, 0x302)]
    schedule = build_schedule(frames)
    assert schedule.offsets_ns == (0, MS, 2_500_123)  # exact ns, no float round trip
    assert [m.arbitration_id for m in schedule.messages] == [0x300, 0x301, 0x302]
    assert schedule.channel == "bench0" and not schedule.loop and schedule.pass_ns == 0


def test_file_order_is_kept_even_where_the_timestamps_go_back() -> None:
    frames = [frame(T0_NS, 1), frame(T0_NS + 2 * MS, 2), frame(T0_NS + MS, 3)]
    schedule = build_schedule(frames)
    assert [m.arbitration_id for m in schedule.messages] == [1, 2, 3]
    assert schedule.offsets_ns == (0, 2 * MS, MS)


@pytest.mark.parametrize(("speed", "expected"), [(2.0, 500_000), (0.5, 2 * MS), (4.0, 250_000)])
def test_speed_divides_every_offset(speed: float, expected: int) -> None:
    schedule = build_schedule(periodic(5, [0x300]), speed=speed)
    assert schedule.offsets_ns == tuple(k * expected for k in range(5))


def test_speed_max_sends_without_waiting() -> None:
    schedule = build_schedule(periodic(5, [0x300]), speed=SPEED_MAX, loop=True)
    assert schedule.offsets_ns == (0,) * 5 and schedule.pass_ns == 0


@pytest.mark.parametrize("speed", [-1.0, 1e9, float("nan"), float("inf")])
def test_a_bad_speed_is_refused(speed: float) -> None:
    with pytest.raises(ReplayError, match="--speed"):
        build_schedule(periodic(3, [0x300]), speed=speed)


# --------------------------------------------------------------------------- loop


def test_loop_repeats_the_pass_one_median_interval_after_its_last_frame() -> None:
    # 1 ms spacing with one 5 ms hole: the median, not the mean, is the period.
    times = [0, 1, 2, 7, 8, 9]
    frames = [frame(T0_NS + t * MS, 0x300 + i) for i, t in enumerate(times)]
    schedule = build_schedule(frames, loop=True, speed=2.0)
    assert schedule.pass_ns == (9 + 1) * MS // 2
    events = list(itertools.islice(schedule.events(), 3 * len(frames)))
    offsets = [t for t, _ in events]
    one = [t * MS // 2 for t in times]
    assert offsets == one + [schedule.pass_ns + t for t in one] + [
        2 * schedule.pass_ns + t for t in one
    ]
    assert [m.arbitration_id for _, m in events] == [0x300 + i for i in range(6)] * 3


def test_without_loop_the_events_end_after_one_pass() -> None:
    schedule = build_schedule(periodic(4, [0x300]))
    assert len(list(schedule.events())) == 4


def test_loop_needs_two_instants() -> None:
    with pytest.raises(ReplayError, match=r"--loop.*one instant"):
        build_schedule([frame(T0_NS, 1), frame(T0_NS, 2)], loop=True)


# --------------------------------------------------------------------------- filters


def test_ids_keep_only_those_frames_at_their_recorded_offsets(codec: Codec) -> None:
    enc, cmd = codec.frame_id("ENC_POS"), codec.frame_id("DRV1_CMD")
    frames = periodic(9, [cmd, enc, 0x555])
    schedule = build_schedule(frames, ids={enc})
    assert payload_numbers(schedule) == [1, 4, 7]
    assert schedule.offsets_ns == (MS, 4 * MS, 7 * MS)  # from the file's first frame, not ENC's
    assert schedule.skipped.by_id == 6


def test_parse_ids_reads_hex_and_decimal() -> None:
    assert parse_ids("0x181, 385,0X7ff") == {0x181, 0x7FF}
    for bad in ("zz", "0x", "-1", "0x20000000", ""):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_ids(bad)


def test_an_id_not_in_the_file_is_an_error_naming_it() -> None:
    with pytest.raises(ReplayError, match=r"--ids 0x999: no such frame.*IDs there: 0x300"):
        build_schedule(periodic(3, [0x300]), ids={0x300, 0x999})


def test_exclude_node_leaves_out_what_that_node_sends(codec: Codec) -> None:
    fid = codec.frame_id
    estop = fid("ESTOP")
    source = {v: k for k, v in (codec.message("ESTOP").signals["Source"].choices or {}).items()}
    frames = [
        frame(T0_NS + 0 * MS, fid("DRV1_CMD")),  # CTRL
        frame(T0_NS + 1 * MS, fid("ENC_POS")),  # ENC
        frame(T0_NS + 2 * MS, fid("DRV2_CMD")),  # CTRL
        frame(T0_NS + 3 * MS, fid("DRV1_STATUS")),  # DRV1
        frame(T0_NS + 4 * MS, fid("CTRL_HEARTBEAT")),  # CTRL
        frame(T0_NS + 5 * MS, estop, bytes([source["CTRL"]]) + b"\0" * 7),
        frame(T0_NS + 6 * MS, estop, bytes([source["DRV2"]]) + b"\0" * 7),
        frame(T0_NS + 7 * MS, estop, bytes([source["EXTERNAL"]]) + b"\0" * 7),
        frame(T0_NS + 8 * MS, 0x555),  # not in the DBC: nobody's
    ]
    schedule = build_schedule(frames, exclude_nodes=["CTRL"], codec=codec)
    assert schedule.offsets_ns == tuple(t * MS for t in (1, 3, 6, 7, 8))
    assert schedule.skipped.by_node == 4
    both = build_schedule(frames, exclude_nodes=["CTRL", "ENC", "DRV1", "DRV2"], codec=codec)
    assert both.offsets_ns == (7 * MS, 8 * MS)  # EXTERNAL and the unknown ID stay


def test_senders_of_a_source_message_follow_its_source_signal(codec: Codec) -> None:
    spec = codec.message("ESTOP")
    names = spec.signals["Source"].choices or {}
    assert len(spec.senders) > 1  # or this test checks nothing
    for raw, name in names.items():
        expected = {name} if name in spec.senders else set()
        assert senders_of(spec, bytes([raw]) + b"\0" * 7) == expected
    assert senders_of(spec, b"") == frozenset()
    assert senders_of(codec.message("ENC_POS"), b"\0" * 8) == {"ENC"}


def test_an_unknown_node_is_an_error_listing_the_nodes(codec: Codec) -> None:
    with pytest.raises(ReplayError, match=r"--exclude-node EMU: not a node.*nodes: CTRL"):
        build_schedule(periodic(3, [0x300]), exclude_nodes=["EMU"], codec=codec)


def test_nothing_left_after_the_filters_is_an_error(codec: Codec) -> None:
    frames = periodic(4, [codec.frame_id("DRV1_CMD")])
    with pytest.raises(ReplayError, match=r"no frame .* left after the filters"):
        build_schedule(frames, exclude_nodes=["CTRL"], codec=codec)


def test_error_frames_are_not_sent() -> None:
    frames = [frame(T0_NS, 0x300), frame(T0_NS + MS, 0, b"", is_error_frame=True)]
    frames.append(frame(T0_NS + 2 * MS, 0x301))
    schedule = build_schedule(frames)
    assert [m.arbitration_id for m in schedule.messages] == [0x300, 0x301]
    assert schedule.offsets_ns == (0, 2 * MS) and schedule.skipped.error_frames == 1


# --------------------------------------------------------------------------- channels


def two_channels() -> list[tuple[int, can.Message]]:
    a = periodic(6, [0x300], channel="bench0")
    b = periodic(6, [0x400], channel="bench1")
    return sorted(a + b, key=lambda f: f[0])


def test_a_file_of_several_channels_needs_source_channel() -> None:
    with pytest.raises(ReplayError, match=r"2 channels \('bench0', 'bench1'\).*--source-channel"):
        build_schedule(two_channels())


def test_source_channel_picks_one() -> None:
    schedule = build_schedule(two_channels(), source_channel="bench1")
    assert {m.arbitration_id for m in schedule.messages} == {0x400}
    assert len(schedule) == 6 and schedule.skipped.other_channels == 6


def test_an_unknown_source_channel_is_an_error_listing_them() -> None:
    with pytest.raises(ReplayError, match=r"--source-channel 'can9'.*'bench0', 'bench1'"):
        build_schedule(two_channels(), source_channel="can9")


def test_no_frames_is_an_error() -> None:
    with pytest.raises(ReplayError, match=r"x\.mcap: no CAN frames"):
        build_schedule([], name="x.mcap")


# --------------------------------------------------------------------------- options


def test_parse_speed() -> None:
    assert parse_speed("max") == SPEED_MAX and parse_speed("0") == SPEED_MAX
    assert parse_speed("2.5") == 2.5
    for bad in ("-1", "nan", "inf", "fast", "1e9"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_speed(bad)


def parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="dadhil")
    add_replay_command(p.add_subparsers(dest="command", parser_class=OneLineParser))
    return p


def test_the_command_line_options() -> None:
    args = parser().parse_args(
        ["replay", "a.mcap", "-i", "unixcan", "-c", "b0", "--speed", "max", "--loop",
         "--ids", "0x181", "--ids", "0x101,0x102", "--exclude-node", "CTRL", "DRV1"]
    )  # fmt: skip
    assert args.file == "a.mcap" and args.speed == SPEED_MAX and args.loop
    assert args.ids == [{0x181}, {0x101, 0x102}] and args.exclude_node == ["CTRL", "DRV1"]


def test_a_bad_option_value_is_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        parser().parse_args(["replay", "a.mcap", "-i", "unixcan", "-c", "b0", "--ids", "0xZZ"])
    assert exit_.value.code == EXIT_USAGE
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error: argument --ids: '0xZZ'" in err


# --------------------------------------------------------------------------- reading the file


def test_read_frames_gives_the_exact_nanoseconds(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    writer = McapWriter(str(path), decode=False)
    written = periodic(20, [0x300, 0x301])
    for _, msg in written:
        writer.on_message_received(msg)
    writer.stop()
    frames = read_frames(path)
    # The file's integer ns of each python-can float timestamp, not a float read back.
    assert [t for t, _ in frames] == [ns_from_timestamp(m.timestamp) for _, m in written]
    assert [bytes(m.data) for _, m in frames] == [struct.pack("<Q", k) for k in range(20)]


def test_read_frames_refuses_a_truncated_file(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    writer = McapWriter(str(path), decode=False)
    for _, msg in periodic(200, [0x300]):
        writer.on_message_received(msg)
    writer.stop()
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(McapLogError, match=r"incomplete MCAP file.*dadhil log recover"):
        read_frames(path)


@pytest.mark.parametrize(
    ("content", "reason"),
    [(None, "cannot read"), (b"", "empty file"), (b"garbage, not MCAP", "not an MCAP file")],
)
def test_read_frames_refuses_what_is_no_mcap_file(
    tmp_path: Path, content: bytes | None, reason: str
) -> None:
    path = tmp_path / "x.mcap"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(McapLogError, match=reason):
        read_frames(path)


# --------------------------------------------------------------------------- the shell, stub bus


class StubBus(can.BusABC):
    """Keeps what is sent; ``on_send`` runs after each frame (stop, fail)."""

    def __init__(self, on_send: Any = None) -> None:
        super().__init__(channel="stub")
        self.sent: list[can.Message] = []
        self.on_send = on_send

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.on_send is not None:
            self.on_send(self)
        self.sent.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[None, bool]:
        return None, False


def test_replay_sends_the_schedule_in_order() -> None:
    schedule = build_schedule(periodic(50, [0x300, 0x301]), speed=SPEED_MAX)
    bus = StubBus()
    report = replay(bus, schedule)
    assert [m.arbitration_id for m in bus.sent] == [0x300, 0x301] * 25
    assert report.frames_sent == 50 and report.passes == 1
    assert report.timing_error_us == {} and len(report.errors_s) == 0  # max: no timing figures


def test_replay_at_1x_keeps_the_offsets() -> None:
    schedule = build_schedule(periodic(20, [0x300], period_ns=2 * MS))
    report = replay(StubBus(), schedule)
    assert report.frames_sent == 20 and len(report.errors_s) == 20
    assert report.duration_s >= 19 * 0.002
    p50 = report.timing_error_us["p50_us"]
    assert p50 is not None and 0 <= p50 < 1000  # a median: a stall of the host is tolerated


def test_a_stop_ends_the_loop_between_two_frames_and_the_report_tells() -> None:
    schedule = build_schedule(periodic(10, [0x300]), speed=SPEED_MAX, loop=True)
    stop = threading.Event()

    def stop_after_25(bus: StubBus) -> None:
        if len(bus.sent) == 24:
            stop.set()

    report = replay(StubBus(stop_after_25), schedule, stop=stop)
    assert report.frames_sent == 25 and report.passes == 2


def test_a_stop_while_waiting_for_a_far_frame_ends_at_once() -> None:
    frames = [frame(T0_NS, 0x300), frame(T0_NS + 3600 * 10**9, 0x301)]  # an hour later
    stop = threading.Event()

    def stop_soon_after_the_first(bus: StubBus) -> None:  # not before it: a slow host
        if not bus.sent:
            threading.Timer(0.1, stop.set).start()

    report = replay(StubBus(stop_soon_after_the_first), build_schedule(frames), stop=stop)
    assert report.frames_sent == 1 and report.duration_s < 5


def test_a_failed_send_ends_the_replay_with_what_was_sent() -> None:
    def fail_third(bus: StubBus) -> None:
        if len(bus.sent) == 2:
            raise can.CanOperationError("peer gone")

    report = replay(StubBus(fail_third), build_schedule(periodic(10, [0x300]), speed=SPEED_MAX))
    assert report.frames_sent == 2 and report.failure == "peer gone"
    assert report.to_dict()["failure"] == "peer gone"
