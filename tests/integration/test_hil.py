"""The controller loop against the real emulator process, as the HIL demo runs it."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from privileges import fifo_permitted, memory_lock_permitted, needs_fifo, unprivileged

from dadhil.app.hil import HilOptions, run_hil
from dadhil.app.sim import simulate
from dadhil.config import load_scenario
from dadhil.errors import DadhilError
from dadhil.protocol.codec import Codec
from dadhil.protocol.encoder import quantize
from dadhil.protocol.values import DriveFault, DriveState

pytestmark = pytest.mark.integration

PY = sys.executable


def test_lockstep_hil_matches_offline_simulation():
    sc = load_scenario("paper")
    res = run_hil(HilOptions(scenario=sc.with_emulator(timing="lockstep")))
    assert res.cause is None, res.cause
    lg = res.log
    n = lg.n
    sim = simulate(sc)
    assert n == len(sim.t)
    assert np.array_equal(lg.k[:n], np.arange(n))
    expected = np.array([quantize(th, sc.encoder.counts_per_rev) for th in sim.theta])
    diff = np.abs(lg.counts[:n] - expected)
    # The same plant, controller and timing: equal within the encoder's quantization.
    assert diff.max() <= 1, f"worst {diff.max()} counts at k={int(diff.argmax())}"
    metrics = res.summary.loop.metrics
    assert metrics["rmse_rad"] == pytest.approx(sim.metrics["rmse_rad"], rel=0.02)
    assert metrics["recovery_time_s"] is not None
    assert res.summary.loop.phase == "STOPPED"
    # The controller's CPU per RUNNING cycle, the emulator's per period (>0: or unmeasured).
    loop, emulator = res.summary.loop, res.summary.emulator
    assert loop.cpu_per_cycle_us is not None and 0 < loop.cpu_per_cycle_us < 1e5
    # The compiled cycle ran all but the reference's own (the heartbeat's, the first).
    assert loop.kernel_cycles is not None and loop.kernel_cycles >= 0.95 * n
    assert emulator is not None and emulator.cpu_per_period_us is not None
    assert emulator.cpu_per_period_us > 0
    assert emulator.scheduling is not None and emulator.scheduling.policy == "SCHED_OTHER"
    # In this process the loop ran as the host permits, and left it as it was.
    assert loop.scheduling is not None
    assert loop.scheduling.realtime == fifo_permitted()
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def _start_emulator(
    env: dict[str, str], channel: str, rt: Any, *extra: str
) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [PY, "-m", "firmware_sim", "-i", "unixcan", "-c", channel, "--scenario", "paper",
         "--release", "running", "--log-level", "WARNING", *rt.rate_args, *extra],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip


def _start_controller(
    env: dict[str, str], channel: str, out: Path, rt: Any, *extra: str
) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [PY, "-m", "dadhil", "run", "-i", "unixcan", "-c", channel, "--scenario", "paper",
         "--duration", "30", "--quiet", "--json", str(out), *rt.rate_args, *extra],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


@pytest.fixture
def bus_env(tmp_path):
    base = tmp_path / "bus"
    base.mkdir(mode=0o700)
    return {**os.environ, "DADHIL_UNIXCAN_DIR": str(base)}, base


def _wait_running(bus: can.BusABC, codec: Codec, timeout: float = 15.0) -> None:
    """Until both drives report ARMED and the controller's heartbeat says RUNNING."""
    rx = codec.receiver(None)
    armed = [False, False]
    running = False
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = bus.recv(0.1)
        if msg is None:
            continue
        try:
            name, value = rx.decode(msg.arbitration_id, msg.data)
        except Exception:
            continue
        if name in ("DRV1_STATUS", "DRV2_STATUS"):
            armed[name == "DRV2_STATUS"] = value.state is DriveState.ARMED
        elif name == "CTRL_HEARTBEAT":
            running = value.state.name == "RUNNING"
        if all(armed) and running:
            return
    raise AssertionError(f"never RUNNING with both drives ARMED (armed={armed})")


