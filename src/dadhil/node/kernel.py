"""The controller node's common RUNNING cycle as one compiled function (numba).

What it is for
    On a Pi-class host the interpreted cycle (:meth:`Supervisor.on_frame
    <dadhil.node.supervisor.Supervisor.on_frame>` of a RUNNING ENC_POS: E2E decode,
    the counter and slot rules, the controller step, the sensor rules, two command
    encodes) is most of the node's CPU. :class:`CycleKernel` runs exactly that
    cycle, for the frame :meth:`Reading.running <dadhil.node.reading.Reading.running>`
    calls common, as one numba function over two preallocated state arrays, for
    both drive profiles, both laws and the three observers (a Kalman filter once
    its gain has converged: the same float fast path the controller then runs).

Who owns the state
    The supervisor's objects (reading, receiver, controller, sensor check, command
    encoders) are the reference and own their state. :meth:`CycleKernel.acquire`
    copies the fields a common cycle touches into the arrays and the kernel owns
    them from then on; :meth:`CycleKernel.release` copies them back. While it owns
    them the Python objects' copies of those fields are stale (``publish`` brings
    them up to date without giving them up; the loop's telemetry and a test do
    that). The supervisor releases before anything of its own touches them (a
    frame the kernel does not take, a phase change, SAFE, any command it writes
    itself) and acquires again after a RUNNING cycle of its own, when the
    controller is on its fast path.

Which cycles
    The kernel takes a frame only when the reference would do with it exactly
    what the kernel does: a valid ENC_POS (DLC, CRC, the counter one step after
    the last, every value in range), on time by the bus's clock, and a cycle that
    neither sends the heartbeat nor ends the run nor breaks a sensor rule, with
    finite commands. Anything else returns ``None`` with the arrays untouched, and
    the reference handles the frame from the released state. The result is the
    reference's bit for bit (``tests/unit/test_kernel.py`` compares every output,
    event by event, over scenarios, profiles, laws and observers).

Limits
    The load encoder as the angle source only (a motor-side source runs the
    reference). The first call compiles, or loads numba's cache
    (``NUMBA_CACHE_DIR``); :func:`build_kernel` makes that call at construction,
    before any cycle. ``DADHIL_KERNEL=0`` turns the kernel off (the reference
    alone), for comparisons and benchmarks.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numba
import numpy as np

from dadhil.node.events import CycleRecord, Output
from dadhil.node.reading import BUS_BASE_RISE, BUS_SLOT_SLACK
from dadhil.protocol import crc
from dadhil.protocol.codegen import raw_bounds
from dadhil.protocol.dbc import MessageSpec
from dadhil.protocol.encoder import TWO_PI
from dadhil.protocol.frame import Frame

Supervisor = Any  # dadhil.node.supervisor.Supervisor, which imports this module

KERNEL_ENV = "DADHIL_KERNEL"
"""``DADHIL_KERNEL=0``: no compiled cycle (the pure-Python reference alone)."""

# ------------------------------------------------------------------- layout
# Integer array I: parameters, then state, then the cycle's outputs.
(
    I_LAW,  # 0 regulator, 1 PID
    I_NZ,  # observer states (2 or 4)
    I_DIST,  # the observer estimates a disturbance
    I_REF,  # 0 constant, 1 step, 2 sine
    I_DUAL,  # dual drive allocation
    I_HB,  # heartbeat every I_HB readings
    I_SLOTS,  # readings placed in slots by bus time
    I_ODRIVE,  # commands are ODrive Set_Input_Torque (else our DBC's DRVn_CMD)
    I_WIRE1,  # drive 1's mode on the wire
    I_WIRE2,
    I_STUCK_N,  # cycles of the stuck rule
    I_INNOV_N,  # cycles of the innovation rule
    I_ENC_REG,  # CRC register after ENC_POS's data ID
    I_ENC_CRC,  # ENC_POS's CRC byte
    I_ENC_CNT,  # counter start bit, length
    I_ENC_CNT_LEN,
    I_ENC_NSIG,  # value signals of ENC_POS, rows below
    I_ENC_POS,  # which of them is the position
    I_ENC_SIG,  # rows of (start, length, signed, raw_lo, raw_hi), 4 at most
) = range(19)
I_CMD = I_ENC_SIG + 5 * 4  # per command message: reg, crc byte, counter start, counter length,
# then (start, length, signed, may_saturate) of torque and of mode
_CMD_I = 12
(
    S_K,  # the next cycle's index
    S_LASTCNT,  # the reading's last counter (-1: none)
    S_RXLAST,  # the receiver's last accepted ENC_POS counter (-1: none)
    S_NOK,  # frames the receiver accepted
    S_TICKS,
    S_BUSPER,  # bus periods between the last two readings
    S_HASBUS,  # the last reading had a bus time
    S_NEXTK,  # slots: the next cycle as placed
    S_SCLAST,  # the sensor check's last reading
    S_SCHAS,
    S_SCPER,
    S_SCINNOV,
    S_SCSTUCK,
    S_C1,  # the command encoders' counters
    S_C2,
    S_RAN,  # cycles run since acquire
) = range(I_CMD + 2 * _CMD_I, I_CMD + 2 * _CMD_I + 16)
O_K, O_COUNTS, O_CMD1, O_CMD2 = range(S_RAN + 1, S_RAN + 5)
O_PACK = O_CMD2 + 1  # _pack's two payloads, before the cycle is committed
N_I = O_PACK + 2

# Float array F.
(
    P_PERIOD,
    P_BUS_RATE,
    P_ON_TIME,
    P_END,
    P_RAD_CPR,  # TWO_PI / counts per rev
    P_UMAX,
    P_BIAS,
    P_R_OFF,
    P_R_AMP,
    P_R_W,
    P_R_START,
    P_KU,
    P_KP,
    P_KI,
    P_KD,
    P_ALPHA,
    P_BETA,
    P_PID_T,
    P_SC_RAD,
    P_SC_STEP,
    P_SC_MARGIN,
    P_SC_INNOV,
    P_SC_ANGLE,
    P_SC_TRACK,
    P_SC_BIGU,
) = range(25)
P_L, P_A, P_B0, P_B1, P_KX, P_GW = 26, 30, 46, 50, 54, 56
P_CMD = 60  # per command message: (min, max, scale, offset) of torque, then of mode
(
    S_Z,  # 4 observer states
) = (P_CMD + 16,)
(
    S_UPREV,
    S_U,
    S_D,
    S_ERR,
    S_SPEED,
    S_R,
    S_INNOV,
    S_INTEG,
    S_EPREV,
    S_DERIV,
    S_Y,
    S_LASTBUS,
    S_BASE,  # slots: NaN before the first
    S_LATE,
    S_TAU1,
    S_TAU2,
) = range(S_Z + 4, S_Z + 20)
O_U, O_TAU1, O_TAU2, O_D, O_R, O_THETA, O_SPEED = range(S_TAU2 + 1, S_TAU2 + 8)
O_F32 = O_SPEED + 1  # scratch: two float32 (the ODrive's torques)
N_F = O_F32 + 1


_T = np.array(crc.TABLE, dtype=np.int64)  # a constant of the compiled code


@numba.njit(cache=True)
def _cycle(data: int, bus: float, B: Any) -> int:
    """One common RUNNING cycle (see the module docstring); 0: done, 1: not common.

    ``data``: the ENC_POS payload as a little-endian signed 64-bit int; ``bus``:
    its bus time (NaN: none); ``B``: the one buffer, floats ``F`` then ints ``I`` (one
    array argument: each costs the dispatcher ~0.2 us). Nothing is written unless the
    cycle is done.
    """
    F = B[:N_F]
    I = B[N_F:].view(np.int64)
    T = _T
    # ---- read: E2E and the reading's counter and bus-time rules
    reg = I[I_ENC_REG]
    crc_at = I[I_ENC_CRC]
    for j in range(8):
        if j != crc_at:
            reg = T[reg ^ ((data >> (8 * j)) & 255)]
    if (reg ^ 0xFF) != ((data >> (8 * crc_at)) & 255):
        return 1
    counter = (data >> I[I_ENC_CNT]) & ((1 << I[I_ENC_CNT_LEN]) - 1)
    rx_last = I[S_RXLAST]
    if rx_last < 0 or ((counter - rx_last) & 15) != 1:
        return 1
    counts = 0
    for s in range(I[I_ENC_NSIG]):
        row = I_ENC_SIG + 5 * s
        length = I[row + 1]
        raw = (data >> I[row]) & ((1 << length) - 1)
        if I[row + 2] and raw >= (1 << (length - 1)):
            raw -= 1 << length
        if raw < I[row + 3] or raw > I[row + 4]:
            return 1
        if s == I[I_ENC_POS]:
            counts = raw
    last = I[S_LASTCNT]
    if last < 0 or ((counter - last) & 15) != 1:
        return 1
    has_bus = bus == bus
    last_bus = F[S_LASTBUS]
    if has_bus and I[S_HASBUS] and (bus - last_bus > F[P_ON_TIME] or bus >= F[S_LATE]):
        return 1
    ticks = I[S_TICKS] + 1
    if ticks % I[I_HB] == 0:
        return 1  # the heartbeat is due: the reference's cycle
    bus_periods = 0
    if has_bus and I[S_HASBUS]:
        bus_periods = int(np.rint((bus - last_bus) * F[P_BUS_RATE]))

    # ---- decide: the controller step at reference time k T
    period = F[P_PERIOD]
    k = I[S_K]
    tref = k * period
    if tref + period >= F[P_END]:
        return 1  # the run ends: the reference's cycle
    kind = I[I_REF]
    tau = tref - F[P_R_START]
    if kind == 0 or tau < 0.0:
        r = F[P_R_OFF]
        rd = 0.0
    elif kind == 1:
        r = F[P_R_OFF] + F[P_R_AMP]
        rd = 0.0
    else:
        w = F[P_R_W]
        r = F[P_R_OFF] + F[P_R_AMP] * math.sin(w * tau)
        rd = F[P_R_AMP] * w * math.cos(w * tau)
    y = (counts + 0.5) * F[P_RAD_CPR]
    u_max = F[P_UMAX]
    z0 = z1 = z2 = z3 = 0.0
    integ = F[S_INTEG]
    deriv = F[S_DERIV]
    innov = 0.0
    n = I[I_NZ]
    e = 0.0
    if I[I_LAW] == 0:
        innov = y - F[S_Z]
        z0 = F[S_Z] + F[P_L] * innov
        z1 = F[S_Z + 1] + F[P_L + 1] * innov
        if n == 4:
            z2 = F[S_Z + 2] + F[P_L + 2] * innov
            z3 = F[S_Z + 3] + F[P_L + 3] * innov
        if I[I_DIST]:
            d = z2
            dd = z3
        else:
            d = dd = 0.0
        u_prev = F[S_UPREV]
        u = F[P_KX] * z0 + F[P_KX + 1] * z1 + F[P_KU] * u_prev
        u += F[P_GW] * r + F[P_GW + 1] * rd + F[P_GW + 2] * d + F[P_GW + 3] * dd
        if u > u_max:
            u = u_max
        elif u < -u_max:
            u = -u_max
        error = z0 - r
        speed = z1
    else:
        e = r - y
        deriv = F[P_ALPHA] * deriv + F[P_BETA] * (e - F[S_EPREV])
        kp, ki, kd, pt = F[P_KP], F[P_KI], F[P_KD], F[P_PID_T]
        u_free = kp * e + ki * (integ + e * pt) + kd * deriv
        if not (abs(u_free) > u_max and u_free * e > 0.0):
            integ += e * pt
        u = kp * e + ki * integ + kd * deriv
        m = u if u < u_max else u_max  # Python's min(u_max, u), NaN included
        u = m if m > -u_max else -u_max  # max(-u_max, m)
        error = -e
        speed = rd - deriv
        d = 0.0
        u_prev = 0.0
    if I[I_DUAL]:
        bias = F[P_BIAS]
        if u >= 0.0:
            tau1 = bias + u
            tau2 = bias
        else:
            tau1 = bias
            tau2 = bias - u
    else:
        tau1 = u
        tau2 = 0.0

    # ---- the sensor rules on what this cycle computed
    elapsed = 1
    if bus_periods > elapsed:
        elapsed = bus_periods
    elapsed += I[S_SCPER]
    rad = F[P_SC_RAD]
    theta = (counts + 0.5) * rad
    stuck = I[S_SCSTUCK]
    if I[S_SCHAS]:
        sc_last = I[S_SCLAST]
        moved = abs(counts - sc_last) * rad
        if moved > F[P_SC_STEP] * elapsed + F[P_SC_MARGIN]:
            return 1
        if counts == sc_last and abs(u) >= F[P_SC_BIGU]:
            stuck += elapsed
        else:
            stuck = 0
        if stuck >= I[I_STUCK_N]:
            return 1
    innovating = 0
    if abs(innov) > F[P_SC_INNOV]:
        innovating = I[S_SCINNOV] + 1
        if innovating >= I[I_INNOV_N]:
            return 1
    if abs(theta) > F[P_SC_ANGLE]:
        return 1
    if abs(theta - r) > F[P_SC_TRACK]:
        return 1

    # ---- write: both commands
    c1 = I[S_C1]
    c2 = I[S_C2]
    if I[I_ODRIVE]:
        if not (math.isfinite(tau1) and math.isfinite(tau2)):
            return 1
        S32 = F[O_F32 : O_F32 + 1].view(np.float32)
        S32[0] = tau1
        S32[1] = tau2
        bits = S32.view(np.uint32)
        if not (math.isfinite(S32[0]) and math.isfinite(S32[1])):
            return 1  # beyond float32: the reference raises
        cmd1 = np.int64(bits[0])
        cmd2 = np.int64(bits[1])
    else:
        if _pack(0, tau1, I[I_WIRE1], c1, F, I, T) or _pack(1, tau2, I[I_WIRE2], c2, F, I, T):
            return 1
        cmd1 = I[O_PACK]
        cmd2 = I[O_PACK + 1]
        c1 = (c1 + 1) & 15
        c2 = (c2 + 1) & 15

    # ---- commit: nothing above wrote the state
    if I[I_LAW] == 0:
        A = P_A
        B0 = F[P_B0 : P_B0 + 4]
        B1 = F[P_B1 : P_B1 + 4]
        if n == 4:
            for i in range(4):
                a = A + 4 * i
                F[S_Z + i] = (
                    F[a] * z0
                    + F[a + 1] * z1
                    + F[a + 2] * z2
                    + F[a + 3] * z3
                    + B0[i] * u
                    + B1[i] * u_prev
                )
        else:
            for i in range(2):
                a = A + 4 * i
                F[S_Z + i] = F[a] * z0 + F[a + 1] * z1 + B0[i] * u + B1[i] * u_prev
        F[S_UPREV] = u
    else:
        F[S_INTEG] = integ
        F[S_DERIV] = deriv
        F[S_EPREV] = e
        F[S_Y] = y
    F[S_U] = u
    F[S_D] = d
    F[S_ERR] = error
    F[S_SPEED] = speed
    F[S_R] = r
    F[S_INNOV] = innov
    F[S_TAU1] = tau1
    F[S_TAU2] = tau2
    I[S_RXLAST] = counter
    I[S_NOK] += 1
    I[S_LASTCNT] = counter
    I[S_TICKS] = ticks
    I[S_BUSPER] = bus_periods
    I[S_HASBUS] = 1 if has_bus else 0
    F[S_LASTBUS] = bus if has_bus else 0.0
    I[S_SCLAST] = counts
    I[S_SCHAS] = 1
    I[S_SCPER] = 0
    I[S_SCINNOV] = innovating
    I[S_SCSTUCK] = stuck
    I[S_C1] = c1
    I[S_C2] = c2
    I[S_K] = k + 1
    I[S_RAN] += 1
    if I[I_SLOTS] and has_bus:  # Reading.placed(k)
        offset = bus - k * period
        base = F[S_BASE]
        if base != base or offset < base:
            base = offset
        else:
            base += (offset - base) * BUS_BASE_RISE
        F[S_BASE] = base
        F[S_LATE] = base + ((k + 2) - BUS_SLOT_SLACK) * period
        I[S_NEXTK] = k + 1
    I[O_K] = k
    I[O_COUNTS] = counts
    I[O_CMD1] = cmd1
    I[O_CMD2] = cmd2
    F[O_U] = u
    F[O_TAU1] = tau1
    F[O_TAU2] = tau2
    F[O_D] = d
    F[O_R] = r
    F[O_THETA] = r + error
    F[O_SPEED] = speed
    return 0


@numba.njit(cache=True)
def _pack(which: int, torque: float, mode: int, counter: int, F: Any, I: Any, T: Any) -> int:
    """DRVn_CMD's payload (as our generated packer makes it) into ``I[O_PACK + which]``.

    Returns 1 where the packer would raise (NaN, a value table's signal out of
    range), else 0; a value out of a signal's range is saturated as the node's
    ``saturate=True`` encoders do.
    """
    base = I_CMD + _CMD_I * which
    pf = P_CMD + 8 * which
    data = 0
    for field in range(2):
        v = torque if field == 0 else float(mode)
        lo, hi = F[pf + 4 * field], F[pf + 4 * field + 1]
        if not (lo <= v <= hi):
            if not I[base + 4 + 4 * field + 3] or v != v:
                return 1  # a value table's signal, or NaN: the packer raises
            v = lo if v < lo else hi
        raw = int(np.rint((v - F[pf + 4 * field + 3]) / F[pf + 4 * field + 2]))
        start = I[base + 4 + 4 * field]
        length = I[base + 5 + 4 * field]
        data |= (raw & ((1 << length) - 1)) << start
    data |= (counter & ((1 << I[base + 3]) - 1)) << I[base + 2]
    reg = I[base]
    crc_at = I[base + 1]
    for j in range(8):
        if j != crc_at:
            reg = T[reg ^ ((data >> (8 * j)) & 255)]
    I[O_PACK + which] = data | ((reg ^ 0xFF) << (8 * crc_at))
    return 0


# ------------------------------------------------------------------ binding

_NAN = math.nan
_new = tuple.__new__


def _signals_ok(spec: MessageSpec) -> bool:
    """A message the kernel's little-endian bit arithmetic covers (int64, 8 bytes)."""
    sigs = [spec.signals[name] for name in spec.fields] + [spec.counter]
    return spec.length == 8 and all(s.length <= 62 and s.start + s.length <= 64 for s in sigs)


