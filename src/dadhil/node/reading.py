"""The controller node's reading side: the frames that carry the angle, in cycles.

:class:`Reading` turns the frames that carry the reading (ENC_POS with the load
encoder, or the ODrive axes' Get_Encoder_Estimates for a motor-side source,
docs/design.md §4.8) into what :class:`~dadhil.node.supervisor.Supervisor`
decides on: a :class:`Read` per frame, saying whether it starts a cycle of the
command stream, after how many periods that never came (lost on the way, or
skipped by the encoder: docs/design.md §3.10), with which reading (counts, or
none to predict on), and whether the sender was silent beyond the encoder
timeout. It keeps the encoder's clock (alive counters, bus times, the cycles'
slots) and its counts (frames lost, sequence gaps, skipped periods).

It knows no phase and decides nothing: SAFE, the E2E burst rule and the
commands are the supervisor's. Pure: times come in as arguments, no clock, no
bus. Nothing here raises for a frame from the bus: a bad frame is a :class:`Read`
carrying its :class:`~dadhil.protocol.errors.FrameError`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

from dadhil.config import Scenario
from dadhil.protocol import odrive
from dadhil.protocol.codec import Codec, Receiver
from dadhil.protocol.errors import CounterJumpError, FrameError, SignalValueError

NO_READING = -(2**63)
"""``CycleRecord.counts`` (and a witness) of a cycle without a valid encoder reading."""

BUS_SLOT_SLACK = 0.02
"""A reading is in its period's slot until ``1 - BUS_SLOT_SLACK`` periods late by the
bus's clock (see :meth:`Reading.behind`); later, a period was skipped. The emulator
never sends a frame a whole period late (it withdraws it): the slack only absorbs the
jitter of its send stamps against the earliest one."""
BUS_BASE_RISE = 1.0 / 1024
"""Per cycle, the share of a later bus-time offset the slot base takes on (it drops to
an earlier one at once): it follows a sender's clock drifting against the bus's."""

_INT32 = 2**31
"""A reading must fit ENC_POS's Position (32-bit signed counts), whatever its source."""

NONE, HOLD, CYCLE = 0, 1, 2
""":attr:`Read.step`: no cycle (a witness, drive 2's estimates); the cycle's reading
frame was rejected (hold the commands, no control step); a cycle."""


class Read(NamedTuple):
    """What one reading frame told."""

    step: int  # NONE, HOLD or CYCLE
    counts: int | None = None  # CYCLE: the reading; None: no trusted one (predict)
    coast: int = 0  # CYCLE: periods that never came, to coast through first
    name: str = ""  # the frame, for a rejection's line
    error: FrameError | None = None  # the frame was rejected (the caller counts it)
    silence: str | None = None  # the sender was silent beyond the timeout (a SAFE reason)


Handler = Callable[[float, bytes | bytearray, float | None], Read]


