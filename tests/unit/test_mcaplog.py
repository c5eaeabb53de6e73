"""The ``.mcap`` bus log: written by McapWriter, checked with independent readers.

Every channel is decoded here by the ``mcap`` package's reader with
``mcap-ros2-support`` (CDR) and ``json``, and the decoded signals are compared
with cantools' decoding of the raw frame, never with dadhil's own decoder.
Our reader (:class:`McapReader`, what ``can.LogReader`` returns) is then checked
against what was written, frame by frame.
"""

from __future__ import annotations

import argparse
import io
import json
import logging
import math
import shutil
import struct
import tempfile
import threading
import time
from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path
from typing import Any

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Message
from mcap_ros2.decoder import DecoderFactory

from dadhil.app import logtool
from dadhil.bus import mcaplog
from dadhil.bus.mcaplog import McapLogError, McapReader, McapWriter
from dadhil.errors import ConfigError, DadhilError
from dadhil.options import EXIT_USAGE, OneLineParser
from dadhil.protocol.codec import Codec
from dadhil.protocol.dbc import default_dbc_path

T0 = 1_765_000_000.123456  # an epoch time of today's magnitude


@pytest.fixture(scope="module")
def codec() -> Codec:
    return Codec.load()


def bus_frames(codec: Codec, n: int, t0: float = T0, channel: str = "bench0") -> list[can.Message]:
    """``n`` valid frames of the dadhil bus (ENC_POS and the two commands), 1 kHz."""
    enc = {name: codec.encoder(name) for name in ("ENC_POS", "DRV1_CMD", "DRV2_CMD")}
    out = []
    for k in range(n):
        name = ("ENC_POS", "DRV1_CMD", "DRV2_CMD")[k % 3]
        values: tuple[Any, ...] = (
            (k * 7 - 500, 0.001 * (k % 100) - 0.05, k % 2) if name == "ENC_POS" else (k * 1e-4, 1)
        )
        e = enc[name]
        out.append(
            can.Message(
                timestamp=t0 + k * 1e-3 / 3,
                arbitration_id=e.frame_id,
                is_extended_id=False,
                data=e.pack(*values),
                channel=channel,
            )
        )
    return out


def odd_frames() -> list[can.Message]:
    """Every kind of frame python-can has, on three kinds of channel."""
    return [
        can.Message(timestamp=T0, arbitration_id=0x7FF, is_extended_id=False, data=b"", channel=0),
        can.Message(timestamp=T0 + 1, arbitration_id=0x1FFFFFFF, data=b"\x01\x02", channel="a b"),
        can.Message(timestamp=T0 + 2, arbitration_id=0x123, is_extended_id=False,
                    is_remote_frame=True, dlc=5, channel="bench0"),
        can.Message(timestamp=T0 + 3, arbitration_id=0x20000004, is_error_frame=True,
                    data=bytes(range(8)), channel="bench0"),
        can.Message(timestamp=T0 + 4, arbitration_id=0x100, is_extended_id=False, data=b"\xff" * 8,
                    channel="bench0", is_rx=False),
        can.Message(timestamp=T0 + 5, arbitration_id=0x456, is_extended_id=False, is_fd=True,
                    data=bytes(range(64)), channel="bench0", bitrate_switch=True),
        can.Message(timestamp=T0 + 6, arbitration_id=0x18DAF110, is_fd=True, data=bytes(12),
                    channel="bench0", error_state_indicator=True, is_rx=False),
        can.Message(timestamp=T0 + 7, arbitration_id=0x10, is_extended_id=False, is_fd=True,
                    data=b"", channel=None),
        can.Message(timestamp=2.5, arbitration_id=0x11, is_extended_id=False, data=b"\x05",
                    channel=None),  # a monotonic-clock time
    ]  # fmt: skip


def write(path: Path, frames: list[can.Message], **kwargs: Any) -> None:
    with can.Logger(str(path), **kwargs) as writer:
        assert isinstance(writer, McapWriter)
        for msg in frames:
            writer(msg)


