"""The live view (:mod:`dadhil.node.live`) seen by a Foxglove WebSocket client.

A :class:`FoxgloveSink` on a free port of 127.0.0.1 is fed from a thread as
the recorder feeds it (batches every 20 ms); a client of our own (the
``websockets`` package, speaking the Foxglove WebSocket protocol) reads the
advertised channels, subscribes and decodes what arrives: the frames with
``mcap_ros2``'s CDR decoder and the schema text the server advertised, not
with dadhil's code. :func:`~dadhil.bus.mcaplog.frame_cdr_packer` is checked
against the MCAP record packer and the same decoder. Every await has a
timeout; a host where the SDK cannot bind a socket skips these tests.
"""

from __future__ import annotations

import asyncio
import json
import math
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import can
import foxglove
import pytest
import websockets
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory
from websockets.typing import Subprotocol

from dadhil.bus import mcaplog
from dadhil.bus.mcaplog import FRAME_SCHEMA, FRAME_SCHEMA_NAME, ns_from_timestamp
from dadhil.errors import DadhilError
from dadhil.node.live import FoxgloveSink, LatestPerWindow, LiveViewError
from dadhil.node.recorder import CONTROLLER_SCHEMA, CONTROLLER_TOPIC, EVENTS_SCHEMA, EVENTS_TOPIC

pytestmark = pytest.mark.integration

CH = "bench0"
FRAMES = f"/can/{CH}/frames"
T0 = 1_765_000_000.0  # whole seconds: 20 ms windows start at T0 + 20 ms k
T0_NS = 1_765_000_000 * 10**9
MS = 1_000_000
SUBPROTOCOLS = [
    Subprotocol("foxglove.sdk.v1"),
    Subprotocol("foxglove.websocket.v1"),
]  # foxglove-sdk 0.30, older
TIMEOUT = 10.0
_MESSAGE_DATA = struct.Struct("<BIQ")  # opcode 0x01, subscription id, log time ns


@pytest.fixture
def make_sink() -> Iterator[Callable[..., FoxgloveSink]]:
    sinks: list[FoxgloveSink] = []

    def make(**options: Any) -> FoxgloveSink:
        try:
            sink = FoxgloveSink("127.0.0.1", 0, channel_name=CH, **options)
        except LiveViewError as exc:
            pytest.skip(f"the Foxglove SDK cannot bind a socket here: {exc}")
        sinks.append(sink)
        return sink

    yield make
    for sink in sinks:
        sink.close()


# --------------------------------------------------------------------------- the client


class View:
    """A Foxglove WebSocket client: the advertised channels, subscriptions, messages."""

    def __init__(self, ws: Any, channels: dict[str, dict[str, Any]]) -> None:
        self.ws = ws
        self.channels = channels  # topic -> the advertised channel
        self.topics: dict[int, str] = {}  # subscription id -> topic

    @classmethod
    async def connect(cls, port: int, topics: Sequence[str]) -> View:
        """Connect and wait until every topic in ``topics`` is advertised."""
        ws = await asyncio.wait_for(
            websockets.connect(
                f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, compression=None, proxy=None
            ),
            TIMEOUT,
        )
        assert ws.subprotocol in SUBPROTOCOLS
        channels: dict[str, dict[str, Any]] = {}
        info = False
        while not (info and set(topics) <= set(channels)):
            msg = json.loads(await asyncio.wait_for(ws.recv(), TIMEOUT))
            if msg["op"] == "serverInfo":
                info = True
            elif msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
        return cls(ws, channels)

    async def subscribe(self, sink: FoxgloveSink, topics: Sequence[str]) -> None:
        subs = []
        for i, topic in enumerate(topics, start=1):
            self.topics[i] = topic
            subs.append({"id": i, "channelId": self.channels[topic]["id"]})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        deadline = time.monotonic() + TIMEOUT
        while not all(sink.watched(t) for t in topics):  # the server takes them in
            assert time.monotonic() < deadline, "the subscriptions never reached the sink"
            await asyncio.sleep(0.01)

    async def receive(self, n: int) -> list[tuple[str, int, bytes]]:
        """The next ``n`` messages ``(topic, log_time_ns, payload)``, in arrival order."""
        out: list[tuple[str, int, bytes]] = []
        while len(out) < n:
            data = await asyncio.wait_for(self.ws.recv(), TIMEOUT)
            if isinstance(data, bytes):
                op, sub, ns = _MESSAGE_DATA.unpack_from(data)
                assert op == 0x01
                out.append((self.topics[sub], ns, data[_MESSAGE_DATA.size :]))
        return out

    async def quiet(self, seconds: float = 0.3) -> list[bytes]:
        """What else arrives within ``seconds`` (binary messages only)."""
        extra = []
        with _suppress_timeout():
            while True:
                data = await asyncio.wait_for(self.ws.recv(), seconds)
                if isinstance(data, bytes):
                    extra.append(data)
        return extra

    async def close(self) -> None:
        await asyncio.wait_for(self.ws.close(), TIMEOUT)