class Reading:
    """The encoder's clock and the angle source, per frame (shell-clock time ``t``).

    ``rx`` is the node's CTRL receiver (its E2E state is shared with the drives'
    reports). ``bus_time_is_plant_time``: frames' bus times follow the plant's
    clock (realtime); ``slots``: place RUNNING readings in their periods by bus
    time (an encoder that may skip periods: docs/design.md §3.10).
    """

    def __init__(
        self,
        scenario: Scenario,
        codec: Codec,
        rx: Receiver,
        *,
        timeout_periods: float,
        bus_time_is_plant_time: bool,
        slots: bool,
    ) -> None:
        self.period = period = scenario.period_s
        self.timeout_periods = timeout_periods
        self.timeout_s = timeout_periods * period
        # A frame this soon after the last (bus time) is neither a timeout nor a
        # counter wrap (see _lost): the hot path needs no more checks.
        self._on_time_s = min(self.timeout_s, 8.0 * period)
        # Periods per second of bus time, when the bus's clock is the plant's (realtime):
        # how far the plant moved between two readings is bounded by their bus times
        # too, not only by their counters (an encoder the host stalled sends its next
        # frame one counter step on, many periods later). 0: lockstep, counters only.
        self._realtime = bus_time_is_plant_time
        self._bus_rate = 1.0 / period if bus_time_is_plant_time else 0.0
        self.bus_periods = 0  # bus-time periods between the last two valid readings
        # slots: the bus time of a cycle's reading less its own time (k periods), at
        # its lowest (a time-triggered sender is late, never early). A reading a whole
        # period past its slot follows periods in which the encoder sent nothing, its
        # counter stepping by one: they are coasted through, so that the controller's
        # time stays the plant's. _bus_late: the bus time from which the next reading
        # is past its slot (the hot path's one test). Set per cycle by placed().
        self.slots = slots and bus_time_is_plant_time
        self._bus_base: float | None = None
        self._bus_late = math.inf
        self._next_k = 0  # the next cycle's index, as placed() last said
        self.enc_id = codec.frame_id("ENC_POS")
        self._unpack_enc = rx.unpacker("ENC_POS")
        self._enc_counter = codec.counter_reader("ENC_POS")

        self.first_at: float | None = None  # shell time of the first valid reading
        self.last_at: float | None = None  # ... and of the last
        self.last_bus: float | None = None  # bus time of the last valid reading
        self.ticks = 0  # readings that started a cycle (the heartbeat's schedule)
        self.lost_frames = 0
        self.sequence_gaps = 0
        self.skipped_periods = 0  # RUNNING periods with no reading by the bus's clock
        self.estimates_rejected = 0
        self._last_counter: int | None = None
        self._counter_step = 0  # of the last ENC_POS with a checked CRC

        drive = scenario.drive
        self.source = drive.angle_source
        self.name = "ENC_POS"
        self.handlers: dict[int, Handler] = {self.enc_id: self.encoder}
        self.fast_id = self.enc_id  # the frame of running()'s flat path, or -1
        self.witness = NO_READING  # ENC_POS counts since the last cycle (motor source)
        self._dual = self.source == "motor"
        self._est2: float | None = None  # drive 2's latest position [turns]
        self._est2_at: float | None = None
        if self.source != "load":
            n1, n2 = drive.odrive_node1, drive.odrive_node2
            est = odrive.OdriveCmd.GET_ENCODER_ESTIMATES
            self.fast_id = -1
            self.name = f"Get_Encoder_Estimates of DRV1 (ODrive node {n1})"
            self.name2 = f"Get_Encoder_Estimates of DRV2 (ODrive node {n2})"
            self._est1_id, self._est2_id = odrive.frame_id(n1, est), odrive.frame_id(n2, est)
            # counts per turn of each rotor, in the load's sense (motor 2 mirrored)
            self._counts_per_turn = scenario.encoder.counts_per_rev / scenario.plant.gear_ratio
            self.handlers = {self.enc_id: self._witness_frame, self._est1_id: self._estimates1}
            if self._dual:
                self.handlers[self._est2_id] = self._estimates2

    # ------------------------------------------------------------ the clock

    def oldest(self) -> tuple[float, str] | None:
        """When the reading the timeout watches last came, and its name (None: never).

        With the ``motor`` source, the older of the two axes' estimates (drive 2's
        before its first: drive 1's first).
        """
        last = self.last_at
        if last is None:
            return None
        if self._dual and self._drive2_at() < last:
            return self._drive2_at(), self.name2
        return last, self.name

    def _drive2_at(self) -> float:
        """When drive 2's estimates last came (``motor``; before any: drive 1's first)."""
        at = self._est2_at if self._est2_at is not None else self.first_at
        assert at is not None
        return at

    def placed(self, k: int) -> None:
        """Cycle ``k`` (reference time k T) took the last reading: its slot (``slots``)."""
        bus = self.last_bus
        if bus is None:
            return
        period = self.period
        offset = bus - k * period
        base = self._bus_base
        if base is None or offset < base:
            base = offset
        else:
            base += (offset - base) * BUS_BASE_RISE
        self._bus_base = base
        self._bus_late = base + (k + 2 - BUS_SLOT_SLACK) * period
        self._next_k = k + 1

    def unplaced(self) -> None:
        """The cycles are over (the run left RUNNING): no slots any more."""
        self._bus_base = None
        self._bus_late = math.inf

    def behind(self, bus_time: float | None) -> int:
        """Periods between the next cycle's slot and this reading's, by the bus's clock.

        The reading's bus time, less the slot base (the earliest offset of a
        reading from its cycle's time), in whole periods, a reading up to
        ``1 - BUS_SLOT_SLACK`` periods late counted in its own slot; negative when
        the controller is ahead of the bus. 0 without slots (none placed yet).
        """
        base = self._bus_base
        if base is None or bus_time is None:
            return 0
        return math.floor((bus_time - base) * self._bus_rate + BUS_SLOT_SLACK) - self._next_k

    def _tick(self, t: float, bus_time: float | None) -> None:
        if self.first_at is None:
            self.first_at = t
        self.last_at = t
        prev = self.last_bus
        self.bus_periods = (
            0 if prev is None or bus_time is None else round((bus_time - prev) * self._bus_rate)
        )
        self.last_bus = bus_time
        self.ticks += 1

    def _lost(self, data: bytes | bytearray, bus_time: float | None) -> int:
        """The periods to coast through before this ENC_POS (its CRC checked).

        The alive counter tells the frames lost modulo 16; when the bus's
        timestamps follow the plant's clock (realtime), the bus time since the
        last valid frame tells how many times 16 more went missing (a
        receiver's queue that overflowed during a host stall). With slots, the
        bus time of the reading's slot (:meth:`behind`) also tells the periods
        the encoder skipped, sending nothing (its counter stepped by one): those
        are coasted through too, and counted in :attr:`skipped_periods`.
        Lockstep has no such clock: the counter alone decides there.
        """
        counter = self._enc_counter(data)
        last = self._last_counter
        self._last_counter = counter
        if last is None:
            self._counter_step = 0
            return 0
        self._counter_step = (counter - last) % 16
        told = lost = max(0, self._counter_step - 1)
        prev = self.last_bus
        if self._realtime and bus_time is not None and prev is not None:
            periods = round((bus_time - prev) / self.period)
            if periods - 1 >= lost + 8:  # about 16 more: the counter wrapped
                lost += 16 * round((periods - 1 - lost) / 16)
        total = lost
        if self._bus_base is not None and bus_time is not None:
            # The slot says how many periods passed; the counter how many frames of
            # them were lost (modulo 16): the wraps read into the gap above may not
            # exceed the slot's count, and the rest the encoder skipped.
            total = max(told, self.behind(bus_time))
            lost = told + 16 * min((lost - told) // 16, (total - told) // 16)
            self.skipped_periods += total - lost
        if lost:
            self.sequence_gaps += 1
            self.lost_frames += lost
        return total

    # ------------------------------------------------------------ ENC_POS

    def running(self, t: float, data: bytes | bytearray, bus_time: float | None) -> int | Read:
        """ENC_POS in RUNNING, the hot path: the counts of the common frame, else its Read.

        The common frame (valid, one counter step after the last, on time by the
        bus's clock) is handled inline and its counts returned: a cycle with
        nothing to coast. Anything else is :meth:`encoder`'s, with the same result.
        """
        try:
            counts, _vel, _status = self._unpack_enc(data)
        except FrameError as exc:
            return self._encoder_error(t, data, bus_time, exc)
        counter = self._enc_counter(data)
        last = self._last_counter
        last_bus = self.last_bus
        if (
            last is None
            or (counter - last) & 15 != 1
            or (
                bus_time is not None
                and last_bus is not None
                and (bus_time - last_bus > self._on_time_s or bus_time >= self._bus_late)
            )
        ):
            return self._encoder_valid(t, data, bus_time, counts)
        self._last_counter = counter
        self._counter_step = 1
        self.last_at = t
        self.bus_periods = (
            0
            if last_bus is None or bus_time is None
            else round((bus_time - last_bus) * self._bus_rate)
        )
        self.last_bus = bus_time
        self.ticks += 1
        return counts

    def encoder(self, t: float, data: bytes | bytearray, bus_time: float | None) -> Read:
        """One ENC_POS with the load encoder as the source.

        Only time and the counters of CRC-checked frames say how many cycles
        passed: a rejected frame (bad CRC or DLC, stale counter, a value out of
        range) is HOLD, so forged or corrupted frames cannot move the
        controller's clock ahead of the plant's. A counter jump beyond the
        tolerance is a CRC-checked frame whose counter says how many went
        missing: a CYCLE that coasts through those and predicts (the reading
        itself is not trusted).
        """
        try:
            counts, _vel, _status = self._unpack_enc(data)
        except FrameError as exc:
            return self._encoder_error(t, data, bus_time, exc)
        return self._encoder_valid(t, data, bus_time, counts)

    def _encoder_error(
        self, t: float, data: bytes | bytearray, bus_time: float | None, exc: FrameError
    ) -> Read:
        if isinstance(exc, CounterJumpError):
            lost = self._lost(data, bus_time)
            self._tick(t, bus_time)
            return Read(CYCLE, None, lost, "ENC_POS", exc)
        return Read(HOLD, None, 0, "ENC_POS", exc)

    def _encoder_valid(
        self, t: float, data: bytes | bytearray, bus_time: float | None, counts: int
    ) -> Read:
        last_bus = self.last_bus
        lost = self._lost(data, bus_time)
        self._tick(t, bus_time)
        silence = None
        if (
            bus_time is not None
            and last_bus is not None
            and self._counter_step == 1
            and bus_time - last_bus > self.timeout_s
        ):
            # The encoder sent nothing in between (its counter stepped by one), for
            # longer than the timeout by the bus's clock: it was silent, even though
            # this frame came. (Frames lost on the way to us step the counter more.)
            silence = (
                f"ENC_POS silent for {(bus_time - last_bus) * 1e3:.1f} ms "
                f"of bus time ({self.timeout_periods:g} periods)"
            )
        return Read(CYCLE, counts, lost, "ENC_POS", None, silence)

    # ---------------------------------- motor-side angle (docs/design.md §4.8)

    def _estimates1(self, t: float, data: bytes | bytearray, bus_time: float | None) -> Read:
        """Drive 1's Get_Encoder_Estimates: one cycle, as ENC_POS is with the load source.

        A rejected frame is HOLD (as a rejected ENC_POS is); the bus time since
        the last one says whether the axis was silent beyond the timeout (there
        is no counter), and so does drive 2's last estimate (``motor``).
        """
        name = self.name
        try:
            pos1 = odrive.parse_encoder_estimates(data, self._est1_id).pos_turns
            counts: int | None = self._motor_counts(pos1)
        except FrameError as exc:
            self.estimates_rejected += 1
            return Read(HOLD, None, 0, name, exc)
        last_bus = self.last_bus
        self._tick(t, bus_time)
        silent = None
        if bus_time is not None and last_bus is not None and bus_time - last_bus > self.timeout_s:
            silent = (name, bus_time - last_bus, " of bus time")
        if self._dual:
            if t - self._drive2_at() > self.timeout_s:
                silent = (self.name2, t - self._drive2_at(), "")
            if self._est2 is None:
                counts = None  # no reading of drive 2 yet (INIT): nothing to average
        silence = None
        if silent is not None:
            what, gap, clock = silent
            silence = (
                f"{what} silent for {gap * 1e3:.1f} ms{clock} ({self.timeout_periods:g} "
                "periods; the axes must send them every period: "
                f"encoder_msg_rate_ms = {self.period * 1e3:g})"
            )
        skipped = self.behind(bus_time)  # no counter: the bus's clock alone tells
        if skipped > 0:
            self.skipped_periods += skipped
        return Read(CYCLE, counts, max(0, skipped), name, None, silence)

    def _estimates2(self, t: float, data: bytes | bytearray, _bus_time: float | None) -> Read:
        """Drive 2's Get_Encoder_Estimates: kept for the next cycle (source ``motor``)."""
        try:
            pos2 = odrive.parse_encoder_estimates(data, self._est2_id).pos_turns
            self._check_counts(-pos2 * self._counts_per_turn, self._est2_id)
        except FrameError as exc:
            self.estimates_rejected += 1
            return Read(NONE, None, 0, self.name2, exc)
        self._est2 = pos2
        self._est2_at = t
        return _NOTHING

    def _motor_counts(self, pos1: float) -> int:
        """The reading of drive 1's position [turns] (and drive 2's latest), in load counts.

        Rotor i's load angle is ``2 pi p_i / N`` in its own sense; motor 2 is mounted
        mirrored, so the load's sense is ``-p2``. The mean of the two cancels the
        half gap while the preload holds them on opposite flanks.
        """
        x = pos1 * self._counts_per_turn
        if self._dual and self._est2 is not None:
            x = 0.5 * (x - self._est2 * self._counts_per_turn)
        self._check_counts(x, self._est1_id)
        return math.floor(x)

    @staticmethod
    def _check_counts(x: float, fid: int) -> None:
        if not -_INT32 <= x < _INT32:
            raise SignalValueError(
                "Get_Encoder_Estimates", fid, f"angle of {x:.6g} counts beyond ENC_POS's range"
            )

    def _witness_frame(self, t: float, data: bytes | bytearray, _bus_time: float | None) -> Read:
        """ENC_POS with a motor-side source: the load encoder's reading, for the figures only."""
        try:
            counts, _vel, _status = self._unpack_enc(data)
        except FrameError as exc:
            return Read(NONE, None, 0, "ENC_POS", exc)
        self.witness = counts
        return _NOTHING

    def take_witness(self) -> int:
        """The load encoder's reading since the last cycle (NO_READING: none), reset."""
        w, self.witness = self.witness, NO_READING
        return w


_NOTHING = Read(NONE)
