"""Drive firmware of DRV1 / DRV2: the state machine a real servo drive runs, without a clock.

What it is for
    One :class:`DriveFirmware` per drive decides what the drive does with the
    frames the controller sends and with the passing of time: its state (the
    DBC value table :class:`~dadhil.protocol.values.DriveState`), its latched fault bits
    (:class:`~dadhil.protocol.values.DriveFault`) and the torque it hands to its power
    stage. The emulator's core (:class:`firmware_sim.rig.Rig`) steps it with plant time
    and applies :attr:`DriveFirmware.output` to the truth plant, where the
    torque clamp, the slew limit and the current-loop lag live.

Behaviour (docs/design.md §4.6, DBC comments of DRVx_STATUS)
    * ``BOOT`` for ``boot_delay_s`` after power-up (t = 0), then ``IDLE``;
      commands are ignored while booting. A fault raised during boot (ESTOP,
      injected) is latched and the drive leaves boot into ``FAULT``.
    * ``IDLE -> ARMED`` on a valid command with ``Mode = TORQUE``; the torque
      of that same command is applied at once.
    * ``ARMED -> IDLE`` on a valid ``Mode = DISABLE`` command (output zero).
    * ``-> FAULT`` with a reason bit: ``TIMEOUT`` when ARMED and no valid
      command came for ``command_watchdog_s``; ``HEARTBEAT`` when ARMED and no
      valid controller heartbeat came for ``heartbeat_watchdog_s`` (counted
      from the later of the last heartbeat and the arming, so arming does not
      need a heartbeat first); ``ESTOP`` on any valid ESTOP frame, in any
      state; ``PROTOCOL`` on a burst of rejected commands (below); any other
      bit by injection (:meth:`DriveFirmware.inject`).
    * E2E burst, the rule the controller applies to what it receives
      (``[protocol]`` of a scenario): when ``e2e_burst`` frames with this
      drive's DRVx_CMD ID failed their E2E check (DLC, CRC, stale counter,
      counter jump: the caller checks, :meth:`DriveFirmware.rejected` is told)
      within ``e2e_window_s`` of plant time, both ends included, the drive
      latches ``PROTOCOL``, in IDLE, ARMED or FAULT. Fewer rejections in any
      window are only counted (by the caller). A burst is used up by its trip;
      while PROTOCOL is latched, rejections trip nothing but still count
      towards the next burst, so a drive cleared during an ongoing flood
      faults again at its next rejection. Rejections while booting are
      ignored, as commands are. Valid frames in between do not reset the
      count: a good stream interleaved with stale or forged frames is a
      protocol failure, not a working link.
    * ``FAULT`` latches: TORQUE commands are ignored (they still feed the
      command watchdog's notion of "valid command seen"); only a valid DISABLE
      command clears the bits and returns to ``IDLE``, from where TORQUE arms
      again ("disable, then enable").
    * Output torque is the last TORQUE command while ARMED, zero otherwise.
    * ``CLAMP`` is a flag, not a fault: :meth:`DriveFirmware.status_fault`
      adds it to the reported bits while ARMED when the plant says the drive
      limited its torque (clamp or slew); it never changes the state.

Time
    Every method takes the plant time ``t`` in seconds and first runs the
    timers up to ``t`` (:meth:`DriveFirmware.tick`), so events at one instant
    are ordered: timers expire before a frame that arrives at the same time.
    A timer expires at ``t >= deadline`` (with a 1 ns tolerance for the float
    sum of sub-steps); :meth:`DriveFirmware.next_deadline` tells the caller when
    the next one is due so it can integrate the plant exactly to that instant.
    Times must not go backwards.

Limits: one set point (torque mode only, no velocity or position loops); no
model of temperature or speed protection (OVERTEMP / OVERSPEED exist only as
injectable bits). Frames with the heartbeat or ESTOP ID that fail E2E are
addressed to no drive in particular and count towards no drive's burst (a
controller whose heartbeats are all bad is caught by the heartbeat watchdog).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from dadhil.config import ProtocolConfig
from dadhil.protocol.values import DriveFault, DriveMode, DriveState, fault_names

__all__ = ["TIME_TOLERANCE_S", "DriveFirmware", "DriveTiming", "Transition"]

TIME_TOLERANCE_S = 1e-9
"""Slack on timer comparisons: plant time is a float sum of sub-steps."""

_NOT_FAULTS = DriveFault.NONE | DriveFault.CLAMP
_PROTOCOL = ProtocolConfig()


@dataclass(frozen=True)
class DriveTiming:
    """The firmware's timers, in seconds of plant time (``[emulator]`` of a scenario).

    ``e2e_burst`` rejected commands within ``e2e_window_s`` raise PROTOCOL
    (``[protocol]`` of a scenario; its defaults are :class:`ProtocolConfig`'s).
    """

    boot_delay_s: float = 0.2
    command_watchdog_s: float = 0.05
    heartbeat_watchdog_s: float = 0.35
    e2e_burst: int = _PROTOCOL.e2e_burst
    e2e_window_s: float = _PROTOCOL.e2e_window_s


@dataclass(frozen=True)
class Transition:
    """One state change of one drive, for the log and the summary.

    ``cause`` is one of ``boot``, ``enable``, ``disable``, ``watchdog``,
    ``heartbeat``, ``estop``, ``protocol`` (the E2E burst), ``injected``;
    ``detail`` is a short human text (e.g. how long the command watchdog
    waited). ``since_s`` is, for the two
    watchdogs, the plant time between the last valid frame (or the arming)
    and the trip.
    """

    t: float
    drive: str
    old: DriveState
    new: DriveState
    faults: DriveFault
    cause: str
    detail: str = ""
    since_s: float | None = None

    def describe(self) -> str:
        text = f"t={self.t:.4f} s {self.drive}: {self.old.name} -> {self.new.name}"
        if self.new is DriveState.FAULT:
            text += f" ({fault_names(self.faults)})"
        text += f" [{self.cause}]"
        if self.detail:
            text += f" {self.detail}"
        return text


class DriveFirmware:
    """State machine of one drive, stepped with plant time (see the module docstring).

    Attributes:
        name: node name for logs (``DRV1`` / ``DRV2``).
        state: current :class:`DriveState`.
        faults: latched fault bits (never contains CLAMP).
        trips: how many times each fault bit moved the drive to FAULT.
    """

    def __init__(self, name: str, timing: DriveTiming) -> None:
        self.name = name
        self.timing = timing
        self.state = DriveState.BOOT
        self.faults = DriveFault.NONE
        self.torque_nm = 0.0
        self.trips: dict[str, int] = {}
        self._t = 0.0
        self._last_command = -math.inf
        self._last_heartbeat = -math.inf
        self._armed_at = -math.inf
        # Plant times of the latest rejected commands: a burst is the last
        # ``e2e_burst`` of them spanning at most ``e2e_window_s``.
        self._rejects: deque[float] = deque(maxlen=max(1, timing.e2e_burst))

    # ------------------------------------------------------------ outputs

    @property
    def output(self) -> float:
        """Torque handed to the power stage (motor side, N m): zero unless ARMED."""
        return self.torque_nm if self.state is DriveState.ARMED else 0.0

    @property
    def armed(self) -> bool:
        return self.state is DriveState.ARMED

    def status_fault(self, limited: bool) -> DriveFault:
        """Fault field of the status frame: latched bits, plus CLAMP while ARMED and limited."""
        if limited and self.state is DriveState.ARMED:
            return self.faults | DriveFault.CLAMP
        return self.faults

    def next_deadline(self) -> float:
        """Plant time of the next timer event (boot end or a watchdog), ``inf`` if none."""
        if self.state is DriveState.BOOT:
            return self.timing.boot_delay_s
        if self.state is DriveState.ARMED:
            command = self._last_command + self.timing.command_watchdog_s
            heartbeat = max(self._last_heartbeat, self._armed_at) + self.timing.heartbeat_watchdog_s
            return min(command, heartbeat)
        return math.inf

    # ------------------------------------------------------------ inputs

    def tick(self, t: float) -> list[Transition]:
        """Run the timers up to plant time ``t``; return the transitions that happened."""
        if t < self._t - TIME_TOLERANCE_S:
            raise ValueError(f"{self.name}: time went backwards ({t} < {self._t})")
        self._t = max(t, self._t)
        out: list[Transition] = []
        if self.state is DriveState.BOOT:
            if t >= self.timing.boot_delay_s - TIME_TOLERANCE_S:
                at = self.timing.boot_delay_s
                new = DriveState.FAULT if self.faults else DriveState.IDLE
                out.append(self._move(at, new, "boot"))
            return out
        if self.state is not DriveState.ARMED:
            return out
        command_due = self._last_command + self.timing.command_watchdog_s
        heartbeat_from = max(self._last_heartbeat, self._armed_at)
        heartbeat_due = heartbeat_from + self.timing.heartbeat_watchdog_s
        # The earlier timer wins; at a tie the command watchdog is reported.
        if t >= command_due - TIME_TOLERANCE_S and command_due <= heartbeat_due:
            out.append(
                self._fault(
                    command_due,
                    DriveFault.TIMEOUT,
                    "watchdog",
                    f"no valid command for {command_due - self._last_command:.4f} s",
                    since=command_due - self._last_command,
                )
            )
        elif t >= heartbeat_due - TIME_TOLERANCE_S:
            out.append(
                self._fault(
                    heartbeat_due,
                    DriveFault.HEARTBEAT,
                    "heartbeat",
                    f"no valid heartbeat for {heartbeat_due - heartbeat_from:.4f} s",
                    since=heartbeat_due - heartbeat_from,
                )
            )
        return out

    def command(self, t: float, mode: int, torque_nm: float) -> list[Transition]:
        """A valid DRVx_CMD frame (E2E already checked) arrived at plant time ``t``."""
        out = self.tick(t)
        if self.state is DriveState.BOOT:
            return out
        self._last_command = t
        if mode == DriveMode.DISABLE:
            self.torque_nm = 0.0
            if self.state is not DriveState.IDLE:
                self.faults = DriveFault.NONE
                out.append(self._move(t, DriveState.IDLE, "disable"))
            return out
        if mode != DriveMode.TORQUE or self.state is DriveState.FAULT:
            # An unknown mode is E2E-valid but meaningless; a FAULT latches until DISABLE.
            return out
        self.torque_nm = float(torque_nm)
        if self.state is DriveState.IDLE:
            self._armed_at = t
            out.append(self._move(t, DriveState.ARMED, "enable"))
        return out

    def heartbeat(self, t: float) -> list[Transition]:
        """A valid CTRL_HEARTBEAT arrived at plant time ``t``."""
        out = self.tick(t)
        self._last_heartbeat = t
        return out

    def estop(self, t: float, detail: str = "") -> list[Transition]:
        """A valid ESTOP frame arrived: disarm at once, latch the ESTOP bit."""
        out = self.tick(t)
        out.append(self._fault(t, DriveFault.ESTOP, "estop", detail))
        return out

    def rejected(self, t: float, reason: str = "") -> list[Transition]:
        """A frame with this drive's DRVx_CMD ID failed its E2E check at plant time ``t``.

        ``reason`` names the check (``CrcError``, ``StaleCounterError``, ...)
        for the transition's detail. Latches PROTOCOL on the burst that
        completes here (see the module docstring).
        """
        out = self.tick(t)
        if self.state is DriveState.BOOT:
            return out
        rejects = self._rejects
        rejects.append(t)
        window = self.timing.e2e_window_s
        span = t - rejects[0]
        if (
            len(rejects) < self.timing.e2e_burst
            or span > window + TIME_TOLERANCE_S
            or DriveFault.PROTOCOL in self.faults
        ):
            return out
        rejects.clear()
        last = f"; last: {reason}" if reason else ""
        detail = (
            f"{self.timing.e2e_burst} rejected commands in {span * 1e3:.1f} ms "
            f"(burst rule: {self.timing.e2e_burst} within {window * 1e3:.0f} ms{last})"
        )
        out.append(self._fault(t, DriveFault.PROTOCOL, "protocol", detail))
        return out

    def inject(self, t: float, fault: DriveFault, detail: str = "") -> list[Transition]:
        """A fault raised inside the drive (fault injection: OVERTEMP, INTERNAL, ...)."""
        bits = DriveFault(fault) & ~_NOT_FAULTS
        if not bits:
            raise ValueError(f"{self.name}: {fault!r} is not a fault bit")
        out = self.tick(t)
        out.append(self._fault(t, bits, "injected", detail))
        return out

    # ------------------------------------------------------------ internals

    def _move(
        self,
        t: float,
        new: DriveState,
        cause: str,
        detail: str = "",
        since: float | None = None,
    ) -> Transition:
        old = self.state
        self.state = new
        if new is not DriveState.ARMED:
            self.torque_nm = 0.0
        return Transition(t, self.name, old, new, self.faults, cause, detail, since)

    def _fault(
        self, t: float, bits: DriveFault, cause: str, detail: str, since: float | None = None
    ) -> Transition:
        """Latch ``bits`` and move to FAULT; in BOOT or FAULT only the bits change."""
        self.faults |= bits
        for bit in DriveFault:
            if bit and bit in bits and bit.name:
                self.trips[bit.name] = self.trips.get(bit.name, 0) + 1
        if self.state is DriveState.BOOT or self.state is DriveState.FAULT:
            # No state change: the bit is latched and shows in the status frame
            # (from BOOT the drive enters FAULT when the boot ends).
            return Transition(t, self.name, self.state, self.state, self.faults, cause, detail)
        return self._move(t, DriveState.FAULT, cause, detail, since)
