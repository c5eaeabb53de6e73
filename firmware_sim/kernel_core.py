"""The compiled half of :mod:`firmware_sim.kernel`: layouts of its state arrays, numba code.

Each ``k_*`` function is one event of :class:`~firmware_sim.rig.Rig` (``advance_to``,
``step_period`` up to its boundary, ``boundary`` after its scenario events, ``receive``)
over the arrays :class:`~firmware_sim.kernel.RigKernel` keeps, written as the reference
does it, operation for operation, so that the results are equal to the bit. It refuses
(returns a negative code) before it changes anything when the event is not the common
case. Compiled with ``cache=True`` (numba's cache directory follows ``NUMBA_CACHE_DIR``).
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np

from dadhil.protocol import crc
from dadhil.protocol.values import ControllerState, DriveFault, DriveMode, DriveState
from firmware_sim.plant import advance

# Messages of the kernel, in this order (row of the layout tables, column of the counts).
TX_NAMES = ("ENC_POS", "DRV1_STATUS", "DRV2_STATUS")
RX_NAMES = ("DRV1_CMD", "DRV2_CMD", "CTRL_HEARTBEAT")
MSG_NAMES = TX_NAMES + RX_NAMES
MAX_SIG = 6
DRAWS = 1024  # random values drawn ahead per stream

# Fault kinds by code (FaultConfig.kind).
KINDS = (
    "drop",
    "delay",
    "corrupt_crc",
    "counter_freeze",
    "encoder_stuck",
    "encoder_noise",
    "encoder_offset",
    "drive_fault",
    "backlash_growth",
    "bus_silence",
)
K_DROP, K_DELAY, K_CORRUPT, K_FREEZE, K_STUCK, K_NOISE, K_OFFSET = range(7)
K_SILENCE = 9

# ki: integer state.
I_J, I_JREL, I_NEXT_STATUS, I_LIM = 0, 1, 2, 3  # I_LIM, +1
I_TXC = 5  # +3 alive counters of TX_NAMES
I_SENT = 8  # +3 (unused: the rig's counts are written through)
I_RXLAST = 11  # +3 last accepted counters of RX_NAMES
I_RXOK = 14  # +3 accepted by the kernel since the last hand-over
I_DST, I_DFLT = 17, 19  # +2 drive state, latched fault bits
I_REL_ASKED, I_HIST_N, I_HIST_HEAD = 21, 22, 23
I_DROP, I_CORR = 24, 30  # +6 counts by message (MSG_NAMES)
I_LOCKSTEP, I_STEPPER, I_DELAY, I_REST, I_NSUB, I_EVERY = 36, 37, 38, 39, 40, 41
I_MAXJUMP, I_RELMODE, I_CROSS_END, I_NFAULT, I_NRNG = 42, 43, 44, 45, 46
I_SIZE = 48
# kf: float state and constants.
F_LOAD, F_DT, F_POL, F_GEAR = 0, 1, 2, 4  # F_POL, +1
F_TORQUE, F_LASTCMD, F_LASTHB, F_ARMEDAT, F_DT_DRV = 5, 7, 9, 11, 13  # +2 each
F_LASTVALID, F_TIMEOUT = 15, 18  # +3 each, by RX_NAMES (NaN: no valid frame yet)
F_BOOT, F_CMDWD, F_HBWD, F_NOISE, F_COUNT_RAD, F_VLO, F_VHI, F_CPR = range(21, 29)
F_APPLIED = 29  # +2
F_SIZE = 32
# Codes a kernel call returns.
OK, REFUSE, NEED_DRAWS, DROPPED, HANDOVER = 0, -1, -2, -3, -4
REL_START, REL_RUNNING, REL_ARMED = 0, 1, 2

_BOOT, _IDLE, _ARMED, _FAULT = (int(s) for s in DriveState)
_RUNNING = int(ControllerState.RUNNING)
_CLAMP = int(DriveFault.CLAMP)
_TORQUE, _DISABLE = int(DriveMode.TORQUE), int(DriveMode.DISABLE)
_TOL = 1e-9  # firmware_sim.drive.TIME_TOLERANCE_S
_TWO_PI = 2.0 * math.pi
_TABLE = np.array(crc.TABLE, dtype=np.int64)


# ---------------------------------------------------------------- compiled parts


@numba.njit(cache=True)
def _deadline(ki: Any, kf: Any, i: int) -> float:
    """DriveFirmware.next_deadline of drive ``i``."""
    st = ki[I_DST + i]
    if st == _BOOT:
        return kf[F_BOOT]
    if st == _ARMED:
        command = kf[F_LASTCMD + i] + kf[F_CMDWD]
        heartbeat = max(kf[F_LASTHB + i], kf[F_ARMEDAT + i]) + kf[F_HBWD]
        return min(command, heartbeat)
    return math.inf


@numba.njit(cache=True)
def _timer_by(ki: Any, kf: Any, j_hi: int) -> bool:
    """Could a drive timer fire, or split the integration, at or before sub-step ``j_hi``?"""
    dt = kf[F_DT]
    for i in range(2):
        d = _deadline(ki, kf, i)
        if d == math.inf:
            continue
        if d == -math.inf or d <= j_hi * dt + _TOL or math.ceil(d / dt - 1e-6) <= j_hi:
            return True
    return False


@numba.njit(cache=True)
def _tick_fires(ki: Any, kf: Any, i: int, t: float) -> bool:
    """Would DriveFirmware.tick(t) of drive ``i`` move it (or complain of time going back)?"""
    if t < kf[F_DT_DRV + i] - _TOL:
        return True
    st = ki[I_DST + i]
    if st == _BOOT:
        return t >= kf[F_BOOT] - _TOL
    if st != _ARMED:
        return False
    command = kf[F_LASTCMD + i] + kf[F_CMDWD]
    heartbeat = max(kf[F_LASTHB + i], kf[F_ARMEDAT + i]) + kf[F_HBWD]
    if t >= command - _TOL and command <= heartbeat:
        return True
    return t >= heartbeat - _TOL


@numba.njit(cache=True)
def _active(ft: Any, f: int, s: float) -> bool:
    return s >= ft[f, 2] and s < ft[f, 3]


@numba.njit(cache=True)
def blocked(ki: Any, ft: Any, s: float) -> bool:
    """Is a fault the kernel leaves to the reference active at ``s`` (delay, freeze, ...)?"""
    if s < 0:
        return False
    for f in range(ki[I_NFAULT]):
        kind = int(ft[f, 0])
        if kind in (K_DELAY, K_FREEZE, K_STUCK, K_SILENCE) and _active(ft, f, s):
            return True
    return False


@numba.njit(cache=True)
def _short_of_draws(ki: Any, rpos: Any) -> bool:
    for r in range(ki[I_NRNG]):  # noqa: SIM110 (a loop numba compiles plainly)
        if rpos[r] >= DRAWS:
            return True
    return False


@numba.njit(cache=True)
def _draw(rb: Any, rpos: Any, r: int) -> float:
    v = rb[r, rpos[r]]
    rpos[r] += 1
    return v


@numba.njit(cache=True)
def _fate(ki: Any, ft: Any, rb: Any, rpos: Any, m: int, s: float) -> int:
    """FaultPlan.frame_fate of a frame of message ``m``: 0 clean, 1 drop, 2 corrupt."""
    if s < 0:
        return 0
    drop = False
    corrupt = False
    for f in range(ki[I_NFAULT]):
        kind = int(ft[f, 0])
        if int(ft[f, 1]) != m or kind not in (K_DROP, K_CORRUPT):
            continue
        if not _active(ft, f, s):
            continue
        if _draw(rb, rpos, int(ft[f, 6])) < ft[f, 4]:
            if kind == K_DROP:
                drop = True
            else:
                corrupt = True
    if drop:
        ki[I_DROP + m] += 1
        return 1
    if corrupt:
        ki[I_CORR + m] += 1
        return 2
    return 0


@numba.njit(cache=True)
def _crc(mi: Any, m: int, data: Any) -> int:
    reg = mi[m, 6]
    cb = mi[m, 2]
    for k in range(mi[m, 1]):
        if k != cb:
            reg = _TABLE[reg ^ data[k]]
    return reg ^ 0xFF


@numba.njit(cache=True)
def _pack(ki: Any, mi: Any, mf: Any, m: int, values: Any, out: Any, n: int) -> None:
    """MessageEncoder.pack (saturating) of TX message ``m`` into ``out[n]``."""
    payload = 0
    for q in range(mi[m, 5]):
        base = 7 + 6 * q
        v = values[q]
        lo, hi = mf[m, 4 * q + 2], mf[m, 4 * q + 3]
        if not (lo <= v <= hi):
            v = lo if v < lo else hi
        kind = mi[m, base + 3]
        if kind == 0:
            raw = round(v)
        elif kind == 1:
            raw = round(v / mf[m, 4 * q])
        else:
            raw = round((v - mf[m, 4 * q + 1]) / mf[m, 4 * q])
        length = mi[m, base + 1]
        payload |= (raw & ((1 << length) - 1)) << mi[m, base]
    c = ki[I_TXC + m]
    payload |= c << mi[m, 3]
    ki[I_TXC + m] = (c + 1) & 15
    length = mi[m, 1]
    for k in range(length):
        out[n, k] = (payload >> (8 * k)) & 255
    cb = mi[m, 2]
    out[n, cb] = _crc(mi, m, out[n])


@numba.njit(cache=True)
def _transmit(
    ki: Any, mi: Any, mf: Any, ft: Any, rb: Any, rpos: Any, m: int, s: float, values: Any,
    out: Any, meta: Any, n: int,
) -> int:  # fmt: skip
    """Rig._transmit: pack, draw the frame's fate, count it; the frames so far."""
    counter = ki[I_TXC + m]
    _pack(ki, mi, mf, m, values, out, n)
    fate = _fate(ki, ft, rb, rpos, m, s)
    if fate == 1:
        return n
    if fate == 2:
        cb = mi[m, 2]
        out[n, cb] ^= 0xFF
    meta[n, 0] = m
    meta[n, 1] = counter
    return n + 1