def kernel_enabled() -> bool:
    """False when ``DADHIL_KERNEL=0`` asks for the reference alone."""
    return os.environ.get(KERNEL_ENV, "1").strip() not in ("0", "off", "no", "false")


class CycleKernel:
    """The compiled common cycle of one :class:`~dadhil.node.supervisor.Supervisor`.

    Built by :func:`build_kernel`; the supervisor calls :meth:`cycle` for a RUNNING
    ENC_POS while :attr:`active`, :meth:`release` before its own code touches the
    state, and :meth:`acquire` after a RUNNING cycle of its own.
    """

    def __init__(self, sup: Supervisor) -> None:
        self.sup = sup
        self.active = False
        self.B = np.zeros(N_F + N_I)
        self.F = self.B[:N_F]
        self.I = self.B[N_F:].view(np.int64)
        self._fn = _cycle
        self._law = 0 if hasattr(sup.controller, "z") else 1
        self._enc_rx_name = "ENC_POS"
        codec_dbc = sup.codec.dbc
        self._native = sup.profile != "odrive"
        self._encoders = getattr(sup.drives.profile, "encoders", None)
        self._parameters(codec_dbc)
        self.cycles = 0  # kernel cycles run (over all acquires)
        self._reading = sup.reading
        self._cmd_ids = sup.cmd_ids

    # ------------------------------------------------------------ parameters

    def _parameters(self, dbc: Any) -> None:
        sup = self.sup
        F, I = self.F, self.I
        ctrl: Any = sup.controller
        reading: Any = sup.reading
        check: Any = sup.sensor_check
        ref = ctrl.reference
        I[I_LAW] = self._law
        I[I_REF] = {"constant": 0, "step": 1}.get(ref.cfg.kind, 2)
        I[I_DUAL] = 1 if ctrl.allocation.dual else 0
        I[I_HB] = sup._hb_cycles
        I[I_SLOTS] = 1 if reading.slots else 0
        I[I_ODRIVE] = 0 if self._native else 1
        I[I_WIRE1] = sup._wire_torque
        I[I_WIRE2] = sup._wire_mode2
        I[I_STUCK_N] = check._stuck_cycles
        I[I_INNOV_N] = check._innovation_cycles
        F[P_PERIOD] = sup.period
        F[P_BUS_RATE] = reading._bus_rate
        F[P_ON_TIME] = reading._on_time_s
        F[P_END] = sup._end_s
        F[P_RAD_CPR] = TWO_PI / ctrl.counts_per_rev
        F[P_UMAX] = ctrl.allocation.u_max
        F[P_BIAS] = ctrl.allocation.bias
        F[P_R_OFF] = ref.cfg.offset_rad
        F[P_R_AMP] = ref.cfg.amplitude_rad
        F[P_R_W] = ref._omega
        F[P_R_START] = ref.cfg.start_s
        if self._law == 0:
            n = ctrl._n
            I[I_NZ] = n
            I[I_DIST] = 1 if ctrl._disturbance_states else 0
            for i in range(n):
                F[P_L + i] = ctrl._L[i]
                F[P_B0 + i] = ctrl._B0[i]
                F[P_B1 + i] = ctrl._B1[i]
                for j in range(n):
                    F[P_A + 4 * i + j] = ctrl._Az[i][j]
            F[P_KX], F[P_KX + 1] = ctrl._Kx
            F[P_KU] = ctrl._Ku
            for i in range(4):
                F[P_GW + i] = ctrl._Gw[i]
        else:
            g = ctrl.gains
            I[I_NZ] = 2
            F[P_KP], F[P_KI], F[P_KD], F[P_PID_T] = g.kp, g.ki, g.kd, g.period
            F[P_ALPHA], F[P_BETA] = ctrl._alpha, ctrl._beta
        F[P_SC_RAD] = check._rad
        F[P_SC_STEP] = check._speed_step
        F[P_SC_MARGIN] = check._jump_margin
        F[P_SC_INNOV] = check._innovation_rad
        F[P_SC_ANGLE] = check._angle_limit
        F[P_SC_TRACK] = check._tracking_limit
        F[P_SC_BIGU] = check._big_u
        enc = dbc.messages["ENC_POS"]
        I[I_ENC_REG] = crc.data_id_register(enc.frame_id)
        I[I_ENC_CRC] = enc.crc_byte
        I[I_ENC_CNT] = enc.counter.start
        I[I_ENC_CNT_LEN] = enc.counter.length
        I[I_ENC_NSIG] = len(enc.fields)
        I[I_ENC_POS] = enc.fields.index("Position")
        for s, name in enumerate(enc.fields):
            sig = enc.signals[name]
            lo, hi = raw_bounds(sig)
            I[I_ENC_SIG + 5 * s : I_ENC_SIG + 5 * s + 5] = (
                sig.start,
                sig.length,
                int(sig.signed),
                lo,
                hi,
            )
        if self._native:
            for which, name in enumerate(("DRV1_CMD", "DRV2_CMD")):
                spec = dbc.messages[name]
                base = I_CMD + _CMD_I * which
                I[base] = crc.data_id_register(spec.frame_id)
                I[base + 1] = spec.crc_byte
                I[base + 2] = spec.counter.start
                I[base + 3] = spec.counter.length
                for field, fname in enumerate(spec.fields):
                    sig = spec.signals[fname]
                    row = base + 4 + 4 * field
                    I[row : row + 4] = (
                        sig.start,
                        sig.length,
                        int(sig.signed),
                        int(sig.choices is None),
                    )
                    pf = P_CMD + 8 * which + 4 * field
                    F[pf : pf + 4] = (sig.minimum, sig.maximum, sig.scale, sig.offset)

    # ------------------------------------------------------------- ownership

    def eligible(self) -> bool:
        """The controller is on the path the kernel runs (started; Kalman converged)."""
        ctrl: Any = self.sup.controller
        if self._law == 0:
            return bool(ctrl._started and ctrl._fast)
        return ctrl._e_prev is not None

    def acquire(self) -> bool:
        """Take the common cycle's state from the Python objects (when eligible)."""
        if self.active or not self.eligible():
            return self.active
        sup = self.sup
        F, I = self.F, self.I
        ctrl: Any = sup.controller
        reading: Any = sup.reading
        check: Any = sup.sensor_check
        I[S_K] = sup._k_run
        I[S_LASTCNT] = -1 if reading._last_counter is None else reading._last_counter
        I[S_RXLAST], I[S_NOK] = sup.rx.e2e_state(self._enc_rx_name)
        I[S_TICKS] = reading.ticks
        I[S_BUSPER] = reading.bus_periods
        last_bus = reading.last_bus
        I[S_HASBUS] = 0 if last_bus is None else 1
        F[S_LASTBUS] = 0.0 if last_bus is None else last_bus
        I[S_NEXTK] = reading._next_k
        F[S_BASE] = _NAN if reading._bus_base is None else reading._bus_base
        F[S_LATE] = reading._bus_late
        I[S_SCHAS] = 0 if check._last is None else 1
        I[S_SCLAST] = 0 if check._last is None else check._last
        I[S_SCPER] = check._periods
        I[S_SCINNOV] = check._innovating
        I[S_SCSTUCK] = check._stuck
        if self._encoders is not None:
            I[S_C1] = self._encoders[0].counter
            I[S_C2] = self._encoders[1].counter
        I[S_RAN] = 0
        if self._law == 0:
            for i, v in enumerate(ctrl.z):
                F[S_Z + i] = v
            F[S_UPREV] = ctrl._u_prev
        else:
            F[S_INTEG] = ctrl._integral
            F[S_EPREV] = ctrl._e_prev
            F[S_DERIV] = ctrl._deriv
            F[S_Y] = ctrl._y
        self.active = True
        return True

    def publish(self) -> None:
        """Copy the kernel's state into the Python objects; the kernel keeps owning it."""
        if not self.active or not self.I[S_RAN]:
            return
        sup = self.sup
        f = self.F.tolist()
        i = self.I.tolist()
        ctrl: Any = sup.controller
        reading: Any = sup.reading
        check: Any = sup.sensor_check
        sup._k_run = i[S_K]
        reading._last_counter = i[S_LASTCNT]
        reading._counter_step = 1
        sup.rx.set_e2e_state(self._enc_rx_name, i[S_RXLAST], i[S_NOK])
        reading.ticks = i[S_TICKS]
        reading.bus_periods = i[S_BUSPER]
        reading.last_bus = f[S_LASTBUS] if i[S_HASBUS] else None
        reading._next_k = i[S_NEXTK]
        reading._bus_base = None if math.isnan(f[S_BASE]) else f[S_BASE]
        reading._bus_late = f[S_LATE]
        check._last = i[S_SCLAST]
        check._periods = i[S_SCPER]
        check._innovating = i[S_SCINNOV]
        check._stuck = i[S_SCSTUCK]
        if self._encoders is not None:
            self._encoders[0].reset(i[S_C1])
            self._encoders[1].reset(i[S_C2])
        sup._held = (f[S_TAU1], f[S_TAU2], sup._mode1_run, sup._mode2)
        if self._law == 0:
            ctrl.z = f[S_Z : S_Z + ctrl._n]
            ctrl._u_prev = f[S_UPREV]
            ctrl.disturbance = f[S_D]
            ctrl.innovation = f[S_INNOV]
        else:
            ctrl._integral = f[S_INTEG]
            ctrl._e_prev = f[S_EPREV]
            ctrl._deriv = f[S_DERIV]
            ctrl._y = f[S_Y]
        ctrl.u = f[S_U]
        ctrl.error = f[S_ERR]
        ctrl.speed = f[S_SPEED]
        ctrl.r = f[S_R]

    def release(self) -> None:
        """Hand the state back to the Python objects (the reference's turn)."""
        if self.active:
            self.publish()
            self.active = False

    # ------------------------------------------------------------------ cycle

    def run(self, t: float, data: bytes | bytearray, bus_time: float | None) -> bool:
        """Run the common cycle of this ENC_POS; False: not common, nothing changed.

        The outputs are in the buffer: ``I[O_K:O_CMD2 + 1]`` (k, counts, both command
        payloads as little-endian signed ints), ``F[O_U:O_SPEED + 1]`` (the record's
        floats in :class:`~dadhil.node.events.CycleRecord` order). The loop's hot path
        reads them there; :meth:`cycle` makes the supervisor's :class:`Output` of them.
        """
        if len(data) != 8 or self._fn(
            int.from_bytes(data, "little", signed=True),
            _NAN if bus_time is None else bus_time,
            self.B,
        ):
            return False
        self._reading.last_at = t
        self.cycles += 1
        return True

    def cycle(self, t: float, data: bytes | bytearray, bus_time: float | None) -> Output | None:
        """The common cycle of this ENC_POS as an :class:`Output`, or None (not common)."""
        if not self.run(t, data, bus_time):
            return None
        k, counts, c1, c2 = self.I[O_K : O_CMD2 + 1].tolist()
        u, tau1, tau2, d, r, theta, speed = self.F[O_U : O_SPEED + 1].tolist()
        id1, id2 = self._cmd_ids
        commands = (
            _new(Frame, (id1, c1.to_bytes(8, "little", signed=True))),
            _new(Frame, (id2, c2.to_bytes(8, "little", signed=True))),
        )
        cycle = _new(CycleRecord, (k, counts, u, tau1, tau2, d, r, theta, speed))
        return _new(Output, (commands, (), cycle, ()))


