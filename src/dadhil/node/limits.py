"""Plausibility of the encoder and the safety envelope, checked every RUNNING cycle.

A frame can pass every E2E check and still carry a reading no pendulum can
produce: an encoder that sticks, slips by an offset, or jumps. The controller
would follow it blindly (an observer explains any reading with a disturbance),
so the supervisor asks :class:`SensorCheck` after each control step and enters
SAFE on the first rule broken (docs/design.md §4.5). The rules and their
defaults are :class:`~dadhil.config.LimitsConfig`'s. Pure: no clock, no bus.
"""

from __future__ import annotations

import enum
import math
from typing import NamedTuple

from dadhil.config import LimitsConfig


class LimitRule(enum.Enum):
    """Which rule a cycle broke."""

    JUMP = "encoder_jump"
    INNOVATION = "innovation"
    STUCK = "encoder_stuck"
    ENVELOPE = "envelope"
    TRACKING = "tracking_error"


class Breach(NamedTuple):
    rule: LimitRule
    detail: str


class SensorCheck:
    """The :class:`~dadhil.config.LimitsConfig` rules over a stream of control cycles.

    Args:
        limits: the bounds.
        period_s: the control period T.
        counts_per_rev: the encoder's resolution.
        u_max: the largest net torque the drives can deliver (the controller's
            saturation), for the stuck rule.
    """

    def __init__(
        self, limits: LimitsConfig, period_s: float, counts_per_rev: int, u_max: float
    ) -> None:
        self.limits = limits
        self.period = period_s
        self.counts_per_rev = counts_per_rev
        self._big_u = limits.stuck_torque_fraction * u_max
        self._innovation_cycles = max(1, math.ceil(limits.innovation_s / period_s - 1e-9))
        self._stuck_cycles = max(1, math.ceil(limits.stuck_s / period_s - 1e-9))
        self._rad = 2.0 * math.pi / counts_per_rev  # one count
        self._speed_step = limits.max_speed_rad_s * period_s
        # The bounds as plain attributes: this runs in every control cycle.
        self._jump_margin = limits.jump_margin_rad
        self._innovation_rad = limits.innovation_rad
        self._angle_limit = limits.angle_limit_rad
        self._tracking_limit = limits.tracking_error_rad
        self._last: int | None = None
        self._periods = 0  # since the last reading
        self._innovating = 0  # cycles in a row beyond the innovation bound
        self._stuck = 0  # cycles in a row with the reading unchanged and |u| large

    def cycle(
        self, counts: int | None, periods: int, u: float, innovation: float, reference: float
    ) -> Breach | None:
        """One control cycle: ``periods`` since the previous one (1, more after lost frames).

        ``counts`` is the reading used (None: none), ``u`` the net torque
        commanded, ``innovation`` the observer's (rad), ``reference`` r(t).
        """
        lim = self.limits
        elapsed = self._periods + periods
        if counts is None:
            self._periods = elapsed
            self._stuck = 0  # no evidence either way
            return None
        theta = (counts + 0.5) * self._rad  # counts_to_rad, inline
        last = self._last
        self._last = counts
        self._periods = 0
        if last is not None:
            moved = abs(counts - last) * self._rad
            bound = self._speed_step * elapsed + self._jump_margin
            if moved > bound:
                return Breach(
                    LimitRule.JUMP,
                    f"implausible encoder jump: {moved:.4f} rad in {elapsed} period(s) "
                    f"(limits.max_speed_rad_s {lim.max_speed_rad_s:g}: at most {bound:.4f} rad)",
                )
            if counts == last and abs(u) >= self._big_u:
                self._stuck += elapsed
            else:
                self._stuck = 0
            if self._stuck >= self._stuck_cycles:
                return Breach(
                    LimitRule.STUCK,
                    f"encoder stuck: reading unchanged for {self._stuck} cycles while the drives "
                    f"push {abs(u):.3f} N m (limits.stuck_s {lim.stuck_s:g})",
                )
        if abs(innovation) > self._innovation_rad:
            self._innovating += 1
            if self._innovating >= self._innovation_cycles:
                return Breach(
                    LimitRule.INNOVATION,
                    f"observer innovation {innovation:.4f} rad beyond "
                    f"{lim.innovation_rad:g} rad for {self._innovating} cycles "
                    f"(limits.innovation_s {lim.innovation_s:g})",
                )
        else:
            self._innovating = 0
        if abs(theta) > self._angle_limit:
            return Breach(
                LimitRule.ENVELOPE,
                f"position {theta:.4f} rad outside the envelope "
                f"(limits.angle_limit_rad {lim.angle_limit_rad:g})",
            )
        error = theta - reference
        if abs(error) > self._tracking_limit:
            return Breach(
                LimitRule.TRACKING,
                f"tracking error {error:.4f} rad beyond "
                f"limits.tracking_error_rad {lim.tracking_error_rad:g}",
            )
        return None