def independent(path: Path) -> Iterator[tuple[str, Any, Any]]:
    """``(topic, decoded, mcap message)`` in file order, decoded without dadhil."""
    factory = DecoderFactory()
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.message_encoding == "cdr":
                assert schema is not None and schema.encoding == "ros2msg"
                decode = factory.decoder_for(channel.message_encoding, schema)
                assert decode is not None
                yield channel.topic, decode(message.data), message
            else:
                assert channel.message_encoding == "json"
                assert schema is not None and schema.encoding == "jsonschema"
                yield channel.topic, json.loads(message.data), message


def exact_ns(t: float) -> int:
    return round(Fraction(t) * 10**9)


# --------------------------------------------------------------------------- time


@settings(max_examples=500, deadline=None)
@given(st.floats(min_value=0, max_value=2**31 - 1, allow_nan=False, allow_infinity=False))
def test_nanoseconds_are_exact(t: float) -> None:
    ns = mcaplog.ns_from_timestamp(t)
    assert abs(Fraction(ns) - Fraction(t) * 10**9) <= Fraction(1, 2)
    if t >= 2**23:  # float spacing above 1 ns: the float comes back exactly
        assert mcaplog.timestamp_from_ns(ns) == t


def test_the_product_would_not_be_exact() -> None:
    """Why ns_from_timestamp exists: t * 1e9 is off by more than 100 ns at epoch times."""
    worst = max(abs(round(t * 1e9) - exact_ns(t)) for t in (T0 + k * 1.37e-4 for k in range(2000)))
    assert worst > 50
    assert all(
        mcaplog.ns_from_timestamp(t) == exact_ns(t) for t in (T0 + k * 1.37e-4 for k in range(2000))
    )


# --------------------------------------------------------------------------- round trip


def test_frames_round_trip_through_python_can(tmp_path: Path, codec: Codec) -> None:
    frames = [*bus_frames(codec, 300), *odd_frames()]
    path = tmp_path / "x.mcap"
    write(path, frames)
    with can.LogReader(str(path)) as reader:
        assert isinstance(reader, McapReader)
        back = list(reader.frames())
    assert len(back) == len(frames)  # every frame, none added
    for (ns, got), sent in zip(back, frames, strict=True):
        assert ns == exact_ns(sent.timestamp)
        assert got.timestamp == sent.timestamp or abs(got.timestamp - sent.timestamp) < 1e-9
        for attr in (
            "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "dlc",
            "is_fd", "bitrate_switch", "error_state_indicator", "channel", "is_rx",
        ):  # fmt: skip
            assert getattr(got, attr) == getattr(sent, attr), (attr, sent)
        assert bytes(got.data) == bytes(sent.data)
    assert [m.timestamp for _, m in back[:300]] == [m.timestamp for m in frames[:300]]  # ns-exact


@st.composite
def any_frame(draw: st.DrawFn) -> can.Message:
    fd, ext = draw(st.booleans()), draw(st.booleans())
    remote = draw(st.booleans()) and not fd
    n = draw(st.sampled_from([0, 1, 8, 12, 64] if fd else [0, 1, 5, 8]))
    return can.Message(
        timestamp=draw(st.floats(min_value=2**23, max_value=2**31 - 1)),
        arbitration_id=draw(st.integers(0, 0x1FFFFFFF if ext else 0x7FF)),
        is_extended_id=ext,
        is_remote_frame=remote,
        is_error_frame=draw(st.booleans()),
        is_fd=fd,
        bitrate_switch=fd and draw(st.booleans()),
        error_state_indicator=fd and draw(st.booleans()),
        is_rx=draw(st.booleans()),
        dlc=n,
        data=b"" if remote else draw(st.binary(min_size=n, max_size=n)),
        channel=draw(st.sampled_from(["bench0", "vcan0", 1, None])),
    )


