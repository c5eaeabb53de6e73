"""The monitor's view of a bus (dadhil.app.monitor.BusView), fed frames by hand."""

from __future__ import annotations

import io

from rich.console import Console

from dadhil.app.monitor import BusView, render
from dadhil.protocol.codec import Codec
from dadhil.protocol.values import ControllerState, DriveFault, DriveMode, DriveState

CODEC = Codec.load()


class Bus:
    def __init__(self) -> None:
        self.enc = CODEC.encoder("ENC_POS")
        self.cmd = [CODEC.encoder("DRV1_CMD"), CODEC.encoder("DRV2_CMD")]
        self.hb = CODEC.encoder("CTRL_HEARTBEAT")
        self.status = CODEC.encoder("DRV1_STATUS")
        self.view = BusView(CODEC, 16384)

    def heartbeat(self, state: ControllerState, ts: float) -> None:
        self.view.update(self.hb.frame_id, self.hb.pack(int(state)), ts)

    def cycle(self, ts: float, latency: float, answer: bool = True) -> None:
        self.view.update(self.enc.frame_id, self.enc.pack(4096, 0.0, 0), ts)
        if answer:
            for i, e in enumerate(self.cmd):
                data = e.pack(0.05, int(DriveMode.TORQUE))
                self.view.update(e.frame_id, data, ts + latency * (0.5 + 0.5 * i))


def test_latency_and_missed_cycles_from_bus_timestamps():
    b = Bus()
    b.cycle(0.0, 100e-6)  # before RUNNING: not judged
    b.heartbeat(ControllerState.RUNNING, 0.0005)
    for k in range(1, 101):
        b.cycle(k * 1e-3, 120e-6, answer=k != 50)
    v = b.view
    assert v.cycles == 99
    assert v.missed == 1  # cycle 50 had no commands before the next encoder frame
    assert all(abs(x - 120.0) < 1e-6 for x in v.latency_us)
    assert abs(v.position_rad - 1.5708) < 1e-3  # 4096 counts of 16384 (mid-count)


def test_frames_the_monitor_lost_are_not_missed_cycles():
    b = Bus()
    b.heartbeat(ControllerState.RUNNING, 0.0)
    b.cycle(0.001, 100e-6)
    b.enc.pack(4096, 0.0, 0)  # one ENC_POS we never read (our queue was full)
    b.cycle(0.003, 100e-6)
    b.cycle(0.004, 100e-6)
    assert b.view.missed == 0


def test_drive_states_and_a_rendered_frame():
    b = Bus()
    b.view.update(
        b.status.frame_id,
        b.status.pack(int(DriveState.FAULT), int(DriveFault.OVERTEMP), 0.0, 0.0),
        0.0,
    )
    assert b.view.drives[1] == "FAULT (OVERTEMP)"
    out = io.StringIO()
    Console(file=out, width=100).print(render(b.view, {"r": 0.1, "phase": "RUNNING"}, "t"))
    text = out.getvalue()
    assert "FAULT (OVERTEMP)" in text and "target p50 <= 150" in text and "+0.1000" in text
