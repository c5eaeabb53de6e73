"""The controller's live view: the recorder's channels on a Foxglove WebSocket server.

What it is for
    ``dadhil run/hil --foxglove HOST:PORT``: :class:`FoxgloveSink` is a
    :class:`~dadhil.node.recorder.Sink` of the controller's
    :class:`~dadhil.node.recorder.LoopRecorder` that serves what the MCAP file
    gets to the Foxglove app (Open connection, Foxglove WebSocket,
    ``ws://HOST:PORT``), on the same topics with the same schemas, so one
    Foxglove layout serves a recording and a live run:

    ``/can/<channel>/frames``
        The classic frames the loop received and sent, ROS 2
        ``can_msgs/msg/Frame`` in CDR, the bytes of the MCAP file's payload
        (:func:`~dadhil.bus.mcaplog.frame_cdr_packer`; ``<channel>`` and
        ``header.frame_id`` as described in :mod:`dadhil.bus.mcaplog`).
        Decimated per CAN ID and direction to ``frames_hz`` (default
        :data:`DEFAULT_FRAMES_HZ`; None: every frame): of each window of
        1/rate seconds of the frames' timestamps, the first frame. Every
        frame is in the MCAP file; a person watching the Raw Messages panel
        sees 50 Hz as well as 1 kHz, and forwarding every frame costs the
        recorder's thread as much again as the MCAP file does (below).
    ``/dadhil/controller``
        Decimated to ``rates_hz`` (default :data:`DEFAULT_CONTROLLER_HZ`): of
        each window of 1/rate seconds of the records' log times, the latest
        record (:class:`LatestPerWindow`). A person's screen needs 30-60 Hz,
        the loop runs at 1-2 kHz.
    Any other JSON topic (``/dadhil/events``, ...)
        Every record, after the pending decimated records (a phase change
        comes after the cycle before it).

The cost to the loop
    The sink runs in the recorder's thread, never the loop's; what it costs
    is that thread's share of the interpreter lock. With no client
    subscribed to a channel (the server says so: ``Channel.has_sinks``),
    a call costs one dictionary look-up and that question; with one, the
    payload is packed (``struct``) or encoded (``json.dumps``) and handed to
    the SDK, which queues it for each client and sends it from its own
    (Rust) threads. ``tools/bench_live.py`` feeds it a 1 kHz run (3.2 frames
    and one cycle a millisecond) as the recorder does, in 20 ms batches; on
    the development machine its thread spends, per second of run: idle 2 ms
    (0.5 us a call); watched, decimated as above, 19 ms (a frame 4.4 us on
    average: 1.3 us one decimated away, 6 us median and 22 us mean one sent,
    most of it the SDK's ``log``; a controller record 2.8 us); watched with
    every frame 25-29 ms; for scale, the MCAP file's sink 28 ms (3 us a frame,
    18 us a controller record).

Failures
    A record the view cannot show (an FD frame, a classic frame with more
    than 8 bytes, a timestamp outside 1970..2038, a record that is not JSON)
    is skipped, counted in :attr:`FoxgloveSink.skipped` and logged once
    (warning, logger ``dadhil.node``), never raised: the
    recorder drops every sink on the first exception, and a live view must
    not stop the MCAP file. A NaN or infinite value is sent as null (JSON has
    neither). A server that cannot bind its address is a
    :class:`LiveViewError` from the constructor, before the run.

Limits
    One thread calls :meth:`~FoxgloveSink.frame` and
    :meth:`~FoxgloveSink.json` (the recorder's), as the Sink protocol says.
    CAN FD frames are not served (no ``fd_frames`` topic; the controller's bus
    is classic). The decoded signal topics of the MCAP file
    (``/can/<channel>/ENC_POS``, ...) are not served: the controller record
    has the figures a person watches. Two python-can channels whose names
    map to the same topic segment share one topic (the MCAP writer gives
    the second a suffix). A slow client loses the oldest messages (the SDK's
    per-client backlog, 1024 by default), never slows the sink. The last
    decimated record of a burst is sent on the next record of a later window,
    a non-decimated record, or :meth:`~FoxgloveSink.close` (so a window with
    a phase change in it can send two controller records).

The protocol
    The SDK's server speaks the Foxglove WebSocket protocol; foxglove-sdk
    0.30 names its subprotocol ``foxglove.sdk.v1`` (older servers:
    ``foxglove.websocket.v1``; the app speaks both). It has a
    :class:`foxglove.Context` of its own, so its channels reach no other
    Foxglove sink of the process (a global ``foxglove.open_mcap``), and the
    recorder's MCAP file gets nothing from it.
"""

from __future__ import annotations

import json
import logging
import math
import struct
from collections.abc import Callable, Mapping
from typing import Any, Generic, TypeVar

import can
import foxglove

from dadhil.bus.mcaplog import (
    FRAME_SCHEMA,
    FRAME_SCHEMA_NAME,
    frame_cdr_packer,
    frames_topic,
    ns_from_timestamp,
    topic_segment,
)
from dadhil.errors import DadhilError
from dadhil.node.recorder import CONTROLLER_SCHEMA, CONTROLLER_TOPIC, EVENTS_SCHEMA, EVENTS_TOPIC