@settings(max_examples=60, deadline=None)
@given(st.lists(any_frame(), max_size=40))
def test_any_frame_round_trips(frames: list[can.Message]) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "x.mcap"
        write(path, frames, decode=False)
        back = list(can.LogReader(str(path)))
    assert len(back) == len(frames)
    for got, sent in zip(back, frames, strict=True):
        assert got.equals(sent, timestamp_delta=None)
        assert got.timestamp == sent.timestamp
        assert (got.is_rx, got.bitrate_switch, got.error_state_indicator) == (
            sent.is_rx,
            sent.bitrate_switch,
            sent.error_state_indicator,
        )


# --------------------------------------------------------------------------- independent readers


def test_raw_frames_decode_without_dadhil(tmp_path: Path, codec: Codec) -> None:
    frames = [*bus_frames(codec, 30), *odd_frames()]
    path = tmp_path / "x.mcap"
    write(path, frames)
    raw = [(t, d, m) for t, d, m in independent(path) if t.endswith("frames")]
    assert len(raw) == len(frames)
    for (topic, decoded, message), sent in zip(raw, frames, strict=True):
        ns = exact_ns(sent.timestamp)
        assert message.log_time == message.publish_time == ns
        assert (decoded.header.stamp.sec, decoded.header.stamp.nanosec) == divmod(ns, 10**9)
        words = decoded.header.frame_id.split()
        assert ("tx" in words) == (not sent.is_rx)
        assert ("brs" in words) == sent.bitrate_switch
        assert ("esi" in words) == sent.error_state_indicator
        assert decoded.id == sent.arbitration_id
        assert decoded.is_extended == sent.is_extended_id
        assert decoded.is_error == sent.is_error_frame
        segment = mcaplog.topic_segment(sent.channel)
        assert message.data[:4] == b"\x00\x01\x00\x00"  # CDR, little-endian
        if sent.is_fd:
            assert topic == f"/can/{segment}/fd_frames"
            assert decoded.len == sent.dlc == len(sent.data)
            assert bytes(decoded.data) == bytes(sent.data)
        else:
            assert topic == f"/can/{segment}/frames"
            assert decoded.is_rtr == sent.is_remote_frame
            assert decoded.dlc == sent.dlc
            assert bytes(decoded.data) == bytes(sent.data).ljust(8, b"\x00")
    assert {t for t, _, _ in raw} >= {"/can/a_b/frames", "/can/0/frames", "/can/none/fd_frames"}


def test_decoded_signals_match_cantools(tmp_path: Path, codec: Codec) -> None:
    frames = bus_frames(codec, 60)
    path = tmp_path / "x.mcap"
    write(path, frames)
    db = cantools.database.load_file(str(default_dbc_path()))
    decoded = [(t, d, m) for t, d, m in independent(path) if not t.endswith("frames")]
    assert len(decoded) == len(frames)  # one record per known frame
    for (topic, record, message), sent in zip(decoded, frames, strict=True):
        oracle = db.decode_message(sent.arbitration_id, sent.data, decode_choices=False)
        name = db.get_message_by_frame_id(sent.arbitration_id).name
        assert topic == f"/can/bench0/{name}"
        assert message.log_time == exact_ns(sent.timestamp)
        assert record["e2e"] == "ok"
        assert "e2e_detail" not in record
        assert record.pop("e2e") == "ok"
        assert record == pytest.approx({k: v for k, v in oracle.items() if k != "CRC"}, abs=1e-12)


def test_json_schemas_describe_the_records(tmp_path: Path, codec: Codec) -> None:
    path = tmp_path / "x.mcap"
    write(path, bus_frames(codec, 3))
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    by_topic = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    schema = json.loads(by_topic["/can/bench0/ENC_POS"].data)
    assert schema["type"] == "object" and schema["required"] == ["e2e"]
    props = schema["properties"]
    assert props["e2e"]["enum"] == list(mcaplog.E2E_REASONS)
    assert props["Position"]["type"] == "integer"
    assert props["Velocity"]["type"] == "number" and "rad/s" in props["Velocity"]["description"]
    assert "0=OK" in props["Status"]["description"]
    frame = by_topic["/can/bench0/frames"]
    assert frame.name == "can_msgs/msg/Frame" and frame.encoding == "ros2msg"
    text = frame.data.decode()
    assert text.count("=" * 80 + "\nMSG: ") == 2
    assert "MSG: std_msgs/Header\n" in text and "MSG: builtin_interfaces/Time\n" in text
    assert "\n" + "=" * 81 not in text  # exactly 80


