"""The real-time controller loop: read -> update -> write on every encoder frame.

This is the imperative shell around the pure controller of
:mod:`dadhil.control.controller`. Each cycle is driven by one ENC_POS frame and does
three things only: **read** (decode it with its E2E check), **update** (step the
same controller object ``dadhil sim`` uses), **write** (hand both drive commands
to the bus). Book-keeping (timestamps into preallocated arrays) is the only
other work in the cycle; the dashboard draws from another thread.

Phases, each visible in CTRL_HEARTBEAT's State:

1. ``INIT``: send DISABLE to both drives every cycle until both report IDLE.
2. ``READY``: enable them (torque mode, zero torque), wait for ARMED, then ramp
   the preload bias in over ``ramp_s`` while the rig's brake still holds the
   pendulum, and let it settle for ``settle_s``.
3. ``RUNNING``: the heartbeat announces it at once (the rig releases its brake
   on it) and the reference starts: cycle k is at t = k T.
4. ``STOPPING`` after the run time, or ``FAULT`` (the SAFE state): torques to
   zero and drives disabled at once, commands repeated on a timer whatever the
   encoder does, and an ESTOP when a drive still reports ARMED 50 ms later (or
   never confirms). SAFE is entered on an encoder timeout (3 periods), a drive
   FAULT, an E2E error burst, SIGINT or SIGTERM; the cause is kept for one line.

Time: all timestamps are ``time.perf_counter()`` (monotonic). Lost encoder
frames are learnt from the alive counter and coasted through, so the
controller's clock stays in step with the plant's. Latency is measured from the
moment ``recv`` returned the encoder frame to the moment the second command was
handed to the bus. A cycle is *missed* when the next encoder frame was already
on the bus (its bus timestamp) before the commands of the previous one went out.

Limits: one bus, one controller, Linux (``--rt`` uses SCHED_FIFO and CPU
affinity when permitted). The loop never raises for a bad frame: it counts it.
"""

from __future__ import annotations

import enum
import gc
import logging
import math
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from dadhil.config import Scenario
from dadhil.control.controller import Controller, build_controller
from dadhil.control.metrics import tracking_metrics
from dadhil.errors import DadhilError
from dadhil.protocol.codec import (
    Codec,
    ControllerState,
    CounterJumpError,
    DriveFault,
    DriveMode,
    DriveState,
    EstopReason,
    FrameError,
    Node,
)
from dadhil.protocol.encoder import counts_to_rad

log = logging.getLogger("dadhil.run")


class Phase(enum.Enum):
    INIT = "INIT"
    READY = "READY"
    RUNNING = "RUNNING"
    STOPPING = "STOPPING"
    SAFE = "SAFE"


_HEARTBEAT_STATE = {
    Phase.INIT: ControllerState.INIT,
    Phase.READY: ControllerState.READY,
    Phase.RUNNING: ControllerState.RUNNING,
    Phase.STOPPING: ControllerState.STOPPING,
    Phase.SAFE: ControllerState.FAULT,
}


@dataclass(frozen=True)
class LoopOptions:
    duration_s: float  # run time in RUNNING (reference time)
    ramp_s: float = 0.2  # preload ramp while the brake holds
    settle_s: float = 0.1  # hold after the ramp
    encoder_timeout_periods: float = 3.0
    start_timeout_s: float = 10.0  # the first ENC_POS must come within this (wall) time
    arm_timeout_s: float = 10.0  # drives ARMED this long after the first ENC_POS
    safe_window_s: float = 0.05  # drives must confirm the disarm within this
    e2e_burst: int = 5  # rejected frames ...
    e2e_window_s: float = 0.1  # ... within this window -> SAFE
    heartbeat_period_s: float = 0.1
    realtime: bool = False  # SCHED_FIFO + affinity
    cpu: int | None = None

    @classmethod
    def for_run(
        cls,
        scenario: Scenario,
        *,
        duration_s: float | None,
        timing: str,
        encoder_timeout_ms: float | None,
        realtime: bool = False,
        cpu: int | None = None,
        start_timeout_s: float = 10.0,
    ) -> LoopOptions:
        """Options of a command-line run: the scenario's duration unless one is given."""
        return cls(
            duration_s=scenario.duration_s if duration_s is None else duration_s,
            start_timeout_s=start_timeout_s,
            realtime=realtime,
            cpu=cpu,
            encoder_timeout_periods=encoder_timeout_periods(
                encoder_timeout_ms, scenario.period_s, timing
            ),
        )