@numba.njit(cache=True)
def _output(ki: Any, kf: Any, i: int) -> float:
    return kf[F_TORQUE + i] if ki[I_DST + i] == _ARMED else 0.0


@numba.njit(cache=True)
def k_advance(ki: Any, kf: Any, x: Any, p: Any, j_target: int) -> int:
    """Rig.advance_to(j_target) when no timer is due on the way."""
    j = ki[I_J]
    if _timer_by(ki, kf, max(j, j_target)):
        return REFUSE
    if j_target > j:
        if ki[I_JREL] >= 0:
            cmd1 = kf[F_POL] * _output(ki, kf, 0)
            cmd2 = kf[F_POL + 1] * _output(ki, kf, 1)
            advance(x, p, cmd1, cmd2, kf[F_LOAD], j_target - j)
            ki[I_LIM] |= int(x[15])
            ki[I_LIM + 1] |= int(x[16])
        ki[I_J] = j_target
    return OK


@numba.njit(cache=True)
def k_step(ki: Any, kf: Any, x: Any, p: Any) -> int:
    """Rig.step_period up to its boundary, when the release is not due now."""
    if ki[I_JREL] < 0:
        mode = ki[I_RELMODE]
        if mode == REL_RUNNING:
            if ki[I_REL_ASKED]:
                return REFUSE
        elif ki[I_DST] == _ARMED or ki[I_DST + 1] == _ARMED:
            return REFUSE
    if ki[I_STEPPER]:
        cmd1 = kf[F_POL] * _output(ki, kf, 0)
        cmd2 = kf[F_POL + 1] * _output(ki, kf, 1)
        load = kf[F_LOAD]
        delay, rest = ki[I_DELAY], ki[I_REST]
        if delay:
            advance(x, p, kf[F_APPLIED], kf[F_APPLIED + 1], load, delay)
        if rest:
            if delay:
                flags1, flags2 = int(x[15]), int(x[16])
                advance(x, p, cmd1, cmd2, load, rest)
                x[15] = flags1 | int(x[15])
                x[16] = flags2 | int(x[16])
            else:
                advance(x, p, cmd1, cmd2, load, rest)
        kf[F_APPLIED] = cmd1
        kf[F_APPLIED + 1] = cmd2
        ki[I_LIM] |= int(x[15])
        ki[I_LIM + 1] |= int(x[16])
    ki[I_J] += ki[I_NSUB]
    return OK