FLOOD = """
import sys, time, can
bus = can.Bus(interface="unixcan", channel=sys.argv[1])
ids = [0x555, 0x123, 0x7FF]  # IDs the controller does not read
msgs = [can.Message(arbitration_id=i, is_extended_id=False, data=bytes(8)) for i in ids]
end = time.monotonic() + float(sys.argv[2])
n = 0
while time.monotonic() < end:
    bus.send(msgs[n % 3])
    n += 1
    if n % 4 == 0:
        time.sleep(0.0001)  # about 20,000 frames/s
bus.shutdown()
"""


def _kill_emulator_once(
    env, base, channel: str, out: Path, rt: Any, *extra: str, flood: bool = False
) -> tuple[float, int, str, dict]:
    codec = Codec.load()
    listener = can.Bus(interface="unixcan", channel=channel, base_dir=str(base))
    emu = _start_emulator(env, channel, rt)
    ctrl = _start_controller(env, channel, out, rt, *extra)
    flooder = None
    try:
        # A host stall may stop it before RUNNING: kill anyway, the loop below retries.
        with contextlib.suppress(AssertionError):
            _wait_running(listener, codec, rt.timeout(15))
        _drain(listener, 0.05)  # read what queued up before leaving the bus
        listener.shutdown()
        if flood:
            flooder = subprocess.Popen([PY, "-c", FLOOD, channel, "10"], env=env)
            time.sleep(0.3)
        emu.kill()
        killed = time.time()
        emu.wait()
        _, err = ctrl.communicate(timeout=rt.timeout(20))
    finally:
        for p in (emu, ctrl, flooder):
            if p is not None and p.poll() is None:
                p.kill()
    return killed, ctrl.returncode, err, json.loads(out.read_text())