NO_READING = int(np.iinfo(np.int64).min)  # CycleLog.counts of a cycle without a valid reading


@dataclass
class CycleLog:
    """Preallocated per-cycle records of the RUNNING phase (no allocation per cycle)."""

    capacity: int
    rx: np.ndarray = field(init=False)
    sent: np.ndarray = field(init=False)
    sent_wall: np.ndarray = field(init=False)  # time.time(), comparable to bus timestamps
    done_wall: np.ndarray = field(init=False)  # time.time() once both commands were out
    bus_ts: np.ndarray = field(init=False)
    counts: np.ndarray = field(init=False)
    k: np.ndarray = field(init=False)
    u: np.ndarray = field(init=False)
    tau1: np.ndarray = field(init=False)
    tau2: np.ndarray = field(init=False)
    disturbance: np.ndarray = field(init=False)
    n: int = 0

    def __post_init__(self) -> None:
        names = (
            "rx",
            "sent",
            "sent_wall",
            "done_wall",
            "bus_ts",
            "u",
            "tau1",
            "tau2",
            "disturbance",
        )
        for name in names:
            setattr(self, name, np.zeros(self.capacity))
        self.counts = np.zeros(self.capacity, dtype=np.int64)
        self.k = np.zeros(self.capacity, dtype=np.int64)

    def full(self) -> bool:
        return self.n >= self.capacity


@dataclass
class Dash:
    """What the dashboard shows; written by the loop, read by the drawing thread."""

    phase: str = "INIT"
    cycles: int = 0
    rate_hz: float = 0.0
    latency_p50_us: float = 0.0
    latency_p99_us: float = 0.0
    missed: int = 0
    error_rad: float = 0.0
    disturbance: float = 0.0
    tau1: float = 0.0
    tau2: float = 0.0
    drives: str = ""
    rejected: int = 0