def test_rejected_frames_keep_their_bytes_and_say_why(tmp_path: Path, codec: Codec) -> None:
    enc = codec.encoder("ENC_POS")
    good = enc.pack(1, 0.0, 0)
    bad_crc = bytearray(enc.pack(2, 0.0, 0))
    bad_crc[7] ^= 0xFF
    frames = [
        can.Message(timestamp=T0 + k * 1e-3, arbitration_id=enc.frame_id, is_extended_id=False,
                    data=data, channel="bench0")
        for k, data in enumerate([good, bytes(bad_crc), good, good[:4]])
    ]  # fmt: skip
    path = tmp_path / "x.mcap"
    write(path, frames)
    raw = [d for t, d, _ in independent(path) if t == "/can/bench0/frames"]
    assert [bytes(d.data)[: d.dlc] for d in raw] == [bytes(m.data) for m in frames]
    records = [d for t, d, _ in independent(path) if t == "/can/bench0/ENC_POS"]
    assert [r["e2e"] for r in records] == ["ok", "crc", "stale", "dlc"]
    assert "CRC" in records[1]["e2e_detail"] and "Position" not in records[1]
    assert records[2]["Counter"] == 0 and "repeated" in records[2]["e2e_detail"]
    assert "Counter" not in records[3]


def test_json_metadata_and_attachments(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    with McapWriter(path, dbc=default_dbc_path()) as w:
        w.write_json("/dadhil/controller", "dadhil.Controller", {"type": "object"}, {"u": 0.5}, 7)
        w.write_json("/dadhil/controller", "dadhil.Controller", {"type": "object"}, {"u": 1}, 8)
        w.write_metadata("scenario", {"name": "paper", "git": "abc123"})
        w.attach("paper.toml", "application/toml", b"name = 'paper'\n")
        with pytest.raises(McapLogError, match="not JSON"):
            w.write_json("/dadhil/controller", "dadhil.Controller", {}, {"u": math.nan}, 9)
        with pytest.raises(McapLogError, match="registered with schema"):
            w.write_json("/dadhil/controller", "other", {}, {"u": 1}, 9)
        with pytest.raises(McapLogError, match="must be str"):
            w.write_metadata("bad", {"n": 1})  # type: ignore[dict-item]
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name: a for a in reader.iter_attachments()}
    assert metadata["scenario"] == {"name": "paper", "git": "abc123"}
    assert metadata["recorder"]["python-can"] == can.__version__
    assert metadata["recorder"]["decode"] == "true"
    assert attachments["paper.toml"].data == b"name = 'paper'\n"
    assert attachments["dadhil.dbc"].data == default_dbc_path().read_bytes()
    assert [(d, m.log_time) for t, d, m in independent(path)] == [({"u": 0.5}, 7), ({"u": 1}, 8)]


def test_summary_indexes_and_crcs(tmp_path: Path, codec: Codec) -> None:
    frames = bus_frames(codec, 3000)
    path = tmp_path / "x.mcap"
    write(path, frames, chunk_size=16 * 1024, flush_interval_s=0, message_index=True)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    stats = summary.statistics
    assert stats.message_count == 2 * len(frames)  # raw + decoded
    assert stats.chunk_count == len(summary.chunk_indexes) > 5  # the size limit cut chunks
    assert stats.message_start_time == exact_ns(frames[0].timestamp)
    assert stats.message_end_time == exact_ns(frames[-1].timestamp)
    counts = {summary.channels[c].topic: n for c, n in stats.channel_message_counts.items()}
    assert counts["/can/bench0/frames"] == len(frames)
    for index in summary.chunk_indexes:
        assert index.message_index_offsets and index.compression == "zstd"
    with open(path, "rb") as f:  # chunk CRCs and the data section CRC
        assert sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages()) == (
            2 * len(frames)
        )


