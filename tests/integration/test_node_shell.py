"""The controller node's shell (dadhil.node.loop) on a real bus with the real emulator process.

The supervisor's rules are tests/unit/test_supervisor.py's; these check what only
the shell can break: that what the core returns reaches the bus, also when the
core itself fails.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

import can
import pytest

from dadhil.config import load_scenario
from dadhil.node.kernel import S_K
from dadhil.node.loop import ControlLoop, LoopOptions
from dadhil.node.supervisor import Supervisor
from dadhil.protocol.codec import Codec
from dadhil.protocol.values import DriveMode

pytestmark = pytest.mark.integration


class Listener(threading.Thread):
    """A third node that records every drive command it sees."""

    def __init__(self, bus: can.BusABC, codec: Codec) -> None:
        super().__init__(daemon=True)
        self.bus = bus
        self.rx = codec.receiver(messages=["DRV1_CMD", "DRV2_CMD"])
        self.commands: list[tuple[float, str, float, DriveMode]] = []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is None or not self.rx.accepts(msg.arbitration_id):
                continue
            self.rx.reset()  # counters are the drives' business here
            name, (torque, mode) = self.rx.unpack(msg.arbitration_id, msg.data)
            self.commands.append((msg.timestamp, name, torque, DriveMode(mode)))


@pytest.mark.parametrize("path", ["reference", "kernel"])
def test_an_exception_in_the_update_step_still_disarms_the_drives(tmp_path, path):
    """The update step raises at 0.5 s: in the Python reference's controller step, or in
    the compiled cycle kernel's call (which takes the common cycle when it runs)."""
    base = tmp_path / "bus"
    base.mkdir(mode=0o700)
    env = {**os.environ, "DADHIL_UNIXCAN_DIR": str(base)}
    codec = Codec.load()
    scenario = load_scenario("paper").with_emulator(timing="lockstep")
    emu_json = tmp_path / "emulator.json"
    listen_bus = can.Bus(interface="unixcan", channel="shell", base_dir=str(base))
    listener = Listener(listen_bus, codec)
    listener.start()
    emu = subprocess.Popen(
        [sys.executable, "-m", "firmware_sim", "-i", "unixcan", "-c", "shell", "--scenario",
         "paper", "--timing", "lockstep", "--json", str(emu_json), "--log-level", "WARNING"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    bus = can.Bus(interface="unixcan", channel="shell", base_dir=str(base))
    try:
        options = LoopOptions.for_run(scenario, duration_s=2.0, encoder_timeout_ms=None)
        sup = Supervisor(scenario, options.supervisor, codec=codec, use_kernel=path == "kernel")
        failed_at: list[float] = []
        if path == "kernel":
            kernel = sup.kernel
            assert kernel is not None
            run = kernel.run

            def cycle(t: float, data: bytes, bus_time: float | None) -> bool:
                if kernel.I[S_K] >= 500:
                    failed_at.append(t)
                    raise ZeroDivisionError("a bug in the update step")
                return run(t, data, bus_time)

            kernel.run = cycle  # type: ignore[method-assign]
        else:
            step = sup.controller.step

            def update(t: float, counts: int | None) -> tuple[float, float]:
                if t >= 0.5:
                    failed_at.append(t)
                    raise ZeroDivisionError("a bug in the update step")
                return step(t, counts)

            sup.controller.step = update  # type: ignore[method-assign]
        loop = ControlLoop(bus, scenario, options, supervisor=sup)
        summary = loop.run()
    finally:
        bus.shutdown()
        emu.terminate()
        emu.wait(timeout=10)
        listener.stop.set()
        listener.join(timeout=2)
        listen_bus.shutdown()
    assert failed_at, "the update step never ran to 0.5 s: this test checks nothing"
    assert summary.safe_cause == "internal_error"
    assert (
        summary.cause is not None and "ZeroDivisionError: a bug in the update step" in summary.cause
    )
    assert summary.cycles == 500  # what ran before the bug is kept
    # The drives got their disarm on the bus, from the controller, not from a watchdog.
    after = [
        c for c in listener.commands if c[3] is DriveMode.DISABLE and c[0] >= loop.safe_wall - 1
    ]
    assert {c[1] for c in after} == {"DRV1_CMD", "DRV2_CMD"}
    emulator = json.loads(emu_json.read_text())
    to_idle = [tr for tr in emulator["transitions"] if tr["to"] == "IDLE" and tr["from"] == "ARMED"]
    assert {tr["drive"] for tr in to_idle} == {"DRV1", "DRV2"}, emulator["transitions"]
    assert all(tr["cause"] == "disable" for tr in to_idle), to_idle