def _percentile(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if values.size else float("nan")


class ControlLoop:
    """One controller on one bus; :meth:`run` returns the summary (with the SAFE cause)."""

    def __init__(
        self,
        bus: can.BusABC,
        scenario: Scenario,
        options: LoopOptions,
        controller: Controller | None = None,
        codec: Codec | None = None,
        peer_alive: Callable[[], bool] | None = None,
    ) -> None:
        self.bus = bus
        self.peer_alive = peer_alive  # e.g. "the emulator process still runs"
        self.scenario = scenario
        self.options = options
        self.codec = codec or Codec.load()
        self.controller = controller or build_controller(scenario)
        self.period = scenario.period_s
        self.dual = scenario.controller.drive == "dual"
        self.bias = scenario.controller.bias_nm if self.dual else 0.0
        self.rx = self.codec.receiver("CTRL", max_counter_jump=scenario.emulator.max_counter_jump)
        self._cmd1 = self.codec.encoder("DRV1_CMD", saturate=True)
        self._cmd2 = self.codec.encoder("DRV2_CMD", saturate=True)
        self._hb = self.codec.encoder("CTRL_HEARTBEAT")
        self._estop = self.codec.encoder("ESTOP")
        self._enc_id = self.codec.frame_id("ENC_POS")
        self._status_ids = {
            self.codec.frame_id("DRV1_STATUS"): 0,
            self.codec.frame_id("DRV2_STATUS"): 1,
        }
        self._estop_id = self.codec.frame_id("ESTOP")
        self._msg1 = can.Message(arbitration_id=self._cmd1.frame_id, is_extended_id=False, dlc=8)
        self._msg2 = can.Message(arbitration_id=self._cmd2.frame_id, is_extended_id=False, dlc=8)
        self.phase = Phase.INIT
        self.cause: str | None = None
        self.drive_state = [DriveState.BOOT, DriveState.BOOT]
        self.drive_fault = [DriveFault(0), DriveFault(0)]
        self.drive_seen = [False, False]
        n_run = math.ceil(options.duration_s / self.period) + 16
        self.log = CycleLog(n_run)
        self.dash = Dash()
        self.stop_requested: str | None = None
        self._rejects: deque[float] = deque()
        self._last_enc_rx: float | None = None
        self._first_enc_rx: float | None = None
        self._k_enc = 0  # cycles since the loop started (encoder counter based)
        self._k_run = 0  # cycles since RUNNING
        self._last_hb = -math.inf
        self._lost_frames = 0
        self._counter_gaps = 0
        self._estop_sent = False
        self._started_wall = time.perf_counter()
        self._safe_since: float | None = None
        self._armed_k = 0  # cycles since both drives reported ARMED (READY phase)
        self._safe_wall: float | None = None
        self._last_enc_wall: float | None = None
        self.result: dict[str, Any] = {}
        self._enc_counter = self.codec.counter_reader("ENC_POS")
        self._last_counter: int | None = None
        self._hb_cycles = max(1, round(options.heartbeat_period_s / self.period))

    # ------------------------------------------------------------------ writing

    def _send_commands(self, tau1: float, tau2: float, mode1: int, mode2: int) -> float:
        """Hand both commands to the bus; returns the wall time just before the second.

        That instant bounds when the cycle's commands were out: a peer that
        waits for both (lockstep) cannot answer before it.
        """
        m1, m2 = self._msg1, self._msg2
        m1.data = bytearray(self._cmd1.pack(tau1, mode1))
        m2.data = bytearray(self._cmd2.pack(tau2, mode2))
        self.bus.send(m1)
        wall = time.time()
        self.bus.send(m2)
        return wall

    def _send_heartbeat(self) -> None:
        data = self._hb.pack(int(_HEARTBEAT_STATE[self.phase]))
        self.bus.send(
            can.Message(arbitration_id=self._hb.frame_id, is_extended_id=False, data=data)
        )
        self._last_hb = time.perf_counter()

    def _send_estop(self, reason: EstopReason) -> None:
        data = self._estop.pack(int(Node.CTRL), int(reason))
        try:
            self.bus.send(
                can.Message(arbitration_id=self._estop.frame_id, is_extended_id=False, data=data),
                timeout=0.01,
            )
        except can.CanError as exc:
            log.warning("ESTOP could not be sent: %s", exc)
        self._estop_sent = True

    def _set_phase(self, phase: Phase) -> None:
        if phase is self.phase:
            return
        log.info("phase %s -> %s", self.phase.value, phase.value)
        self.phase = phase
        self.dash.phase = phase.value
        if phase is not Phase.SAFE:
            self._send_heartbeat()

    def enter_safe(self, cause: str) -> None:
        """Torques to zero and drives disabled now; the rest follows on the timer."""
        if self.phase is Phase.SAFE:
            return
        self.cause = self.cause or cause
        self._safe_wall = time.time()
        log.error("SAFE: %s", cause)
        self._set_phase(Phase.SAFE)
        self._safe_since = time.perf_counter()
        self._safe_send()

    def _safe_send(self) -> None:
        try:
            self._send_commands(0.0, 0.0, int(DriveMode.DISABLE), int(DriveMode.DISABLE))
            data = self._hb.pack(int(ControllerState.FAULT))
            self.bus.send(
                can.Message(arbitration_id=self._hb.frame_id, is_extended_id=False, data=data),
                timeout=0.01,
            )
        except can.CanError as exc:
            log.warning("disable commands could not be sent: %s", exc)

    # ------------------------------------------------------------------ reading

    def _on_reject(self, name: str, exc: FrameError, now: float) -> None:
        self.dash.rejected += 1
        window = self.options.e2e_window_s
        self._rejects.append(now)
        while self._rejects and self._rejects[0] < now - window:
            self._rejects.popleft()
        if len(self._rejects) >= self.options.e2e_burst and self.phase is not Phase.SAFE:
            self.enter_safe(
                f"E2E error burst: {len(self._rejects)} rejected frames within "
                f"{window * 1e3:.0f} ms (last: {type(exc).__name__} on {name})"
            )

    def _on_status(self, frame_id: int, index: int, data: bytes | bytearray) -> None:
        state, fault, _torque, _vel = self.rx.unpack(frame_id, data)[1]
        self.drive_state[index] = DriveState(state)
        self.drive_fault[index] = DriveFault(fault)
        self.drive_seen[index] = True
        if self.drive_state[index] is DriveState.FAULT and self.phase in (
            Phase.READY,
            Phase.RUNNING,
        ):
            self.enter_safe(f"DRV{index + 1} FAULT ({_fault_names(self.drive_fault[index])})")

    # ------------------------------------------------------------------- cycle

    def _cycle(self, counts: int | None, lost: int, rx_time: float, bus_ts: float) -> None:
        """One encoder frame: update and write, by phase."""
        opt = self.options
        ph = self.phase
        if ph is Phase.RUNNING:
            ctrl = self.controller
            for _ in range(lost):  # frames that never came: the drives held the command
                ctrl.coast(self._k_run * self.period)
                self._k_run += 1
            t = self._k_run * self.period
            tau1, tau2 = ctrl.step(t, counts)
            wall = self._send_commands(tau1, tau2, 1, 1 if self.dual else 0)
            sent = time.perf_counter()
            done_wall = time.time()
            lg = self.log
            i = lg.n
            if i < lg.capacity:
                lg.rx[i] = rx_time
                lg.sent[i] = sent
                lg.sent_wall[i] = wall
                lg.done_wall[i] = done_wall
                lg.bus_ts[i] = bus_ts
                lg.counts[i] = counts if counts is not None else NO_READING
                lg.k[i] = self._k_run
                lg.u[i] = ctrl.u
                lg.tau1[i] = tau1
                lg.tau2[i] = tau2
                lg.disturbance[i] = ctrl.disturbance
                lg.n = i + 1
            self._k_run += 1
            if t + self.period >= opt.duration_s - 1e-9:
                self._set_phase(Phase.STOPPING)
            return
        mode2 = 1 if self.dual else 0
        if ph is Phase.INIT:
            self._send_commands(0.0, 0.0, 0, 0)
            ready = (DriveState.IDLE, DriveState.ARMED)
            if self.drive_state[0] in ready and (not self.dual or self.drive_state[1] in ready):
                self._set_phase(Phase.READY)
                self._armed_k = 0
        elif ph is Phase.READY:
            armed = self.drive_state[0] is DriveState.ARMED and (
                not self.dual or self.drive_state[1] is DriveState.ARMED
            )
            if not armed:  # enable with zero torque; the ramp starts once both are ARMED
                self._send_commands(0.0, 0.0, 1, mode2)
            else:
                ramp_cycles = max(1, round(opt.ramp_s / self.period))
                settle_cycles = round(opt.settle_s / self.period)
                self._armed_k += 1
                b = self.bias * min(1.0, self._armed_k / ramp_cycles)
                self._send_commands(b, b if self.dual else 0.0, 1, mode2)
                if self._armed_k >= ramp_cycles + settle_cycles:
                    self._set_phase(Phase.RUNNING)
                    self._k_run = 0
        elif ph is Phase.STOPPING:
            self._send_commands(0.0, 0.0, 0, 0)

    # --------------------------------------------------------------------- run

    def run(self) -> dict[str, Any]:
        """Run to the end of the scenario or to SAFE and return the summary.

        A run that ended in SAFE has its cause in ``summary["cause"]`` (None
        otherwise); the caller decides how to exit. Nothing recorded is lost.
        """
        opt = self.options
        period = self.period
        enc_timeout = opt.encoder_timeout_periods * period
        rx = self.rx
        unpack_enc = rx.unpacker("ENC_POS")
        enc_id = self._enc_id
        status_ids = self._status_ids
        estop_id = self._estop_id
        bus = self.bus
        self._send_heartbeat()
        gc.collect()
        gc.freeze()
        gc.disable()
        stopping_cycles = 0
        try:
            while True:
                now = time.perf_counter()
                if self.stop_requested and self.phase not in (Phase.SAFE, Phase.STOPPING):
                    self.enter_safe(self.stop_requested)
                if self.phase is Phase.SAFE:
                    if self._safe_step(now):
                        break
                    wait = period
                else:
                    if self.phase is Phase.STOPPING:
                        stopping_cycles += 1
                        if stopping_cycles > 3:
                            break
                    if now - self._last_hb >= 2.0 * opt.heartbeat_period_s:
                        self._send_heartbeat()  # fallback while no encoder frames come
                    if self._last_enc_rx is not None:
                        # Declared only when the bus has nothing queued (below): a frame
                        # that waits in our queue while this process was not scheduled
                        # is late, not missing.
                        wait = max(0.0, self._last_enc_rx + enc_timeout - now) + 1e-4
                    else:
                        if self.peer_alive is not None and not self.peer_alive():
                            self.enter_safe("the emulator process exited before its first frame")
                            continue
                        if now - self._started_wall > opt.start_timeout_s:
                            self.enter_safe(
                                f"no ENC_POS frame within {opt.start_timeout_s:g} s: "
                                "is the emulator or rig on this bus?"
                            )
                            continue
                        wait = 0.05
                    first = self._first_enc_rx
                    if (
                        self.phase in (Phase.INIT, Phase.READY)
                        and first is not None
                        and now - first > opt.arm_timeout_s
                    ):
                        states = ", ".join(
                            f"DRV{i + 1} {s.name if self.drive_seen[i] else 'silent'}"
                            for i, s in enumerate(self.drive_state)
                        )
                        self.enter_safe(
                            f"drives not armed within {opt.arm_timeout_s:g} s of the first "
                            f"encoder frame ({states})"
                        )
                        continue
                msg = bus.recv(wait)
                if msg is None:
                    last = self._last_enc_rx
                    now = time.perf_counter()
                    if (
                        last is not None
                        and now - last > enc_timeout
                        and self.phase not in (Phase.INIT, Phase.SAFE)
                    ):
                        self.enter_safe(
                            f"encoder timeout: no valid ENC_POS for {(now - last) * 1e3:.1f} ms "
                            f"({opt.encoder_timeout_periods:g} periods)"
                        )
                    continue
                rx_time = time.perf_counter()
                fid = msg.arbitration_id
                if fid == enc_id:
                    data = msg.data
                    try:
                        counts, _vel, _status = unpack_enc(data)
                    except FrameError as exc:
                        self._on_reject("ENC_POS", exc, rx_time)
                        lost = 0
                        if isinstance(exc, CounterJumpError):
                            lost = self._frames_lost(data)
                        self._enc_tick(rx_time)
                        if self.phase is not Phase.SAFE:
                            self._cycle(None, lost, rx_time, msg.timestamp)
                            self._after_cycle()
                        continue
                    lost = self._frames_lost(data)
                    self._enc_tick(rx_time)
                    if self.phase is not Phase.SAFE:
                        self._cycle(counts, lost, rx_time, msg.timestamp)
                        self._after_cycle()
                elif fid in status_ids:
                    try:
                        self._on_status(fid, status_ids[fid], msg.data)
                    except FrameError as exc:
                        self._on_reject("DRVx_STATUS", exc, rx_time)
                elif fid == estop_id:
                    try:
                        _name, vals = rx.unpack(fid, msg.data)
                    except FrameError as exc:
                        self._on_reject("ESTOP", exc, rx_time)
                        continue
                    if vals[0] != int(Node.CTRL):
                        self.enter_safe(
                            f"ESTOP from {Node(vals[0]).name} ({EstopReason(vals[1]).name})"
                        )
        except KeyboardInterrupt:
            self.enter_safe("interrupted (SIGINT)")
            while not self._safe_step(time.perf_counter()):
                msg = bus.recv(period)
                if msg is not None and msg.arbitration_id in status_ids:
                    try:
                        fid = msg.arbitration_id
                        self._on_status(fid, status_ids[fid], msg.data)
                    except FrameError:
                        pass
        finally:
            gc.enable()
            gc.unfreeze()
        self.result = self.summary()
        return self.result

    def _safe_step(self, now: float) -> bool:
        """Repeat the disarm every period; ESTOP if unconfirmed. True when SAFE is complete."""
        assert self._safe_since is not None
        self._safe_send()
        confirmed = all(
            (not self.drive_seen[i]) or self.drive_state[i] is not DriveState.ARMED
            for i in range(2)
        ) and any(self.drive_seen)
        elapsed = now - self._safe_since
        if elapsed >= self.options.safe_window_s:
            if not confirmed and not self._estop_sent:
                log.error(
                    "drives did not confirm the disarm within %.0f ms: ESTOP",
                    self.options.safe_window_s * 1e3,
                )
                self._send_estop(EstopReason.FAULT)
            return True
        return False

    def _enc_tick(self, rx_time: float) -> None:
        if self._first_enc_rx is None:
            self._first_enc_rx = rx_time
        self._last_enc_rx = rx_time
        self._last_enc_wall = time.time()
        self._k_enc += 1

    def _after_cycle(self) -> None:
        """Heartbeat every ``heartbeat_period_s`` of encoder cycles (plant time, not wall).

        Counting cycles keeps the heartbeat in step with the plant in lockstep
        mode too, where wall time and plant time differ; it goes out after the
        commands, so it never delays them.
        """
        if self._k_enc % self._hb_cycles == 0 and self.phase is not Phase.SAFE:
            self._send_heartbeat()

    def _frames_lost(self, data: bytes | bytearray) -> int:
        """ENC_POS frames lost before this one (its CRC checked), from the alive counter."""
        counter = self._enc_counter(data)
        last = self._last_counter
        self._last_counter = counter
        if last is None:
            return 0
        lost = max(0, (counter - last) % 16 - 1)
        if lost:
            self._counter_gaps += 1
        self._lost_frames += lost
        return lost

    # ----------------------------------------------------------------- results

    def summary(self) -> dict[str, Any]:
        lg = self.log
        n = lg.n
        sc = self.scenario
        out: dict[str, Any] = {
            "scenario": sc.name,
            "drive": sc.controller.drive,
            "observer": sc.controller.observer,
            "rate_hz": sc.loop.rate_hz,
            "cycles": n,
            "phase": self.phase.value,
            "cause": self.cause,
            "lost_encoder_frames": self._lost_frames,
            "sequence_gaps": self._counter_gaps,
            "rejected": self.rx.stats.by_reason(),
            "estop_sent": self._estop_sent,
            "safe_entered_wall": self._safe_wall,
            "last_encoder_wall": self._last_enc_wall,
        }
        if n:
            lat = (lg.sent[:n] - lg.rx[:n]) * 1e6
            # From the frame's bus timestamp (kernel receive time on SocketCAN, the
            # sender's send time on unixcan): includes any time it waited in our queue.
            lat_bus = (lg.done_wall[:n] - lg.bus_ts[:n]) * 1e6
            # Missed: the next frame was on the bus before this cycle's commands went out.
            missed = int(np.sum(lg.bus_ts[1:n] < lg.sent_wall[: n - 1]))
            enc_iv = np.diff(lg.rx[:n]) * 1e6
            limit_us = self.options.encoder_timeout_periods * self.period * 1e6
            cmd_iv = np.diff(lg.sent[:n]) * 1e6
            per_us = self.period * 1e6
            counts = lg.counts[:n]
            valid = counts != NO_READING
            t = lg.k[:n] * self.period
            ref = np.array([self.controller.reference(tk)[0] for tk in t])  # type: ignore[attr-defined]
            theta = np.array(
                [counts_to_rad(int(c), sc.encoder.counts_per_rev) for c in counts[valid]]
            )
            amplitude = abs(sc.reference.amplitude_rad) if sc.reference.kind != "constant" else 0.0
            events = [ev.time_s for ev in sc.disturbances if ev.time_s < self.options.duration_s]
            out.update(
                tracking_metrics(
                    t[valid], theta - ref[valid], reference_amplitude=amplitude, events=events
                )
            )
            out.update(
                {
                    "latency_p50_us": _percentile(lat, 50),
                    "latency_p99_us": _percentile(lat, 99),
                    "latency_max_us": float(np.max(lat)),
                    "latency_from_bus_p50_us": _percentile(lat_bus, 50),
                    "latency_from_bus_p99_us": _percentile(lat_bus, 99),
                    "latency_from_bus_max_us": float(np.max(lat_bus)),
                    "missed_cycles": missed,
                    "missed_fraction": missed / n,
                    "enc_interval_p50_us": _percentile(enc_iv, 50),
                    "enc_interval_max_us": float(np.max(enc_iv)) if enc_iv.size else 0.0,
                    "enc_gaps_over_3_periods": int(np.sum(enc_iv > 3e6 * self.period)),
                    "encoder_timeout_us": limit_us,
                    "enc_jitter_p99_us": _percentile(np.abs(enc_iv - per_us), 99),
                    "cmd_interval_p50_us": _percentile(cmd_iv, 50),
                    "cmd_jitter_p99_us": _percentile(np.abs(cmd_iv - per_us), 99),
                    "duration_s": float(t[-1] + self.period) if n else 0.0,
                }
            )
        return out


def _fault_names(fault: DriveFault) -> str:
    names = [f.name for f in DriveFault if f.value and fault & f and f.name]
    return "|".join(names) if names else "no fault bit"


def encoder_timeout_periods(timeout_ms: float | None, period_s: float, timing: str) -> float:
    """The encoder timeout in periods: 3 by default (DESIGN.md), or ``timeout_ms``.

    In lockstep the emulator only answers our commands, so wall-clock silence
    means a slow machine, not a dead encoder: the default there is 10 s.
    """
    if timeout_ms is not None:
        if timeout_ms <= 0:
            raise DadhilError(f"--encoder-timeout-ms {timeout_ms:g}: must be positive")
        return timeout_ms * 1e-3 / period_s
    return 3.0 if timing == "realtime" else 10.0 / period_s


def apply_realtime(cpu: int | None) -> list[str]:
    """SCHED_FIFO and CPU affinity where permitted; returns warnings for what was not."""
    warnings: list[str] = []
    try:
        prio = min(50, os.sched_get_priority_max(os.SCHED_FIFO))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except (PermissionError, OSError, AttributeError) as exc:
        warnings.append(f"--rt: SCHED_FIFO not permitted ({exc}); running with normal priority")
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except (OSError, AttributeError) as exc:
            warnings.append(f"--rt: CPU affinity {cpu} not permitted ({exc})")
    return warnings


def install_signal_handlers(loop: ControlLoop) -> Callable[[], None]:
    """SIGINT and SIGTERM ask the loop to go SAFE; returns a function restoring the old ones."""
    old = {}

    def handler(signum: int, _frame: Any) -> None:
        loop.stop_requested = f"stopped by {signal.Signals(signum).name}"

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, handler)

    def restore() -> None:
        for sig, h in old.items():
            signal.signal(sig, h)

    return restore


