"""What a reader of the file sees first: the topics, the schemas, the channel metadata.

The ROS 2 message definitions of the frame topics (``ros2msg``, the full
concatenated definition a ROS tool expects), the topic names of a python-can
channel (:func:`topic_segment`), the MCAP channel metadata that gives the exact
python-can channel back, and the ``jsonschema`` of a DBC message's decoded
records with the E2E check's verdicts (:data:`E2E_REASONS`). The layout they
describe is in the package docstring (:mod:`dadhil.bus.mcaplog`).

Pure: no file, no bus. A topic name is unique per channel only after the
writer's renaming of clashing segments (``can 0`` and ``can_0``). The recording
they serve: docs/design.md §7.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Mapping
from typing import Any

from dadhil.bus.mcaplog.cdr import CanChannel
from dadhil.protocol.dbc import MessageSpec
from dadhil.protocol.errors import (
    CounterJumpError,
    CrcError,
    DlcError,
    FrameError,
    SignalValueError,
    StaleCounterError,
)

_SEPARATOR = "=" * 80

# --------------------------------------------------------------------------- frame schemas

FRAME_SCHEMA_NAME = "can_msgs/msg/Frame"
FD_FRAME_SCHEMA_NAME = "ros2_socketcan_msgs/msg/FdFrame"

_HEADER_MSG = "builtin_interfaces/Time stamp\nstring frame_id\n"
_TIME_MSG = "int32 sec\nuint32 nanosec\n"


def _ros2_schema(definition: str) -> bytes:
    """The ROS 2 concatenated message definition: the type, then each dependency once."""
    parts = [definition]
    for name, text in (("std_msgs/Header", _HEADER_MSG), ("builtin_interfaces/Time", _TIME_MSG)):
        parts.append(f"{_SEPARATOR}\nMSG: {name}\n{text}")
    return "\n".join(parts).encode()


FRAME_SCHEMA = _ros2_schema(
    "std_msgs/Header header\nuint32 id\nbool is_rtr\nbool is_extended\nbool is_error\n"
    "uint8 dlc\nuint8[8] data\n"
)
"""``can_msgs/msg/Frame`` (ros-industrial ``ros_canopen``), with its dependencies."""
FD_FRAME_SCHEMA = _ros2_schema(
    "std_msgs/Header header\nuint32 id\nbool is_extended\nbool is_error\nuint8 len\n"
    "uint8[<=64] data\n"
)
"""``ros2_socketcan_msgs/msg/FdFrame`` (autowarefoundation ``ros2_socketcan``)."""

# --------------------------------------------------------------------------- topics and channels

_TOPIC_SAFE = re.compile(r"[^A-Za-z0-9_.-]")


def topic_segment(channel: object) -> str:
    """The topic path segment of a python-can channel (``None`` -> ``none``)."""
    if channel is None:
        return "none"
    return _TOPIC_SAFE.sub("_", str(channel)) or "_"


def frames_topic(segment: str) -> str:
    return f"/can/{segment}/frames"


def fd_frames_topic(segment: str) -> str:
    return f"/can/{segment}/fd_frames"


def decoded_topic(segment: str, message_name: str) -> str:
    return f"/can/{segment}/{message_name}"


def channel_metadata(channel: object) -> dict[str, str]:
    """The MCAP channel metadata that gives the python-can channel back (a str or an int)."""
    kind = "none" if channel is None else "int" if isinstance(channel, int) else "str"
    return {"can_channel": "" if channel is None else str(channel), "can_channel_type": kind}


def channel_from_metadata(metadata: Mapping[str, str]) -> CanChannel:
    """The python-can channel of an MCAP channel's metadata (:func:`channel_metadata`)."""
    kind = metadata.get("can_channel_type", "none")  # another writer's file: no channel
    text = metadata.get("can_channel", "")
    if kind == "none":
        return None
    if kind == "int":
        with contextlib.suppress(ValueError):
            return int(text)
    return text


# --------------------------------------------------------------------------- decoded records

E2E_REASONS = ("ok", "dlc", "crc", "stale", "counter_jump", "value")
"""The ``e2e`` values of a decoded record (the codec's rejection reasons)."""

_REASON = {
    DlcError: "dlc",
    CrcError: "crc",
    StaleCounterError: "stale",
    CounterJumpError: "counter_jump",
    SignalValueError: "value",
}


def e2e_reason(exc: FrameError) -> str:
    """The ``e2e`` value of a decoded record the codec rejected with ``exc``."""
    return _REASON.get(type(exc), "value")


def _signal_schema(spec: MessageSpec, name: str) -> dict[str, Any]:
    sig = spec.signals[name]
    words = [sig.unit] if sig.unit else []
    if sig.choices:
        words.append(", ".join(f"{k}={v}" for k, v in sorted(sig.choices.items())))
    if sig.comment:
        words.append(sig.comment)
    out: dict[str, Any] = {
        "type": "integer" if sig.is_identity else "number",
        "minimum": sig.minimum,
        "maximum": sig.maximum,
    }
    if words:
        out["description"] = "; ".join(words)
    return out


def message_json_schema(spec: MessageSpec) -> dict[str, Any]:
    """The JSON schema of the decoded records of one DBC message."""
    props: dict[str, Any] = {
        "e2e": {
            "type": "string",
            "enum": list(E2E_REASONS),
            "description": "end-to-end check: ok, or why the frame was rejected",
        },
        "e2e_detail": {"type": "string", "description": "the rejection, in words"},
        "Counter": {"type": "integer", "minimum": 0, "maximum": (1 << spec.counter.length) - 1},
    }
    for name in spec.fields:
        props[name] = _signal_schema(spec, name)
    schema: dict[str, Any] = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"{spec.name} (ID 0x{spec.frame_id:03X})",
        "type": "object",
        "properties": props,
        "required": ["e2e"],
    }
    if spec.comment:
        schema["description"] = spec.comment
    return schema
