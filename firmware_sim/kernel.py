"""The rig's common period compiled: a numba kernel over state arrays (docs/design.md §5.5).

What it is for
    :class:`~firmware_sim.rig.Rig` is the reference: clear Python, every case.
    :class:`RigKernel` does the *common* case of the same events in compiled code
    (numba, ``cache=True``; the compiled half is :mod:`firmware_sim.kernel_core`):
    integration to a command's arrival or to the boundary (the one plant step,
    :func:`firmware_sim.plant.advance`, and the lockstep period of
    :class:`~firmware_sim.plant.PeriodStepper`), the encoder sample, ENC_POS and
    DRVx_STATUS (values, alive counter, CRC), the frame faults ``drop`` and
    ``corrupt_crc`` both ways, ``encoder_offset`` and ``encoder_noise``, and a
    received DRVx_CMD or CTRL_HEARTBEAT (DLC, CRC, counter, range; applied to a
    drive that does not change state). ``tests/unit/test_emulator_kernel.py``
    holds it to the reference bit for bit, frame by frame.

One owner at a time
    While :attr:`RigKernel.engaged`, the arrays own the rig's period state: the
    sub-step, the status schedule, the limit flags, the alive counters, the
    DRVx_CMD / CTRL_HEARTBEAT E2E state, the encoder's velocity window, the
    lockstep command delay, the release request and the positions in the random
    streams (drawn ahead in batches, rewound exactly on hand-over). The drives'
    objects and the counts of frames sent are written through (a drive's state
    never changes in the kernel), so they are always current. Anything else (a
    state change, a rejected frame, ESTOP, a timer due, a delay, counter freeze,
    stuck encoder or bus silence window, a drive fault injection, the odrive
    profile) makes the kernel refuse *before* it changes anything (a received
    frame: right after its fate was drawn); :meth:`RigKernel.disengage` writes
    the state back and the reference runs. The rig engages again a few periods on.

Turning it off
    ``DADHIL_EMULATOR_KERNEL=0`` in the environment, or ``Rig(..., kernel=False)``.
"""

from __future__ import annotations

import math
import os
from collections import deque
from typing import Any

import numpy as np

from dadhil.protocol import crc
from dadhil.protocol.codegen import raw_bounds
from dadhil.protocol.frame import Frame
from firmware_sim.kernel_core import (
    DRAWS,
    F_APPLIED,
    F_ARMEDAT,
    F_BOOT,
    F_CMDWD,
    F_COUNT_RAD,
    F_CPR,
    F_DT,
    F_DT_DRV,
    F_GEAR,
    F_HBWD,
    F_LASTCMD,
    F_LASTHB,
    F_LASTVALID,
    F_LOAD,
    F_NOISE,
    F_POL,
    F_SIZE,
    F_TIMEOUT,
    F_TORQUE,
    F_VHI,
    F_VLO,
    HANDOVER,
    I_CORR,
    I_CROSS_END,
    I_DELAY,
    I_DFLT,
    I_DROP,
    I_DST,
    I_EVERY,
    I_HIST_HEAD,
    I_HIST_N,
    I_J,
    I_JREL,
    I_LIM,
    I_LOCKSTEP,
    I_MAXJUMP,
    I_NEXT_STATUS,
    I_NFAULT,
    I_NRNG,
    I_NSUB,
    I_REL_ASKED,
    I_RELMODE,
    I_REST,
    I_RXLAST,
    I_RXOK,
    I_SIZE,
    I_STEPPER,
    I_TXC,
    KINDS,
    MAX_SIG,
    MSG_NAMES,
    NEED_DRAWS,
    OK,
    REFUSE,
    REL_ARMED,
    REL_RUNNING,
    REL_START,
    RX_NAMES,
    TX_NAMES,
    blocked,
    k_advance,
    k_boundary,
    k_receive,
    k_step,
)

__all__ = ["KERNEL_ENV", "RigKernel", "kernel_enabled"]

KERNEL_ENV = "DADHIL_EMULATOR_KERNEL"
"""Environment variable: ``0`` turns the compiled kernel off (the reference runs alone)."""


def kernel_enabled() -> bool:
    """The default of ``Rig(kernel=None)``: on unless ``DADHIL_EMULATOR_KERNEL=0``."""
    return os.environ.get(KERNEL_ENV, "1").strip().lower() not in ("0", "false", "no", "off")


# ---------------------------------------------------------------- the Python side