def build_kernel(sup: Supervisor) -> CycleKernel | None:
    """The kernel of ``sup``, compiled (or loaded from numba's cache), or None where the
    reference alone runs: ``DADHIL_KERNEL=0``, a motor-side angle source, a DBC whose
    messages the kernel's arithmetic does not cover."""
    if not kernel_enabled() or sup.reading.source != "load":
        return None
    dbc = sup.codec.dbc
    names = ["ENC_POS"] + (["DRV1_CMD", "DRV2_CMD"] if sup.profile != "odrive" else [])
    if not all(_signals_ok(dbc.messages[n]) for n in names):
        return None
    enc = dbc.messages["ENC_POS"]
    if not enc.signals["Position"].is_identity or len(enc.fields) > 4:
        return None  # the layout holds four value signals, the position in counts
    if sup.profile != "odrive" and any(
        dbc.messages[n].fields != ("Torque", "Mode") for n in ("DRV1_CMD", "DRV2_CMD")
    ):
        return None
    kernel = CycleKernel(sup)
    _warm_up(kernel)
    return kernel


def _warm_up(kernel: CycleKernel) -> None:
    """One call on a copy of the arrays: numba compiles or loads its cache now, not in a cycle."""
    B = kernel.B.copy()
    B[N_F:].view(np.int64)[S_RXLAST] = -1  # not common: returns before it writes anything
    _cycle(0, _NAN, B)