__all__ = [
    "DEFAULT_CONTROLLER_HZ",
    "DEFAULT_FRAMES_HZ",
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "FoxgloveSink",
    "LatestPerWindow",
    "LiveViewError",
]

log = logging.getLogger("dadhil.node")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
DEFAULT_CONTROLLER_HZ = 50.0
"""``/dadhil/controller`` records per second of log time (a screen's rate, not the loop's)."""
DEFAULT_FRAMES_HZ: float | None = 50.0
"""Frames per second per CAN ID and direction (None: every frame)."""

_NS = 1_000_000_000
T = TypeVar("T")


class LiveViewError(DadhilError, OSError):
    """The live view's server cannot start (names the address and the reason)."""


class LatestPerWindow(Generic[T]):
    """The latest item of each window of ``period_ns`` nanoseconds: a decimator with no clock.

    Windows are ``ns // period_ns`` of the items' own times. :meth:`offer`
    keeps an item as the window's latest and returns the previous window's
    latest ``(ns, item)`` once an item of another window arrives (a time that
    goes back starts a window too); :meth:`take` returns the pending one.
    """

    def __init__(self, period_ns: int) -> None:
        if period_ns < 1:
            raise ValueError(f"period_ns must be at least 1, not {period_ns}")
        self.period_ns = period_ns
        self._window = -1
        self._pending: tuple[int, T] | None = None

    def offer(self, ns: int, item: T) -> tuple[int, T] | None:
        window = ns // self.period_ns
        out = None
        if window != self._window:
            out = self._pending
            self._window = window
        self._pending = (ns, item)
        return out

    def take(self) -> tuple[int, T] | None:
        out, self._pending = self._pending, None
        return out


class _JsonTopic:
    """A JSON channel and, when it is decimated, its decimator."""

    __slots__ = ("channel", "window")

    def __init__(
        self, channel: foxglove.Channel, window: LatestPerWindow[dict[str, Any]] | None
    ) -> None:
        self.channel = channel
        self.window = window


class _FrameOut:
    """Where the frames of one CAN channel and direction go, and their last windows."""

    __slots__ = ("channel", "pack", "windows")

    def __init__(
        self, channel: foxglove.Channel, pack: Callable[[int, can.Message], bytes]
    ) -> None:
        self.channel = channel
        self.pack = pack
        self.windows: dict[int, int] = {}  # CAN ID key -> window of the last frame sent


def _json_bytes(record: Mapping[str, Any]) -> bytes:
    try:
        return json.dumps(record, separators=(",", ":"), allow_nan=False).encode()
    except ValueError:  # NaN or infinity, which JSON lacks (the records are flat)
        clean = {
            k: None if isinstance(v, float) and not math.isfinite(v) else v
            for k, v in record.items()
        }
        return json.dumps(clean, separators=(",", ":"), allow_nan=False).encode()