class _suppress_timeout:
    def __enter__(self) -> None:
        return None

    def __exit__(self, kind: object, *_: object) -> bool:
        return kind is TimeoutError


def decoder_of(channel: dict[str, Any]) -> Callable[[bytes], Any]:
    """The CDR decoder of an advertised ros2msg channel, built from its advertised schema."""
    assert (channel["encoding"], channel["schemaEncoding"]) == ("cdr", "ros2msg")
    schema = Schema(
        id=1, name=channel["schemaName"], encoding="ros2msg", data=channel["schema"].encode()
    )
    decode = DecoderFactory().decoder_for("cdr", schema)
    assert decode is not None
    return decode


def feed(sink: FoxgloveSink, batches: Sequence[Sequence[Callable[[FoxgloveSink], None]]]) -> None:
    """Call each batch's calls from a thread of their own, one batch every 20 ms."""
    error: list[BaseException] = []

    def run() -> None:
        try:
            for batch in batches:
                for call in batch:
                    call(sink)
                time.sleep(0.02)
        except BaseException as exc:  # the test thread re-raises it
            error.append(exc)

    thread = threading.Thread(target=run, name="test-recorder")
    thread.start()
    thread.join(TIMEOUT)
    assert not thread.is_alive(), "the feeding thread hung"
    if error:
        raise error[0]


def frame(k: int, *, rx: bool = True, arbitration_id: int = 0x101, **kw: Any) -> can.Message:
    """Frame ``k`` of a 1 kHz stream, in the middle of its millisecond (no window edge)."""
    kw.setdefault("data", bytes((k + i) & 0xFF for i in range(8 if rx else 4)))
    return can.Message(
        timestamp=kw.pop("timestamp", T0 + k * 1e-3 + 5e-4),
        arbitration_id=arbitration_id,
        is_extended_id=kw.pop("is_extended_id", False),
        is_rx=rx,
        channel=CH,
        **kw,
    )


def cycle(k: int) -> dict[str, Any]:
    return {
        "k": k, "t": k * 1e-3, "counts": 1000 + k, "theta": 0.5 + k * 1e-4, "r": 0.5,
        "e": k * 1e-4, "theta_hat": 0.5, "omega_hat": -0.25, "disturbance": 1e-3 * k,
        "u": 0.125, "tau1": 0.25, "tau2": -0.125, "latency_us": 80.0 + k, "phase": "RUNNING",
    }  # fmt: skip


def cycle_ns(k: int) -> int:
    return T0_NS + k * MS + MS // 2


# --------------------------------------------------------------------------- the channels


def test_channels_are_advertised_before_any_data_with_the_mcap_schemas(
    make_sink: Callable[..., FoxgloveSink],
) -> None:
    sink = make_sink()
    assert sink.port > 0 and sink.url == f"ws://127.0.0.1:{sink.port}"

    async def main() -> dict[str, dict[str, Any]]:
        view = await View.connect(sink.port, [FRAMES, CONTROLLER_TOPIC, EVENTS_TOPIC])
        await view.close()
        return view.channels

    channels = asyncio.run(main())
    frames = channels[FRAMES]
    assert (frames["encoding"], frames["schemaName"], frames["schemaEncoding"]) == (
        "cdr",
        FRAME_SCHEMA_NAME,
        "ros2msg",
    )
    assert frames["schema"].encode() == FRAME_SCHEMA
    for topic, schema in ((CONTROLLER_TOPIC, CONTROLLER_SCHEMA), (EVENTS_TOPIC, EVENTS_SCHEMA)):
        c = channels[topic]
        assert (c["encoding"], c["schemaEncoding"], c["schemaName"]) == (
            "json",
            "jsonschema",
            schema["title"],
        )
        assert json.loads(c["schema"]) == schema