def run_dashboard(loop: ControlLoop, stop: threading.Event) -> threading.Thread:
    """A rich live view refreshed at 4 Hz from another thread (never inside the cycle)."""
    from rich.console import Console
    from rich.live import Live
    from rich.table import Table

    console = Console(stderr=True)

    def render() -> Table:
        d = loop.dash
        lg = loop.log
        n = lg.n
        if n > 10:
            lat = (lg.sent[max(0, n - 2000) : n] - lg.rx[max(0, n - 2000) : n]) * 1e6
            d.latency_p50_us = _percentile(lat, 50)
            d.latency_p99_us = _percentile(lat, 99)
            span = lg.rx[n - 1] - lg.rx[max(0, n - 1000)]
            d.rate_hz = (min(n, 1000) - 1) / span if span > 0 else 0.0
            d.tau1, d.tau2 = float(lg.tau1[n - 1]), float(lg.tau2[n - 1])
            d.disturbance = float(lg.disturbance[n - 1])
            d.error_rad = loop.controller.error
        d.cycles = n
        d.drives = "  ".join(f"DRV{i + 1} {loop.drive_state[i].name}" for i in range(2))
        t = Table(title=f"dadhil run: {loop.scenario.name}", show_header=False)
        t.add_row("phase", d.phase)
        t.add_row("drives", d.drives)
        t.add_row("cycles / rate", f"{d.cycles}  {d.rate_hz:7.1f} Hz")
        t.add_row("latency p50 / p99", f"{d.latency_p50_us:6.0f} / {d.latency_p99_us:6.0f} us")
        t.add_row("rejected frames", str(d.rejected))
        t.add_row("tracking error (est.)", f"{d.error_rad * 1e3:8.3f} mrad")
        t.add_row("disturbance estimate", f"{d.disturbance:8.3f} rad/s^2")
        t.add_row("torques", f"{d.tau1:7.4f}  {d.tau2:7.4f} N m")
        return t

    def body() -> None:
        with Live(render(), console=console, refresh_per_second=4, transient=True) as live:
            while not stop.wait(0.25):
                live.update(render())

    thread = threading.Thread(target=body, name="dashboard", daemon=True)
    thread.start()
    return thread