def test_message_index_off_and_lz4(tmp_path: Path, codec: Codec) -> None:
    frames = bus_frames(codec, 100)
    path = tmp_path / "x.mcap"
    write(path, frames, message_index=False, compression="lz4", decode=False)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert all(
        not c.message_index_offsets and c.compression == "lz4" for c in summary.chunk_indexes
    )
    assert len([1 for _ in independent(path)]) == len(frames)


def test_by_default_no_message_index_and_a_topic_query_still_finds_its_messages(
    tmp_path: Path, codec: Codec
) -> None:
    """The default writes chunk indexes without message indexes (half the file); the
    ``mcap`` reader then reads the chunks to answer a topic query."""
    frames = bus_frames(codec, 3000)
    path = tmp_path / "x.mcap"
    write(path, frames, chunk_size=16 * 1024, flush_interval_s=0)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and len(summary.chunk_indexes) > 3
        assert not any(c.message_index_offsets for c in summary.chunk_indexes)
        enc = [m for _, _, m in reader.iter_messages(topics=["/can/bench0/ENC_POS"])]
    want = [m for m in frames if m.arbitration_id == codec.frame_id("ENC_POS")]
    assert len(want) > 100  # or this test checks nothing
    assert len(enc) == len(want)
    assert [m.log_time for m in enc] == [exact_ns(m.timestamp) for m in want]


# --------------------------------------------------------------------------- crash safety


def test_a_chunk_reaches_the_file_within_the_interval(tmp_path: Path, codec: Codec) -> None:
    """What kill -9 would find: the bytes in the file while the writer is still open."""
    path = tmp_path / "x.mcap"
    frames = bus_frames(codec, 50)
    w = McapWriter(path, decode=False)
    try:
        for msg in frames:
            w(msg)
        t0 = time.monotonic()
        seen, stall, last = 0, 0.0, t0
        while time.monotonic() - t0 < 2.0:
            time.sleep(0.002)
            now = time.monotonic()
            stall, last = max(stall, now - last - 0.002), now
            copy = tmp_path / "copy.mcap"
            shutil.copyfile(path, copy)
            with open(copy, "rb") as f:
                records = list(mcaplog.scan(f, "copy"))  # the header is on disk at once
            seen = sum(1 for r in records if isinstance(r, Message))
            if seen == len(frames):
                break
        waited = time.monotonic() - t0
    finally:
        w.stop()
    assert seen == len(frames)
    # The timer's interval is 50 ms; a host stall seen by this loop delays it as much.
    assert waited <= 0.1 + stall, f"frames reached the file after {waited:.3f} s"