# --------------------------------------------------------------------------- content


def test_every_frame_and_the_latest_cycle_of_each_20_ms_reach_a_subscribed_client(
    make_sink: Callable[..., FoxgloveSink],
) -> None:
    sink = make_sink(frames_hz=None)
    sent: list[can.Message] = []
    batches: list[list[Callable[[FoxgloveSink], None]]] = []
    for b in range(10):  # 200 cycles, 20 a batch: batch b is the 20 ms window b
        batch: list[Callable[[FoxgloveSink], None]] = []
        for k in range(20 * b, 20 * b + 20):
            msgs = [frame(k), frame(k, rx=False, arbitration_id=0x111)]
            if k == 7:
                msgs.append(frame(k, arbitration_id=0x1ABCDEF, is_extended_id=True))
            if k == 8:
                msgs.append(frame(k, arbitration_id=0x700, is_remote_frame=True, data=b"", dlc=1))
            sent += msgs
            record = cycle(k)
            if k == 59:
                record["theta"] = math.nan  # JSON has no NaN: the view sends null
            batch += [lambda s, m=m: s.frame(m) for m in msgs]
            batch.append(
                lambda s, r=record, k=k: s.json(CONTROLLER_TOPIC, CONTROLLER_SCHEMA, r, cycle_ns(k))
            )
        if b in (4, 9):  # a phase change after the last cycle of the window
            event = {"old": "RUNNING", "new": "SAFE" if b == 9 else "RUNNING", "cause": f"b{b}"}
            batch.append(
                lambda s, e=event, b=b: s.json(
                    EVENTS_TOPIC, EVENTS_SCHEMA, e, cycle_ns(20 * b + 19) + 1
                )
            )
        batches.append(batch)
    expected_cycles = [20 * b + 19 for b in range(10)]
    n = len(sent) + len(expected_cycles) + 2

    async def main() -> tuple[View, list[tuple[str, int, bytes]], list[bytes]]:
        view = await View.connect(sink.port, [FRAMES, CONTROLLER_TOPIC, EVENTS_TOPIC])
        await view.subscribe(sink, [FRAMES, CONTROLLER_TOPIC, EVENTS_TOPIC])
        feeder = asyncio.create_task(asyncio.to_thread(feed, sink, batches))
        got = await view.receive(n)
        await asyncio.wait_for(feeder, TIMEOUT)
        extra = await view.quiet()
        await view.close()
        return view, got, extra

    view, got, extra = asyncio.run(main())
    assert extra == [], "more messages than were expected"
    assert sink.skipped == 0

    decode = decoder_of(view.channels[FRAMES])
    frames = [(ns, decode(p)) for t, ns, p in got if t == FRAMES]
    assert len(frames) == len(sent) == 402  # or this test checks nothing
    for (ns, f), m in zip(frames, sent, strict=True):
        assert ns == ns_from_timestamp(m.timestamp)
        assert f.header.stamp.sec * 10**9 + f.header.stamp.nanosec == ns
        assert f.header.frame_id == (CH if m.is_rx else f"{CH} tx")
        assert (f.id, f.is_rtr, f.is_extended, f.is_error, f.dlc) == (
            m.arbitration_id,
            m.is_remote_frame,
            m.is_extended_id,
            m.is_error_frame,
            m.dlc,
        )
        assert bytes(f.data) == bytes(m.data).ljust(8, b"\0")

    cycles = [(ns, json.loads(p)) for t, ns, p in got if t == CONTROLLER_TOPIC]
    assert [r["k"] for _, r in cycles] == expected_cycles
    for ns, r in cycles:
        want = cycle(r["k"])
        if r["k"] == 59:
            want["theta"] = None
        assert r == want
        assert ns == cycle_ns(r["k"])

    order = [(t, json.loads(p)) for t, _, p in got if t != FRAMES]
    events = [i for i, (t, _) in enumerate(order) if t == EVENTS_TOPIC]
    assert [order[i][1]["cause"] for i in events] == ["b4", "b9"]
    # each phase change comes after the cycle before it, and before the cycles after it
    assert [order[i - 1][1]["k"] for i in events] == [99, 199]
    assert order[events[0] + 1][1]["k"] == 119