def _drain(bus: can.BusABC, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        bus.recv(0.01)


def test_emulator_killed_puts_controller_in_safe(bus_env, tmp_path, rt):
    """A smoke test of the shell: the 3-period rule itself is tests/unit/test_supervisor.py's."""
    env, base = bus_env
    killed, code, err, summary = _kill_emulator_once(env, base, "k1", tmp_path / "run.json", rt)
    assert code == 1
    assert "encoder timeout" in err.strip().splitlines()[-1]
    assert summary["safe_cause"] == "encoder_timeout"
    # This shared VM stalls processes for milliseconds at times (README): a stall before
    # the kill trips the same timeout early, which still is the event's reaction.
    if summary["safe_entered_wall"] >= killed:
        assert summary["cycles"] > 10  # what it recorded before the fault is kept
        assert summary["safe_entered_wall"] - killed < 0.1


def test_a_flood_of_other_frames_does_not_delay_the_encoder_timeout(bus_env, tmp_path, rt):
    """20,000 frames/s of IDs the controller does not read while the encoder dies."""
    env, base = bus_env
    killed, code, err, summary = _kill_emulator_once(
        env, base, "fl", tmp_path / "run.json", rt, "--encoder-timeout-ms", "25", flood=True
    )
    assert code == 1
    assert summary["safe_cause"] == "encoder_timeout", err
    if summary["safe_entered_wall"] >= killed:  # not tripped early by a host stall
        # Today's figure before the fix: 44-52 ms. The timeout is 25 ms; the rest is
        # the last frame's age at the kill (up to a period) and scheduling on this VM.
        assert summary["safe_entered_wall"] - killed < 0.034 + rt.period_s


def test_controller_killed_drives_disarm_by_watchdog(bus_env, tmp_path, rt):
    env, base = bus_env
    codec = Codec.load()
    listener = can.Bus(interface="unixcan", channel="k2", base_dir=str(base))
    emu = _start_emulator(env, "k2", rt)
    # Tolerant of host stalls (this VM stalls up to ~80 ms at times): this test is about
    # the drives' watchdog, not the encoder's, so a stall while arming must not end it SAFE.
    ctrl = _start_controller(env, "k2", tmp_path / "run.json", rt, "--encoder-timeout-ms", "500")
    try:
        try:
            _wait_running(listener, codec, rt.timeout(15))
        except AssertionError as e:
            ctrl.kill()
            _, err = ctrl.communicate(timeout=10)
            raise AssertionError(f"{e}; controller said: {err.strip()[-600:]}") from None
        ctrl.kill()
        killed = time.monotonic()
        ctrl.wait()
        rx = codec.receiver(None)
        faults: dict[int, float] = {}
        while time.monotonic() - killed < 2.0 and len(faults) < 2:
            msg = listener.recv(0.1)
            if msg is None:
                continue
            try:
                name, value = rx.decode(msg.arbitration_id, msg.data)
            except Exception:
                continue
            if name in ("DRV1_STATUS", "DRV2_STATUS") and value.state is DriveState.FAULT:
                assert value.fault & DriveFault.TIMEOUT
                faults.setdefault(1 if name == "DRV1_STATUS" else 2, time.monotonic() - killed)
    finally:
        listener.shutdown()
        for p in (emu, ctrl):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                p.wait(timeout=10)
    assert set(faults) == {1, 2}, "both drives must disarm by their command watchdog"
    # 50 ms watchdog (seen at the emulator's next period), then at most one 10 ms status
    # period before it shows (plus scheduling).
    assert max(faults.values()) < 0.05 + 2 * rt.period_s + 0.01 + 0.1


def _leftovers(marker: str) -> list[str]:
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if marker in cmdline and "firmware_sim" in cmdline:
            found.append(cmdline)
    return found


def _hil(tmp_path: Path, rt: Any, *args: str) -> subprocess.Popen[str]:
    """``dadhil hil`` in realtime at the rate this host holds (``rt``, tests/conftest.py)."""
    tmp = tmp_path / "tmp"
    tmp.mkdir(exist_ok=True)
    env = {**os.environ, "TMPDIR": str(tmp)}
    # 50 ms: this shared VM stalls processes for milliseconds at times (README); these
    # tests are about clean-up and drive faults, not the 3-period encoder timeout.
    return subprocess.Popen(
        [PY, "-m", "dadhil", "hil", "--quiet", "--encoder-timeout-ms", "50", *rt.rate_args,
         *args],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def test_hil_leaves_no_process_or_socket(tmp_path, rt):
    p = _hil(tmp_path, rt, "--duration", "1", "--json", str(tmp_path / "h.json"))
    _, err = p.communicate(timeout=rt.timeout(60))
    # 1: a host stall longer than the drives' 50 ms watchdog (README) ended it in SAFE;
    # the subject here is what is left behind, which must be nothing either way.
    assert p.returncode in (0, 1), err
    data = json.loads((tmp_path / "h.json").read_text())
    for key in ("rmse_rad", "rmse_steady_rad", "settling_time_s", "recovery_time_s",
                "latency_p50_us", "latency_p99_us", "missed_cycles", "cycles"):  # fmt: skip
        assert key in data
    # 1 s: every period a cycle, or coasted (frames lost, or periods the emulator skipped
    # in a host stall: realtime, the controller's time is the plant's).
    periods = data["cycles"] + data["lost_encoder_frames"] + data["skipped_encoder_periods"]
    assert periods >= round(rt.rate_hz) or (p.returncode == 1 and data["cause"]), data
    # Over the controller's run the preloaded dual drive holds its meshes, unless the
    # host stalled the emulator (skipped periods: the drives held stale commands).
    if p.returncode == 0 and data["emulator"]["realtime"]["skipped_periods"] == 0:
        assert data["gap_crossings"] == 0, data["emulator"]["gap_crossings_per_mesh"]
    assert list((tmp_path / "tmp").iterdir()) == []
    assert _leftovers(str(tmp_path)) == []


@pytest.mark.parametrize("after_s", [0.2, 1.2])
def test_hil_ctrl_c_at_any_moment_cleans_up(tmp_path, after_s, rt):
    p = _hil(tmp_path, rt, "--duration", "20")
    time.sleep(after_s)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=rt.timeout(30))
    assert p.returncode in (1, 130, -signal.SIGINT)  # SAFE, or interrupted while starting
    # The signal was acted on, whenever it came: SAFE "stopped by SIGINT", dadhil's own
    # "interrupted", or (a slow host: 0.2 s is still the interpreter's own start, its site
    # import) CPython's fatal KeyboardInterrupt before any of dadhil ran.
    acted = ("SIGINT" in err, "interrupted" in err, "KeyboardInterrupt" in err)
    assert p.returncode == -signal.SIGINT or any(acted), err
    assert list((tmp_path / "tmp").iterdir()) == []
    time.sleep(0.2)
    assert _leftovers(str(tmp_path)) == []


def test_drive_fault_mid_run_ends_in_safe_naming_it(tmp_path, rt):
    p = _hil(
        tmp_path, rt, "--duration", "5", "--fault", "drive_fault:drive=1,start_s=1.0,fault=OVERTEMP"
    )
    _, err = p.communicate(timeout=rt.timeout(60))
    assert p.returncode == 1
    last = err.strip().splitlines()[-1]
    assert "DRV1 FAULT (OVERTEMP)" in last


def test_emulator_that_dies_at_start_is_reported_at_once():
    started = time.monotonic()
    opts = HilOptions(load_scenario("paper"), duration_s=1.0, emulator_args=("--spin-us=5000",))
    res = run_hil(opts)
    assert time.monotonic() - started < 30  # not the 120 s start timeout
    assert res.cause is not None
    assert "emulator process exited" in res.cause and "--spin-us" in res.cause


def test_a_hil_killed_with_sigkill_is_cleaned_up_by_the_next_start(tmp_path, rt):
    p = _hil(tmp_path, rt, "--duration", "20")
    tmp = tmp_path / "tmp"
    deadline = time.monotonic() + rt.timeout(30)
    while time.monotonic() < deadline and not list(tmp.glob("dadhil-hil-*")):
        time.sleep(0.05)
    time.sleep(0.5)
    p.kill()
    p.wait()
    left = list(tmp.glob("dadhil-hil-*"))
    assert left, "no run directory was left behind: this test checks nothing"
    # Someone else's directory, and a link with a dead PID's name, are never touched.
    other = tmp / "dadhil-hil-1-keep"
    other.mkdir()
    link = tmp / "dadhil-hil-999999-link"
    link.symlink_to(tmp_path)
    q = _hil(tmp_path, rt, "--duration", "0.5")
    q.communicate(timeout=rt.timeout(60))
    assert not any(path.exists() for path in left)
    assert other.exists()  # PID 1 lives
    assert link.is_symlink() and tmp_path.exists()
    time.sleep(0.2)
    assert _leftovers(str(tmp_path)) == []


def _hil_json(tmp_path: Path, rt: Any, *extra: str, preexec: Any = None) -> tuple[str, dict]:
    out = tmp_path / "hil.json"
    done = subprocess.run(
        [PY, "-m", "dadhil", "hil", "--duration", "1", "--quiet", "--json", str(out),
         *rt.rate_args, *extra],
        capture_output=True, text=True, timeout=rt.timeout(120), preexec_fn=preexec,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    return done.stderr, json.loads(out.read_text())


@needs_fifo
def test_hil_runs_both_nodes_fifo_by_default_and_says_so(tmp_path, rt):
    err, summary = _hil_json(tmp_path, rt)
    assert "warning" not in err
    for node in (summary["scheduling"], summary["emulator"]["scheduling"]):
        assert (node["policy"], node["priority"]) == ("SCHED_FIFO", 45)
        assert node["memory_locked"] == memory_lock_permitted()
    assert summary["cpu_per_cycle_us"] > 0 and summary["emulator"]["cpu_per_period_us"] > 0
    _, off = _hil_json(tmp_path, rt, "--rt-priority", "0")
    assert off["scheduling"]["policy"] == off["emulator"]["scheduling"]["policy"] == "SCHED_OTHER"


def test_hil_where_fifo_is_refused_runs_on_with_one_warning(tmp_path, rt):
    err, summary = _hil_json(tmp_path, rt, preexec=unprivileged)
    warnings = [line for line in err.splitlines() if "warning" in line]
    assert len(warnings) == 1, err
    assert warnings[0].startswith("dadhil: warning: real-time settings (the default): SCHED_FIFO")
    assert "ulimit -r 45" in warnings[0]
    for node in (summary["scheduling"], summary["emulator"]["scheduling"]):
        assert node["policy"] == "SCHED_OTHER" and not node["memory_locked"]
    assert summary["phase"] == "STOPPED" and summary["cycles"] > 0


def test_run_hil_refuses_a_fifo_spin_that_never_sleeps_before_anything_starts(tmp_path):
    spin = HilOptions(scenario=load_scenario("paper"), bus_kwargs={"busy_poll_us": 900.0})
    with pytest.raises(DadhilError, match=r"--spin-us 900: with SCHED_FIFO .* at most 50% of"):
        run_hil(spin)
