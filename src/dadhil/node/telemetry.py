"""What the controller knows and the bus does not carry, for a monitor in another process.

Every ``period_s`` of control cycles (after the cycle's commands are out) the
loop hands a small record to :class:`Telemetry`, which sends it as one JSON
datagram to a Unix socket (``dadhil monitor --telemetry PATH`` binds it). It is
best effort by design: the send never waits (MSG_DONTWAIT), and a monitor that
is absent, slow or gone costs the loop one failed ``sendto``, counted. Drawing
happens in the monitor's process, never in the controller's.
"""

from __future__ import annotations

import json
import socket
from typing import Any

TELEMETRY_PERIOD_S = 0.1


class Telemetry:
    """A datagram sender to ``path``; ``sent`` and ``dropped`` count what happened."""

    def __init__(self, path: str) -> None:
        self.path = path
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self.sent = 0
        self.dropped = 0

    def send(self, record: dict[str, Any]) -> None:
        data = json.dumps(record, separators=(",", ":")).encode()
        try:
            self._sock.sendto(data, socket.MSG_DONTWAIT, self.path)
            self.sent += 1
        except OSError:  # no monitor, or its queue is full: never the loop's problem
            self.dropped += 1

    def close(self) -> None:
        self._sock.close()