def open_bus(interface: str, channel: str, bitrate: int | None, **kwargs: Any) -> can.BusABC:
    """A python-can bus, or one clear error naming the interface and channel."""
    try:
        args: dict[str, Any] = {"interface": interface, "channel": channel, **kwargs}
        if bitrate:
            args["bitrate"] = bitrate
        return can.Bus(**args)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        from dadhil.errors import BusError

        raise BusError(f"cannot open CAN bus -i {interface} -c {channel}: {exc}") from None


def run_controller(
    bus: can.BusABC,
    scenario: Scenario,
    options: LoopOptions,
    *,
    dashboard: bool = False,
    peer_alive: Callable[[], bool] | None = None,
) -> ControlLoop:
    """Run one controller on ``bus`` with signal handling and the optional dashboard.

    Returns the finished loop: ``.result`` is the summary, ``.log`` the per-cycle
    records, ``.cause`` why it went SAFE (None after a clean run).
    """
    loop = ControlLoop(bus, scenario, options, peer_alive=peer_alive)
    if options.realtime:
        for w in apply_realtime(options.cpu):
            print(f"dadhil: warning: {w}", file=sys.stderr)
    restore = install_signal_handlers(loop)
    old_switch = sys.getswitchinterval()
    stop = threading.Event()
    thread = None
    if dashboard:
        sys.setswitchinterval(1e-4)  # the drawing thread must yield the GIL to the loop fast
        thread = run_dashboard(loop, stop)
    try:
        loop.run()
        return loop
    finally:
        stop.set()
        if thread is not None:
            thread.join(timeout=1.0)
        sys.setswitchinterval(old_switch)
        restore()
