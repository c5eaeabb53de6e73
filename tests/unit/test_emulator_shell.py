"""The emulator shell in-process on python-can's virtual bus (no fileno: the reader thread)."""

from __future__ import annotations

import dataclasses
import json
import os
import resource
import signal
import subprocess
import sys
import threading

import can
import pytest

from dadhil.bus.realtime import Scheduling
from dadhil.config import load_scenario
from dadhil.protocol.codec import Codec
from dadhil.protocol.values import DriveMode, DriveState
from firmware_sim.__main__ import main
from firmware_sim.emulator import Emulator
from firmware_sim.summary import EmulatorSummary

CODEC = Codec.load()

# The keys of the --json object, in order: the contract with the HIL parent and the tests.
SUMMARY_KEYS = [
    "scenario", "timing", "seed", "stop_reason", "period_s", "plant_step_s",
    "plant_time_s", "released_at_s", "sent", "received", "rejected", "rejected_by_reason",
    "ignored_frames", "watchdog_trips", "fault_trips", "drives", "faults_injected",
    "transitions", "backlash_half_gap_rad", "gap_crossings_per_mesh",
    "send_errors", "wall_s", "cpu_s", "cpu_fraction", "cpu_per_period_us",
]  # fmt: skip
REALTIME_KEYS = [
    "epoch_t0", "lag", "late_sends", "late_threshold_us", "skipped_periods", "spin_us",
]  # fmt: skip


@pytest.mark.parametrize("timing", ["lockstep", "realtime"])
def test_emulator_runs_on_a_bus_without_fileno(timing):
    channel = f"shell-{timing}"
    emu_bus = can.Bus(interface="virtual", channel=channel)
    client = can.Bus(interface="virtual", channel=channel)
    emulator = Emulator(
        load_scenario("paper"), CODEC, emu_bus, timing=timing, duration_s=0.3, release="start"
    )
    results: list[EmulatorSummary] = []
    runner = threading.Thread(target=lambda: results.append(emulator.run()), daemon=True)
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
    (result,) = results
    assert result.stop_reason == "duration reached"
    assert result.rig.plant_time_s == pytest.approx(0.3)
    assert DriveState.BOOT in states and DriveState.IDLE in states and DriveState.ARMED in states
    assert {d.state for d in result.rig.drives.values()} == {DriveState.ARMED}
    if timing == "lockstep":
        assert result.rig.sent["ENC_POS"] == 301
        assert result.rig.received["DRV1_CMD"] == 300
        assert result.realtime is None
    else:
        assert result.realtime is not None
        assert result.rig.sent["ENC_POS"] + result.realtime.skipped_periods >= 290
        assert result.realtime.lag.p50_us is not None
    # The JSON form: today's keys, and back to the same summary through JSON text.
    data = result.to_dict()
    keys = SUMMARY_KEYS + (["realtime"] if timing == "realtime" else [])
    assert list(data) == keys
    if timing == "realtime":
        assert list(data["realtime"]) == REALTIME_KEYS
        assert list(data["realtime"]["lag"]) == ["p50_us", "p99_us", "max_us", "mean_us"]
    assert EmulatorSummary.from_dict(json.loads(json.dumps(data))) == result
    assert EmulatorSummary.from_dict(data).to_dict() == data
    periods = round(result.rig.plant_time_s / result.period_s)
    assert result.cpu_per_period_us == pytest.approx(result.cpu_s / periods * 1e6)


def test_summary_from_dict_names_the_bad_key():
    summary = Emulator(
        load_scenario("paper"), CODEC, can.Bus(interface="virtual", channel="keys")
    ).summary()
    assert EmulatorSummary.from_dict(summary.to_dict()) == summary  # before any run too
    assert summary.gap_crossings == 0 and summary.stop_reason == "stopped"
    data = summary.to_dict()
    del data["received"]
    with pytest.raises(ValueError, match="emulator summary: received: missing"):
        EmulatorSummary.from_dict(data)
    data = summary.to_dict()
    data["rejected"]["DRV1_CMD"]["crc"] = "3"
    with pytest.raises(ValueError, match=r"rejected\.DRV1_CMD\.crc: expected an integer"):
        EmulatorSummary.from_dict(data)
    data = summary.to_dict()
    data["drives"]["DRV2"]["state"] = "ASLEEP"
    with pytest.raises(ValueError, match=r"drives\.DRV2\.state: expected a drive state"):
        EmulatorSummary.from_dict(data)
    with pytest.raises(ValueError, match="expected a JSON object"):
        EmulatorSummary.from_dict([])
    # What the host granted: last, only when the shell said; back through JSON text.
    granted = dataclasses.replace(summary, scheduling=Scheduling("SCHED_FIFO", 45, True, (0, 1)))
    data = granted.to_dict()
    assert list(data)[-1] == "scheduling" and "scheduling" not in summary.to_dict()
    assert EmulatorSummary.from_dict(json.loads(json.dumps(data))) == granted
    data["scheduling"]["memory_locked"] = "yes"
    with pytest.raises(ValueError, match=r"scheduling\.memory_locked: expected true or false"):
        EmulatorSummary.from_dict(data)


