"""The emulator shell in-process on python-can's virtual bus (no fileno: the reader thread)."""

from __future__ import annotations

import threading

import can
import pytest

from dadhil.config import load_scenario
from dadhil.protocol.codec import Codec, DriveMode, DriveState
from firmware_sim.emulator import Emulator

CODEC = Codec.load()


@pytest.mark.parametrize("timing", ["lockstep", "realtime"])
def test_emulator_runs_on_a_bus_without_fileno(timing):
    channel = f"shell-{timing}"
    emu_bus = can.Bus(interface="virtual", channel=channel)
    client = can.Bus(interface="virtual", channel=channel)
    emulator = Emulator(
        load_scenario("paper"), CODEC, emu_bus, timing=timing, duration_s=0.3, release="start"
    )
    result: dict = {}
    runner = threading.Thread(target=lambda: result.update(emulator.run()), daemon=True)
    runner.start()
    cmd1, cmd2 = CODEC.encoder("DRV1_CMD"), CODEC.encoder("DRV2_CMD")
    heartbeat = CODEC.encoder("CTRL_HEARTBEAT")
    enc_id = CODEC.frame_id("ENC_POS")
    status_id = CODEC.frame_id("DRV1_STATUS")
    rx = CODEC.receiver("CTRL")
    states = []

    def send(enc, *values):
        client.send(
            can.Message(arbitration_id=enc.frame_id, data=enc.pack(*values), is_extended_id=False)
        )

    send(heartbeat, 2)  # hello: lockstep starts on the first frame it hears
    try:
        while runner.is_alive():
            msg = client.recv(0.05)
            if msg is None:
                continue
            if msg.arbitration_id == status_id:
                states.append(rx.unpack(status_id, msg.data)[1][0])
            if msg.arbitration_id == enc_id:
                mode = DriveMode.DISABLE if len(states) < 22 else DriveMode.TORQUE
                send(cmd1, 0.05, int(mode))
                send(cmd2, 0.05, int(mode))
                if len(states) % 10 == 0:
                    send(heartbeat, 2)
    finally:
        runner.join(10)
        emu_bus.shutdown()
        client.shutdown()
    assert not runner.is_alive()
    assert result["stop_reason"] == "duration reached"
    assert result["plant_time_s"] == pytest.approx(0.3)
    assert DriveState.BOOT in states and DriveState.IDLE in states and DriveState.ARMED in states
    if timing == "lockstep":
        assert result["sent"]["ENC_POS"] == 301
        assert result["received"]["DRV1_CMD"] == 300
    else:
        assert result["sent"]["ENC_POS"] + result["realtime"]["skipped_periods"] >= 290
        assert result["realtime"]["lag"]["p50_us"] is not None