def test_the_reader_reads_a_cut_file_to_its_last_chunk(
    tmp_path: Path, codec: Codec, caplog: pytest.LogCaptureFixture
) -> None:
    # Whatever an earlier in-process CLI run set the bus loggers to (dadhil's own
    # command line keeps them at ERROR).
    caplog.set_level(logging.WARNING, logger="dadhil.bus.mcaplog")
    path = tmp_path / "x.mcap"
    frames = bus_frames(codec, 2000)
    write(path, frames, chunk_size=8 * 1024, flush_interval_s=0, decode=False, message_index=True)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    third = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[2]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: third.chunk_start_offset + third.chunk_length // 2])
    back = list(can.LogReader(str(cut)))
    # one channel: each chunk's message index is one record of 15 + 16 n bytes
    first_two = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[:2]
    kept = sum((c.message_index_length - 15) // 16 for c in first_two)
    assert 0 < kept == len(back) < len(frames)
    assert [m.data for m in back] == [m.data for m in frames[:kept]]
    assert "cut" in caplog.text and "complete chunks" in caplog.text


def test_scan_refuses_what_is_not_mcap(tmp_path: Path) -> None:
    cases = {
        b"": "empty file",
        b"hello world, not mcap": "not an MCAP file",
        mcaplog.MAGIC[:5]: "truncated",
        mcaplog.MAGIC + b"\x01\x10": "truncated before the end of its header",
        mcaplog.MAGIC + b"\x05" + struct.pack("<Q", 0): "no Header record",
    }
    for data, words in cases.items():
        with pytest.raises(McapLogError, match=words):
            mcaplog.scan(io.BytesIO(data), "f")


# --------------------------------------------------------------------------- refused input


def test_bad_options_are_one_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    for kwargs, words in [
        ({"decod": False}, "unknown option"),
        ({"append": True}, "cannot append"),
        ({"compression": "gzip"}, "compression"),
        ({"compression_level": 0}, "compression_level"),
        ({"chunk_size": 10}, "chunk_size"),
        ({"flush_interval_s": -1}, "flush_interval_s"),
        ({"decode": "yes"}, "decode"),
    ]:
        with pytest.raises(McapLogError, match=words) as info:
            can.Logger(str(path), **kwargs)
        assert isinstance(info.value, DadhilError) and isinstance(info.value, ValueError)
    with pytest.raises(ConfigError, match="cannot read CAN database"):
        can.Logger(str(path), dbc=str(tmp_path / "missing.dbc"))
    assert not path.exists()  # nothing is written before the options are checked


def test_impossible_frames_are_refused(tmp_path: Path) -> None:
    with McapWriter(tmp_path / "x.mcap") as w:
        for msg, words in [
            (can.Message(timestamp=T0, data=bytes(9), check=False), "9 data bytes"),
            (can.Message(timestamp=-1.0, data=b""), "outside 1970"),
            (can.Message(timestamp=math.nan, data=b""), "outside 1970"),
            (can.Message(timestamp=2.0**31, data=b""), "outside 1970"),
        ]:
            with pytest.raises(McapLogError, match=words):
                w(msg)
    w.stop()  # idempotent
    with pytest.raises(McapLogError, match="stopped"):
        w(can.Message(timestamp=T0))


def test_frames_from_several_threads(tmp_path: Path, codec: Codec) -> None:
    """A can.Notifier on two buses calls the writer from two threads."""
    path = tmp_path / "x.mcap"
    a, b = bus_frames(codec, 3000, channel="a"), bus_frames(codec, 3000, channel="b")
    with McapWriter(path, flush_interval_s=0.001) as w:
        threads = [threading.Thread(target=lambda fs=fs: [w(m) for m in fs]) for fs in (a, b)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    back = list(can.LogReader(str(path)))
    assert [m.data for m in back if m.channel == "a"] == [m.data for m in a]
    assert [m.data for m in back if m.channel == "b"] == [m.data for m in b]
    records = [d for t, d, _ in independent(path) if t.startswith("/can/a/") and "frames" not in t]
    assert all(r["e2e"] == "ok" for r in records) and len(records) == len(a)


# --------------------------------------------------------------------------- the log commands


def harness(argv: list[str]) -> int:
    """``dadhil`` as cli.py wires it: OneLineParser sub-commands, DadhilError -> one line, 2."""
    parser = OneLineParser(prog="dadhil")
    logtool.add_log_commands(
        parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    )
    args: argparse.Namespace = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except DadhilError as exc:
        print(f"dadhil: error: {exc}")
        return EXIT_USAGE


def test_log_commands_wired_like_cli(
    tmp_path: Path, codec: Codec, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "x.mcap"
    write(path, bus_frames(codec, 30))
    assert harness(["log", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "/can/bench0/frames" in out and "can_msgs/msg/Frame (ros2msg, cdr)" in out
    assert "messages: 60 on 4 channels" in out and "recorder:" in out and "dadhil.dbc" in out
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:-100])
    assert harness(["log", "info", str(cut)]) == EXIT_USAGE
    assert capsys.readouterr().out.count("\n") == 1
    assert harness(["log", "recover", str(cut), str(tmp_path / "r.mcap")]) == 0
    assert "kept 60 messages" in capsys.readouterr().out
    with pytest.raises(SystemExit) as info:
        harness(["log"])
    assert info.value.code == EXIT_USAGE