@numba.njit(cache=True)
def k_boundary(
    ki: Any, kf: Any, x: Any, p: Any, mi: Any, mf: Any, ft: Any, rb: Any, rpos: Any,
    hist: Any, s: float, out: Any, meta: Any,
) -> int:  # fmt: skip
    """Rig.boundary after its scenario events: the sample and its frames (their count)."""
    j = ki[I_J]
    if _timer_by(ki, kf, j) or blocked(ki, ft, s):
        return REFUSE
    if _short_of_draws(ki, rpos):
        return NEED_DRAWS
    values = np.empty(MAX_SIG)
    # EncoderNode.sample with FaultPlan.encoder_reading
    theta = x[0]
    if kf[F_NOISE] > 0:
        theta += _draw(rb, rpos, 0)
    value = theta
    if s >= 0:
        for f in range(ki[I_NFAULT]):
            kind = int(ft[f, 0])
            if not _active(ft, f, s):
                continue
            if kind == K_OFFSET:
                value += ft[f, 5]
            elif kind == K_NOISE and ft[f, 5] > 0:
                value += _draw(rb, rpos, int(ft[f, 6]))
    counts = math.floor(value * kf[F_CPR] / _TWO_PI)
    size = hist.shape[1]
    head, filled = ki[I_HIST_HEAD], ki[I_HIST_N]
    slot = (head + filled) % size
    if filled == size:
        head = (head + 1) % size
    else:
        filled += 1
    hist[0, slot] = j
    hist[1, slot] = counts
    ki[I_HIST_HEAD], ki[I_HIST_N] = head, filled
    j0, c0 = hist[0, head], hist[1, head]
    velocity = 0.0
    if j0 != j:
        velocity = (counts - c0) * kf[F_COUNT_RAD] / ((j - j0) * kf[F_DT])
    status = 0
    if not kf[F_VLO] <= velocity <= kf[F_VHI]:
        status = 2
    values[0], values[1], values[2] = counts, velocity, status
    n = _transmit(ki, mi, mf, ft, rb, rpos, 0, s, values, out, meta, 0)
    if j >= ki[I_NEXT_STATUS]:
        while ki[I_NEXT_STATUS] <= j:
            ki[I_NEXT_STATUS] += ki[I_EVERY]
        held = ki[I_JREL] < 0
        limit = p[12]
        for i in range(2):
            output = _output(ki, kf, i)
            limited = ki[I_LIM + i] != 0
            ki[I_LIM + i] = 0
            if held:
                torque = min(max(output, -limit), limit)
                limited = torque != output
                omega = 0.0
            else:
                pol = kf[F_POL + i]
                torque = pol * x[6 + i]
                omega = pol * (x[3] if i == 0 else -x[5])
            fault = ki[I_DFLT + i]
            if limited and ki[I_DST + i] == _ARMED:
                fault |= _CLAMP
            values[0], values[1] = ki[I_DST + i], fault
            values[2], values[3] = torque, kf[F_GEAR] * omega
            n = _transmit(ki, mi, mf, ft, rb, rpos, 1 + i, s, values, out, meta, n)
    return n