def test_sigterm_stops_a_run_cleanly_and_the_old_handler_comes_back(tmp_path):
    caught: list[int] = []

    def ours(signum: int, frame: object) -> None:
        caught.append(signum)

    previous = signal.signal(signal.SIGTERM, ours)
    out = tmp_path / "summary.json"
    listener = can.Bus(interface="virtual", channel="sigterm")

    def kill_once_running() -> None:
        listener.recv(60)  # the first ENC_POS: the stop handlers are in place
        os.kill(os.getpid(), signal.SIGTERM)

    killer = threading.Thread(target=kill_once_running, daemon=True)
    try:
        killer.start()
        argv = ["-i", "virtual", "-c", "sigterm", "--release", "start", "--json", str(out)]
        status = main([*argv, "--duration", "30"])  # the duration only bounds a failure
        after = signal.getsignal(signal.SIGTERM)
    finally:
        killer.join(5)
        listener.shutdown()
        signal.signal(signal.SIGTERM, previous)
    assert status == 0
    assert caught == []  # the emulator's handler took the signal
    assert after is ours  # and gave the old one back
    summary = EmulatorSummary.from_dict(json.loads(out.read_text()))
    assert summary.stop_reason == "SIGTERM"
    assert summary.timing == "realtime" and summary.rig.plant_time_s < 30


# Signals that interrupt the frame source's short waits, their handler outlasting the
# wait (as the emulator's own SIGTERM handler can on a stalled host). In a child
# process, so that a wait that never returns is a failed test, not a hung run.
_SIGNALLED_WAITS = """
import os, signal, threading, time
import can
from firmware_sim.emulator import _FrameSource

source = _FrameSource(can.Bus(interface="virtual", channel="signalled"), -1)
signal.signal(signal.SIGUSR1, lambda signum, frame: time.sleep(0.002))

def signaller():
    for _ in range(300):
        time.sleep(0.003)
        os.kill(os.getpid(), signal.SIGUSR1)

threading.Thread(target=signaller, daemon=True).start()
end, waits = time.monotonic() + 1.2, 0
while time.monotonic() < end:
    source.wait(0.0004)
    waits += 1
source.close()
print(waits)
"""


def test_a_signal_during_a_short_wait_never_hangs_the_frame_source():
    """CPython 3.11's SimpleQueue.get(timeout) waits forever when a signal handler
    runs past its deadline: it hung a SIGTERM-stopped realtime run in CI."""
    res = subprocess.run(
        [sys.executable, "-c", _SIGNALLED_WAITS], capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 0, res.stderr
    assert int(res.stdout) > 100  # it did wait, many times


@pytest.mark.parametrize("fifo", [True, False])
def test_under_fifo_every_period_sleeps_even_when_the_spin_fills_it(fifo):
    """A spin of 99.9 % of the period leaves no time to sleep before it: under SCHED_FIFO
    (as the shell reports it) each period still blocks in the kernel once (docs/design.md
    §5.4), counted as the loop thread's voluntary context switches; without FIFO it need not."""
    bus = can.Bus(interface="virtual", channel=f"fifo-sleep-{fifo}")
    emulator = Emulator(
        load_scenario("paper"), CODEC, bus, duration_s=0.2, release="start", spin_s=0.999e-3
    )
    if fifo:  # the label the shell sets once granted; this thread stays SCHED_OTHER
        emulator.scheduling = Scheduling("SCHED_FIFO", 45, False, (0,))
    switches: list[tuple[int, EmulatorSummary]] = []

    def run() -> None:
        before = resource.getrusage(resource.RUSAGE_THREAD).ru_nvcsw
        summary = emulator.run()
        switches.append((resource.getrusage(resource.RUSAGE_THREAD).ru_nvcsw - before, summary))

    runner = threading.Thread(target=run)
    runner.start()
    runner.join(30)
    bus.shutdown()
    ((n, summary),) = switches
    assert summary.realtime is not None
    # The periods the loop ran (a host stall skips some: they have no loop of their own).
    periods = round(0.2 / emulator.rig.period) - summary.realtime.skipped_periods
    assert periods > 20  # or this test checks nothing
    if fifo:
        assert n >= periods
    else:
        assert n < periods / 2  # or this test checks nothing: the spin alone never sleeps