class FoxgloveSink:
    """A recorder :class:`~dadhil.node.recorder.Sink` serving its channels live (module docstring).

    Args:
        host: the address to listen on (``127.0.0.1``: this host only;
            ``0.0.0.0``: every interface, with no authentication).
        port: the TCP port; 0 picks a free one (:attr:`port` says which).
        channel_name: the python-can channel of the controller's bus, whose
            frames topic is advertised at once (frames of other channels get
            their topic when the first one arrives).
        rates_hz: records per second of log time for decimated JSON topics
            (default ``/dadhil/controller`` at :data:`DEFAULT_CONTROLLER_HZ`);
            other topics send every record.
        frames_hz: frames per second per CAN ID and direction (default
            :data:`DEFAULT_FRAMES_HZ`); None sends every frame.
        name: the server's name, shown by the Foxglove app.

    Raises:
        LiveViewError: the server cannot listen on ``host:port``.
        ValueError: a rate is not a positive finite number.
    """

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        channel_name: str | int | None,
        rates_hz: Mapping[str, float] | None = None,
        frames_hz: float | None = DEFAULT_FRAMES_HZ,
        name: str = "dadhil",
    ) -> None:
        rates = {CONTROLLER_TOPIC: DEFAULT_CONTROLLER_HZ} if rates_hz is None else dict(rates_hz)
        checks = [(f"rates_hz[{topic!r}]", hz) for topic, hz in rates.items()]
        if frames_hz is not None:
            checks.append(("frames_hz", frames_hz))
        for what, hz in checks:
            if not (isinstance(hz, int | float) and math.isfinite(hz) and hz > 0):
                raise ValueError(f"{what} = {hz!r}: expected a positive number")
        self._periods = {topic: max(1, round(_NS / hz)) for topic, hz in rates.items()}
        self.frames_hz = frames_hz
        self.skipped = 0
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(
                name=name, host=host, port=port, context=self._context
            )
        except (RuntimeError, OSError) as exc:  # the SDK: RuntimeError("FoxgloveError: ...")
            raise LiveViewError(f"Foxglove live view on {host}:{port}: {exc}") from None
        self.host = host
        self.port: int = self._server.port
        self._closed = False
        self._frame_channels: dict[str, foxglove.Channel] = {}
        self._frame_out: dict[tuple[object, bool], _FrameOut] = {}
        self._topics: dict[str, _JsonTopic] = {}
        self._decimated: list[_JsonTopic] = []
        for rx in (True, False):
            self._add_frame_out(channel_name, rx)
        for topic, schema in ((CONTROLLER_TOPIC, CONTROLLER_SCHEMA), (EVENTS_TOPIC, EVENTS_SCHEMA)):
            self._add_topic(topic, schema)

    @property
    def url(self) -> str:
        """``ws://HOST:PORT``: what to give the Foxglove app."""
        return f"ws://{self.host}:{self.port}"

    def watched(self, topic: str) -> bool:
        """Whether a client is subscribed to ``topic`` now (False for a topic not served)."""
        channels = [t.channel for name, t in self._topics.items() if name == topic]
        channels += [c for c in self._frame_channels.values() if c.topic() == topic]
        return any(c.has_sinks() for c in channels)

    # ------------------------------------------------------------ channels

    def _add_frame_out(self, can_channel: object, rx: bool) -> _FrameOut:
        segment = topic_segment(can_channel)
        channel = self._frame_channels.get(segment)
        if channel is None:
            channel = self._frame_channels[segment] = foxglove.Channel(
                frames_topic(segment),
                schema=foxglove.Schema(
                    name=FRAME_SCHEMA_NAME, encoding="ros2msg", data=FRAME_SCHEMA
                ),
                message_encoding="cdr",
                context=self._context,
            )
        out = _FrameOut(channel, frame_cdr_packer(can_channel, not rx))
        self._frame_out[(can_channel, rx)] = out
        return out

    def _add_topic(self, topic: str, schema: Mapping[str, Any]) -> _JsonTopic:
        channel = foxglove.Channel(
            topic,
            schema=foxglove.Schema(
                name=str(schema.get("title", topic)),
                encoding="jsonschema",
                data=json.dumps(schema, separators=(",", ":")).encode(),
            ),
            message_encoding="json",
            context=self._context,
        )
        period = self._periods.get(topic)
        entry = _JsonTopic(channel, None if period is None else LatestPerWindow(period))
        self._topics[topic] = entry
        if entry.window is not None:
            self._decimated.append(entry)
        return entry

    # ------------------------------------------------------------ the Sink

    def frame(self, msg: can.Message) -> None:
        out = self._frame_out.get((msg.channel, msg.is_rx))
        if out is None:
            out = self._add_frame_out(msg.channel, msg.is_rx)
        channel = out.channel
        if not channel.has_sinks():  # nobody watches: nothing to pack
            return
        if msg.is_fd or len(msg.data) > 8:
            self._skip("a CAN FD frame" if msg.is_fd else f"{len(msg.data)} data bytes")
            return
        try:
            hz = self.frames_hz
            if hz is not None:
                # float seconds (0.24 us apart in 2038) tell 1/hz windows apart; bit 29
                # keeps an extended ID apart from the standard one of the same number
                window = int(msg.timestamp * hz)
                key = msg.arbitration_id | (msg.is_extended_id << 29)
                if out.windows.get(key) == window:
                    return
                out.windows[key] = window
            ns = ns_from_timestamp(msg.timestamp)
            channel.log(out.pack(ns, msg), log_time=ns)
        except (ValueError, OverflowError, struct.error):  # NaN, before 1970, after 2038
            self._skip(f"timestamp {msg.timestamp!r}")

    def json(self, topic: str, schema: dict[str, Any], record: dict[str, Any], ns: int) -> None:
        entry = self._topics.get(topic)
        if entry is None:
            entry = self._add_topic(topic, schema)
        window = entry.window
        if not entry.channel.has_sinks():
            if window is not None:
                window.take()  # a client that subscribes later gets no stale record
            return
        if window is None:
            self._flush_decimated()
            self._send(entry.channel, record, ns)
        else:
            out = window.offer(ns, record)
            if out is not None:
                self._send(entry.channel, out[1], out[0])

    def close(self) -> None:
        """Send the pending decimated records and stop the server (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._flush_decimated()
        finally:
            for channel in [
                *self._frame_channels.values(),
                *(t.channel for t in self._topics.values()),
            ]:
                channel.close()
            self._server.stop()

    # ------------------------------------------------------------ plumbing

    def _flush_decimated(self) -> None:
        for entry in self._decimated:
            out = entry.window.take() if entry.window is not None else None
            if out is not None:
                self._send(entry.channel, out[1], out[0])

    def _send(self, channel: foxglove.Channel, record: dict[str, Any], ns: int) -> None:
        try:
            channel.log(_json_bytes(record), log_time=ns)
        except (TypeError, ValueError, OverflowError) as exc:  # not JSON; a time before 1970
            self._skip(f"{channel.topic()}: {exc}")

    def _skip(self, why: str) -> None:
        if not self.skipped:
            log.warning("live view: skipped %s (later ones are counted, not logged)", why)
        self.skipped += 1