class RigKernel:
    """The compiled common case of one :class:`~firmware_sim.rig.Rig` (see the module doc).

    The rig calls :meth:`advance_to`, :meth:`step`, :meth:`boundary` and
    :meth:`receive` while :attr:`engaged`; each returns None (:meth:`step`: False)
    when it handed the event to the reference: then the kernel is disengaged and
    the rig's objects are current. :meth:`engage` takes the state over again when
    :meth:`can_engage`; :meth:`disengage` gives it back (the rig's ``summary`` and
    ``withdraw`` do).
    """

    def __init__(self, rig: Any) -> None:  # a Rig (which imports this module)
        self.rig = rig
        self.engaged = False
        self.ki = np.zeros(I_SIZE, dtype=np.int64)
        self.kf = np.zeros(F_SIZE)
        codec_specs = {name: rig.codec_spec(name) for name in MSG_NAMES}
        self.mi = np.zeros((len(MSG_NAMES), 7 + 6 * MAX_SIG), dtype=np.int64)
        self.mf = np.zeros((len(MSG_NAMES), 4 * MAX_SIG))
        for m, name in enumerate(MSG_NAMES):
            spec = codec_specs[name]
            row = self.mi[m]
            register = crc.crc8_update(crc.INIT, crc.data_id_bytes(spec.frame_id))
            row[:7] = (
                spec.frame_id,
                spec.length,
                spec.crc_byte,
                spec.counter.start,
                spec.counter.length,
                len(spec.fields),
                register,
            )
            for q, field in enumerate(spec.fields):
                sig = spec.signals[field]
                kind = 0 if sig.is_identity else (2 if sig.offset else 1)
                lo, hi = raw_bounds(sig)
                row[7 + 6 * q : 13 + 6 * q] = (sig.start, sig.length, sig.signed, kind, lo, hi)
                self.mf[m, 4 * q : 4 * q + 4] = (sig.scale, sig.offset, sig.minimum, sig.maximum)
        plan = rig.plan
        faults = plan.faults
        self.ft = np.zeros((max(1, len(faults)), 7))
        # Random streams: 0 the encoder's noise, then one per fault that draws here.
        self._streams: list[tuple[np.random.Generator, float | None]] = [
            (rig.encoder._noise, rig.encoder._noise_sd)
        ]
        for f, fault in enumerate(faults):
            end = math.inf if fault.duration_s == 0.0 else fault.start_s + fault.duration_s
            stream = -1
            if fault.kind in ("drop", "corrupt_crc") or (
                fault.kind == "encoder_noise" and fault.value > 0
            ):
                stream = len(self._streams)
                sd = fault.value if fault.kind == "encoder_noise" else None
                self._streams.append((plan._rngs[f], sd))
            message = MSG_NAMES.index(fault.message) if fault.message in MSG_NAMES else -1
            self.ft[f] = (
                KINDS.index(fault.kind),
                message,
                fault.start_s,
                end,
                fault.probability,
                fault.value,
                stream,
            )
        self.rb = np.zeros((len(self._streams), DRAWS))
        self.rpos = np.zeros(len(self._streams), dtype=np.int64)
        self._states: list[Any] = [None for _ in self._streams]
        window = rig.encoder._hist.maxlen or 1
        self.hist = np.zeros((2, window), dtype=np.int64)
        self.out = np.zeros((len(TX_NAMES), 8), dtype=np.uint8)
        self.meta = np.zeros((len(TX_NAMES), 2), dtype=np.int64)
        self.buf = np.zeros(64, dtype=np.uint8)
        self._tx_ids = [rig.tx_id(name) for name in TX_NAMES]
        self.rx_ids = {rig.tx_id(name): r for r, name in enumerate(RX_NAMES)}
        self.accepted = dict.fromkeys(RX_NAMES, 0)  # by the kernel, over the run
        ki, kf = self.ki, self.kf
        ki[I_NFAULT] = len(faults)
        ki[I_NRNG] = len(self._streams)
        ki[I_MAXJUMP] = rig.receiver.max_counter_jump
        ki[I_LOCKSTEP] = rig.lockstep
        ki[I_NSUB] = rig.n_sub
        ki[I_EVERY] = rig.status_every
        ki[I_RELMODE] = {"start": REL_START, "running": REL_RUNNING, "armed": REL_ARMED}[
            rig.release_mode
        ]
        kf[F_DT] = rig.dt
        kf[F_POL : F_POL + 2] = rig.polarity
        kf[F_GEAR] = rig.gear
        timing = rig.drives[0].timing if rig.drives else None
        if timing is not None:
            kf[F_BOOT] = timing.boot_delay_s
            kf[F_CMDWD] = timing.command_watchdog_s
            kf[F_HBWD] = timing.heartbeat_watchdog_s
        kf[F_TIMEOUT : F_TIMEOUT + 3] = [rig.e2e_timeout(name) for name in RX_NAMES]
        enc = rig.encoder
        kf[F_NOISE] = enc._noise_sd
        kf[F_COUNT_RAD] = enc._count_rad
        kf[F_VLO], kf[F_VHI] = enc._vel_lo, enc._vel_hi
        kf[F_CPR] = enc.cpr
        self.retry_j = 0
        self.hand_overs = 0  # times the reference took the state back (for tests, benchmarks)

    # ------------------------------------------------------------ hand-over

    def can_engage(self) -> bool:
        """Is the rig's state one the kernel carries (native drives, nothing held)?"""
        rig = self.rig
        if rig.axes or rig.j < self.retry_j:
            return False
        if rig.fates._sent or rig.fates._received or rig.plan._stuck or rig._frozen:
            return False
        if rig.stepper is None and rig.lockstep and rig.j_release is not None:
            return False
        s = rig.scenario_time
        return not blocked(self.ki, self.ft, s)

    def engage(self) -> None:
        """Take the rig's period state into the arrays (the rig's objects go stale)."""
        rig, ki, kf = self.rig, self.ki, self.kf
        ki[I_J] = rig.j
        ki[I_JREL] = -1 if rig.j_release is None else rig.j_release
        ki[I_NEXT_STATUS] = rig._next_status_j
        ki[I_LIM], ki[I_LIM + 1] = rig._limits
        for m, name in enumerate(TX_NAMES):
            ki[I_TXC + m] = rig._tx[name].counter
        for r, name in enumerate(RX_NAMES):
            ki[I_RXLAST + r] = rig.receiver.e2e_state(name)[0]
            ki[I_RXOK + r] = 0
            kf[F_LASTVALID + r] = rig._last_valid.get(name, math.nan)
        ki[I_DROP : I_DROP + 6] = 0
        ki[I_CORR : I_CORR + 6] = 0
        ki[I_REL_ASKED] = rig._release_asked
        ki[I_CROSS_END] = rig._crossings_at_end is not None
        for i, drive in enumerate(rig.drives):
            self._load_drive(i, drive)
        hist = rig.encoder._hist
        ki[I_HIST_HEAD] = 0
        ki[I_HIST_N] = len(hist)
        for k, (j, c) in enumerate(hist):
            self.hist[0, k], self.hist[1, k] = j, c
        stepper = rig.stepper
        ki[I_STEPPER] = stepper is not None
        if stepper is not None:
            ki[I_DELAY], ki[I_REST] = stepper.delay_steps, stepper.rest
            kf[F_APPLIED], kf[F_APPLIED + 1] = stepper.applied
        kf[F_LOAD] = rig.load
        for r in range(len(self._streams)):
            self._draw_ahead(r)
        self.engaged = True

    def _load_drive(self, i: int, drive: Any) -> None:
        ki, kf = self.ki, self.kf
        ki[I_DST + i] = int(drive.state)
        ki[I_DFLT + i] = int(drive.faults)
        kf[F_TORQUE + i] = drive.torque_nm
        kf[F_LASTCMD + i] = drive._last_command
        kf[F_LASTHB + i] = drive._last_heartbeat
        kf[F_ARMEDAT + i] = drive._armed_at
        kf[F_DT_DRV + i] = drive._t

    def _draw_ahead(self, r: int) -> None:
        rng, sd = self._streams[r]
        self._states[r] = rng.bit_generator.state
        self.rb[r] = rng.random(DRAWS) if sd is None else rng.normal(0.0, sd, DRAWS)
        self.rpos[r] = 0

    def _rewind(self, r: int) -> None:
        """Put stream ``r`` where the draws used so far leave it (as if drawn one by one)."""
        rng, sd = self._streams[r]
        rng.bit_generator.state = self._states[r]
        used = int(self.rpos[r])
        if used:
            if sd is None:
                rng.random(used)
            else:
                rng.normal(0.0, sd, used)

    def disengage(self) -> None:
        """Write the arrays' state back into the rig's objects; the reference owns it now."""
        if not self.engaged:
            return
        self.engaged = False
        rig, ki, kf = self.rig, self.ki, self.kf
        rig.j = int(ki[I_J])
        rig._next_status_j = int(ki[I_NEXT_STATUS])
        rig._limits[0], rig._limits[1] = int(ki[I_LIM]), int(ki[I_LIM + 1])
        for m, name in enumerate(TX_NAMES):
            if name in rig._tx:
                rig._tx[name].reset(int(ki[I_TXC + m]))
        for r, name in enumerate(RX_NAMES):
            _last, accepted = rig.receiver.e2e_state(name)  # its count: self.accepted's
            rig.receiver.set_e2e_state(name, int(ki[I_RXLAST + r]), accepted)
            self.accepted[name] += int(ki[I_RXOK + r])
            last = float(kf[F_LASTVALID + r])
            if math.isnan(last):
                rig._last_valid.pop(name, None)
            else:
                rig._last_valid[name] = last
        for m, name in enumerate(MSG_NAMES):
            for what, base in (("dropped", I_DROP), ("corrupted", I_CORR)):
                if ki[base + m]:
                    per = rig.plan.counts.setdefault(what, {})
                    per[name] = per.get(name, 0) + int(ki[base + m])
        rig._release_asked = bool(ki[I_REL_ASKED])
        size = self.hist.shape[1]
        head = int(ki[I_HIST_HEAD])
        hist: deque[tuple[int, int]] = rig.encoder._hist
        hist.clear()
        for k in range(int(ki[I_HIST_N])):
            slot = (head + k) % size
            hist.append((int(self.hist[0, slot]), int(self.hist[1, slot])))
        if rig.stepper is not None:
            rig.stepper.applied = (float(kf[F_APPLIED]), float(kf[F_APPLIED + 1]))
        for r in range(len(self._streams)):
            self._rewind(r)

    def hand_over(self) -> None:
        """Disengage for an event of the reference's; engage again a few periods on."""
        self.hand_overs += self.engaged
        self.disengage()
        self.retry_j = self.rig.j + 4 * self.rig.n_sub

    # ------------------------------------------------------------ events

    def advance_to(self, j_target: int) -> list[Frame] | None:
        if k_advance(self.ki, self.kf, self.rig.x, self.rig.p, j_target) != OK:
            self.hand_over()
            return None
        self.rig.j = j_target if j_target > self.rig.j else self.rig.j
        return []

    def step(self) -> bool:
        """The lockstep period up to its boundary; False: handed over (nothing done)."""
        if k_step(self.ki, self.kf, self.rig.x, self.rig.p) != OK:
            self.hand_over()
            return False
        self.rig.j = int(self.ki[I_J])
        return True

    def boundary(self, s: float) -> list[Frame] | None:
        rig = self.rig
        self.kf[F_LOAD] = rig.load
        while True:
            n = k_boundary(
                self.ki, self.kf, rig.x, rig.p, self.mi, self.mf, self.ft, self.rb,
                self.rpos, self.hist, s, self.out, self.meta,
            )  # fmt: skip
            if n != NEED_DRAWS:
                break
            self._draw_more()
        if n < 0:
            self.hand_over()
            return None
        out = self.out
        frames = []
        last, sent = rig._last_packed, rig.sent
        for k in range(n):
            m, counter = self.meta[k]
            frame = Frame(self._tx_ids[m], out[k].tobytes())
            frames.append(frame)
            name = TX_NAMES[m]
            last[name] = (frame, int(counter))
            sent[name] += 1
        return frames

    def _draw_more(self) -> None:
        for r in range(len(self._streams)):
            if self.rpos[r] >= DRAWS:
                self._draw_ahead(r)

    def receive(self, frame_id: int, data: bytes) -> bool | None:
        """Rig.receive while engaged; None: not the kernel's frame (the reference takes it)."""
        r = self.rx_ids.get(frame_id)
        if r is None:
            return None
        rig = self.rig
        s = rig.scenario_time
        while True:
            code = k_receive(
                self.ki, self.kf, self.mi, self.mf, self.ft, self.rb, self.rpos, r, data, s,
                self.buf,
            )  # fmt: skip
            if code != NEED_DRAWS:
                break
            self._draw_more()
        if code == REFUSE:
            self.hand_over()
            return None
        if r < 2:
            rig.pair[r] = True
        if code == HANDOVER:
            payload = self.buf[: len(data)].tobytes()
            self.hand_over()
            rig._deliver(RX_NAMES[r], frame_id, payload)
        elif code == OK:
            kf = self.kf
            for i, drive in enumerate(rig.drives):
                if r == i or r == 2:
                    drive.torque_nm = float(kf[F_TORQUE + i])
                    drive._last_command = float(kf[F_LASTCMD + i])
                    drive._last_heartbeat = float(kf[F_LASTHB + i])
                    drive._t = float(kf[F_DT_DRV + i])
        return r < 2