def test_frames_are_decimated_per_id_and_direction_and_only_when_watched(
    make_sink: Callable[..., FoxgloveSink],
) -> None:
    sink = make_sink()  # frames at 50 Hz per ID and direction
    unviewable = [
        frame(0, timestamp=math.nan),
        can.Message(timestamp=T0, arbitration_id=0x101, is_fd=True, data=bytes(12), channel=CH),
    ]
    for m in unviewable:  # nobody watches: not even looked at
        sink.frame(m)
    assert sink.skipped == 0
    streams = [(0x101, True), (0x111, False), (0x111, True)]
    stream = [[frame(k, rx=rx, arbitration_id=i) for i, rx in streams] for k in range(100)]
    batches = [[lambda s, m=m: s.frame(m) for m in msgs] for msgs in stream]
    batches.append([lambda s, m=m: s.frame(m) for m in unviewable])
    want = [(i, rx, k) for k in range(0, 100, 20) for i, rx in streams]  # first of each window

    async def main() -> tuple[View, list[tuple[str, int, bytes]], list[bytes]]:
        view = await View.connect(sink.port, [FRAMES])
        await view.subscribe(sink, [FRAMES])
        feeder = asyncio.create_task(asyncio.to_thread(feed, sink, batches))
        got = await view.receive(len(want))
        await asyncio.wait_for(feeder, TIMEOUT)
        extra = await view.quiet()
        await view.close()
        return view, got, extra

    view, got, extra = asyncio.run(main())
    assert extra == []
    decode = decoder_of(view.channels[FRAMES])
    seen = []
    for _, ns, payload in got:
        f = decode(payload)
        k = (ns - T0_NS) // MS
        seen.append((f.id, f.header.frame_id == CH, k))
        assert bytes(f.data)[0] == k & 0xFF
    assert seen == want
    assert sink.skipped == len(unviewable)


# --------------------------------------------------------------------------- the server


def test_the_server_has_its_own_context_and_stops_on_close(
    make_sink: Callable[..., FoxgloveSink], tmp_path: Path
) -> None:
    path = tmp_path / "global.mcap"
    writer = foxglove.open_mcap(str(path))  # a global Foxglove sink in the same process
    try:
        sink = make_sink(frames_hz=None)

        async def main() -> None:
            view = await View.connect(sink.port, [FRAMES, CONTROLLER_TOPIC])
            await view.subscribe(sink, [FRAMES, CONTROLLER_TOPIC])
            sink.frame(frame(1))
            sink.json(CONTROLLER_TOPIC, CONTROLLER_SCHEMA, cycle(1), cycle_ns(1))
            sink.json(CONTROLLER_TOPIC, CONTROLLER_SCHEMA, cycle(30), cycle_ns(30))
            assert len(await view.receive(2)) == 2  # the sink did send
            sink.close()
            sink.close()  # idempotent
            with pytest.raises((OSError, websockets.InvalidHandshake, TimeoutError)):
                ws = await asyncio.wait_for(
                    websockets.connect(
                        f"ws://127.0.0.1:{sink.port}", subprotocols=SUBPROTOCOLS, proxy=None
                    ),
                    2.0,
                )
                await ws.close()
            await asyncio.wait_for(view.ws.wait_closed(), TIMEOUT)

        asyncio.run(main())
        foxglove.log("/probe", {"a": 1})  # what the global sink does record
    finally:
        writer.close()
    with path.open("rb") as f:
        topics = [c.topic for _, c, _ in make_reader(f).iter_messages()]
    assert topics == ["/probe"]  # or this test checks nothing


def test_a_port_in_use_is_a_live_view_error() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(LiveViewError, match=f"127.0.0.1:{port}") as info:
            FoxgloveSink("127.0.0.1", port, channel_name=CH).close()
    assert isinstance(info.value, DadhilError)


@pytest.mark.parametrize("option", [{"frames_hz": 0.0}, {"rates_hz": {CONTROLLER_TOPIC: math.inf}}])
def test_a_rate_must_be_positive_and_finite(option: dict[str, Any]) -> None:
    with pytest.raises(ValueError, match="expected a positive number"):
        FoxgloveSink("127.0.0.1", 0, channel_name=CH, **option).close()


# --------------------------------------------------------------------------- pure parts


