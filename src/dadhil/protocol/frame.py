"""One CAN frame to send, the same type from the protocol up to the nodes and the emulator.

``Frame(arbitration_id, data)``: a standard 11-bit ID and its payload, in
python-can's names (``can.Message.arbitration_id`` / ``data``), so a frame goes
on any bus as ``can.Message(arbitration_id=f.arbitration_id, data=f.data)``.
Cores return frames (the supervisor, the drive profiles, the emulated axes); their
shells send them. Extended IDs, remote and FD frames are not ours to send.
"""

from __future__ import annotations

from typing import NamedTuple


class Frame(NamedTuple):
    """A frame to send: standard 11-bit arbitration ID and payload."""

    arbitration_id: int
    data: bytes