@numba.njit(cache=True)
def k_receive(
    ki: Any, kf: Any, mi: Any, mf: Any, ft: Any, rb: Any, rpos: Any, r: int, data: Any,
    s: float, buf: Any,
) -> int:  # fmt: skip
    """Rig.receive of RX message ``r`` (0, 1: DRVx_CMD, 2: heartbeat).

    Returns OK, DROPPED, REFUSE / NEED_DRAWS (nothing changed) or HANDOVER: the
    frame's fate is drawn and its payload is in ``buf[:len(data)]``, for the
    reference's ``Rig._deliver``.
    """
    if blocked(ki, ft, s):
        return REFUSE
    if _short_of_draws(ki, rpos):
        return NEED_DRAWS
    m = 3 + r
    n = len(data)
    for k in range(n):
        buf[k] = data[k]
    fate = _fate(ki, ft, rb, rpos, m, s)
    if fate == 1:
        return DROPPED
    cb = mi[m, 2]
    if fate == 2 and cb < n:
        buf[cb] ^= 0xFF
    # Rig._deliver, checked before anything changes
    t = ki[I_J] * kf[F_DT]
    last_valid = kf[F_LASTVALID + r]
    if not math.isnan(last_valid) and t - last_valid > kf[F_TIMEOUT + r]:
        return HANDOVER
    if n != mi[m, 1] or _crc(mi, m, buf) != buf[cb]:
        return HANDOVER
    payload = 0
    for k in range(n):
        payload |= buf[k] << (8 * k)
    c = (payload >> mi[m, 3]) & ((1 << mi[m, 4]) - 1)
    last = ki[I_RXLAST + r]
    if last >= 0:
        d = (c - last) & 15
        if d == 0 or d > ki[I_MAXJUMP]:
            return HANDOVER
    v0 = 0.0
    v1 = 0
    for q in range(mi[m, 5]):
        base = 7 + 6 * q
        length = mi[m, base + 1]
        raw = (payload >> mi[m, base]) & ((1 << length) - 1)
        if mi[m, base + 2]:
            half = 1 << (length - 1)
            raw = (raw ^ half) - half
        if not mi[m, base + 4] <= raw <= mi[m, base + 5]:
            return HANDOVER
        if q == 0:
            kind = mi[m, base + 3]
            if kind == 0:
                v0 = float(raw)
            elif kind == 1:
                v0 = raw * mf[m, 0]
            else:
                v0 = raw * mf[m, 0] + mf[m, 1]
        elif q == 1:
            v1 = raw
    if r < 2:  # DriveFirmware.command(t, mode=v1, torque=v0)
        if _tick_fires(ki, kf, r, t):
            return HANDOVER
        st = ki[I_DST + r]
        if st != _BOOT:
            if v1 == _DISABLE:
                if st != _IDLE:
                    return HANDOVER
                kf[F_TORQUE + r] = 0.0
            elif v1 == _TORQUE and st != _FAULT:
                if st == _IDLE:
                    return HANDOVER
                kf[F_TORQUE + r] = v0
            kf[F_LASTCMD + r] = t
    else:  # heartbeat: both drives, then the brake's release request
        if _tick_fires(ki, kf, 0, t) or _tick_fires(ki, kf, 1, t):
            return HANDOVER
        running = int(v0) == _RUNNING
        if running:
            if ki[I_JREL] < 0 and not ki[I_LOCKSTEP] and ki[I_RELMODE] == REL_RUNNING:
                return HANDOVER
        elif ki[I_JREL] >= 0 and ki[I_REL_ASKED] and not ki[I_CROSS_END]:
            return HANDOVER
        if running:
            ki[I_REL_ASKED] = 1
        kf[F_LASTHB] = t
        kf[F_LASTHB + 1] = t
    for i in range(2):
        if r == i or r == 2:
            kf[F_DT_DRV + i] = max(t, kf[F_DT_DRV + i])
    ki[I_RXLAST + r] = c
    ki[I_RXOK + r] += 1
    kf[F_LASTVALID + r] = t
    return OK