def test_latest_per_window_gives_the_last_item_of_each_window() -> None:
    w: LatestPerWindow[int] = LatestPerWindow(10)
    out = [w.offer(ns, ns) for ns in (0, 3, 9, 10, 25, 26, 27, 5)]
    assert out == [None, None, None, (9, 9), (10, 10), None, None, (27, 27)]
    assert w.take() == (5, 5)  # time went back: a window of its own
    assert w.take() is None
    assert w.offer(6, 6) is None  # the same window as 5, already given
    with pytest.raises(ValueError):
        LatestPerWindow(0)


_frames = st.builds(
    lambda ext, i, rtr, err, data, rx: can.Message(
        arbitration_id=i & (0x1FFFFFFF if ext else 0x7FF),
        is_extended_id=ext,
        is_remote_frame=rtr,
        is_error_frame=err,
        data=data,
        dlc=len(data),
        is_rx=rx,
    ),
    st.booleans(),
    st.integers(0, 0x1FFFFFFF),
    st.booleans(),
    st.booleans(),
    st.binary(max_size=8),
    st.booleans(),
)


@settings(max_examples=300, deadline=None)
@given(
    msg=_frames,
    channel=st.one_of(
        st.none(),
        st.integers(0, 99),
        st.text(st.characters(blacklist_categories=["Cs", "Cc"]), max_size=12),
    ),
    ns=st.integers(0, (2**31 - 1) * 10**9 + 999_999_999),
)
def test_frame_cdr_is_the_mcap_payload_and_decodes_as_can_msgs_frame(
    msg: can.Message, channel: str | int | None, ns: int
) -> None:
    tx = not msg.is_rx
    payload = mcaplog.frame_cdr_packer(channel, tx)(ns, msg)
    sec, nsec = divmod(ns, 10**9)
    frame_id = mcaplog.header_frame_id(channel, tx)
    record = mcaplog.frame_record_packer(7, frame_id)(ns, sec, nsec, msg)
    assert record.endswith(payload) and len(record) == 31 + len(payload)
    schema = Schema(id=1, name=FRAME_SCHEMA_NAME, encoding="ros2msg", data=FRAME_SCHEMA)
    decode = DecoderFactory().decoder_for("cdr", schema)
    assert decode is not None
    f = decode(payload)
    assert (f.header.stamp.sec, f.header.stamp.nanosec) == (sec, nsec)
    assert f.header.frame_id == frame_id.decode()
    assert (f.id, f.is_rtr, f.is_extended, f.is_error, f.dlc) == (
        msg.arbitration_id,
        msg.is_remote_frame,
        msg.is_extended_id,
        msg.is_error_frame,
        msg.dlc,
    )
    assert bytes(f.data) == bytes(msg.data).ljust(8, b"\0")


def test_dadhil_hil_foxglove_serves_the_running_controller_to_a_websocket_client(rt) -> None:
    """End to end: ``dadhil hil --foxglove 127.0.0.1:0`` (a process), a WebSocket client
    that subscribes to the controller's topic and receives its cycles live."""
    import re
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, "-m", "dadhil", "hil", "--quiet", "--duration", "8",
         "--foxglove", "127.0.0.1:0", *rt.rate_args],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert proc.stderr is not None
        port = None
        deadline = time.monotonic() + rt.timeout(60)
        while port is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            found = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
            if found:
                port = int(found.group(1))
        assert port, "dadhil hil did not say where its live view is"
        threading.Thread(target=proc.stderr.read, daemon=True).start()  # keep the pipe flowing

        async def watch() -> list[dict[str, Any]]:
            view = await View.connect(port, [CONTROLLER_TOPIC])
            channel = view.channels[CONTROLLER_TOPIC]
            view.topics[1] = CONTROLLER_TOPIC
            await view.ws.send(
                json.dumps(
                    {"op": "subscribe", "subscriptions": [{"id": 1, "channelId": channel["id"]}]}
                )
            )
            got = [json.loads(payload) for _, _, payload in await view.receive(20)]
            await view.close()
            return got

        records = asyncio.run(watch())
    finally:
        proc.terminate()
        proc.wait(timeout=60)
    assert len(records) == 20  # or this test checks nothing
    ks = [r["k"] for r in records]
    # Decimated to ~50 Hz of log time: 19 windows span about 19 x rate / 50 cycles.
    assert ks == sorted(ks) and ks[-1] - ks[0] >= 19 * 0.75 * rt.rate_hz / 50
    assert set(CONTROLLER_SCHEMA["required"]) <= set(records[0])
