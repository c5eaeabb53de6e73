"""The load encoder node of the emulated rig: what ENC_POS carries for a plant angle.

What it is for
    The emulator plays three nodes: two drives (:mod:`firmware_sim.drive`,
    :mod:`firmware_sim.odrive`) and the encoder node, whose model this is. An
    :class:`EncoderNode` turns the truth plant's load angle at an encoder
    sample into the reading, velocity and status a real encoder node would
    send (docs/design.md §2.9). It is pure: no clock, no bus; the rig
    (:class:`firmware_sim.rig.Rig`) hands it each sample's sub-step, angle and
    scenario time, and packs the frame itself.

Limits
    One sample per encoder period, in order: the velocity window and the
    noise stream assume it. The noise is the offline simulation's stream
    (``default_rng(seed)``, one draw per sample from t = 0), so the two agree
    only when both start sampling at the same instant.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from dadhil.config import EncoderConfig
from dadhil.protocol.encoder import TWO_PI, quantize
from dadhil.protocol.values import EncoderStatus
from firmware_sim.faults import FaultPlan

__all__ = ["VELOCITY_WINDOW_S", "EncoderNode"]

VELOCITY_WINDOW_S = 0.004
"""Window of the encoder node's velocity estimate (position difference over it)."""


class EncoderNode:
    """The encoder node: reading, velocity and status of each sample.

    Reading = ``quantize(theta + noise)`` after the fault plan's encoder
    faults; velocity = difference of the readings over
    :data:`VELOCITY_WINDOW_S` (rounded to whole periods, at least one) times
    the count size, i.e. what a real encoder node computes, with its
    quantization (one count over 4 ms is 0.096 rad/s at 2^14 counts/rev) and
    about 2 ms of lag; beyond ``velocity_range`` (the DBC range of ENC_POS's
    Velocity) the status is ``VELOCITY_SATURATED``.

    Args:
        encoder: resolution and noise (``[encoder]``).
        seed: the scenario seed of the noise stream.
        period_s: the encoder period; ``step_s``: the plant's sub-step.
        velocity_range: ``(min, max)`` of the velocity signal, rad/s.
    """

    def __init__(
        self,
        encoder: EncoderConfig,
        seed: int,
        period_s: float,
        step_s: float,
        velocity_range: tuple[float, float],
    ) -> None:
        self.cpr = encoder.counts_per_rev
        self._count_rad = TWO_PI / self.cpr
        self._dt = step_s
        self._vel_lo, self._vel_hi = velocity_range
        window = max(1, round(VELOCITY_WINDOW_S / period_s))
        self._hist: deque[tuple[int, int]] = deque(maxlen=window + 1)
        self._noise_sd = encoder.noise_rad
        self._noise = np.random.default_rng(seed)

    def sample(
        self, j: int, theta: float, s: float, plan: FaultPlan
    ) -> tuple[int, float, EncoderStatus]:
        """Counts, velocity (rad/s) and status of the sample at sub-step ``j``.

        ``theta`` is the true load angle (rad), ``s`` the scenario time that
        ``plan``'s encoder faults are asked at.
        """
        if self._noise_sd > 0:
            theta += float(self._noise.normal(0.0, self._noise_sd))
        counts = quantize(plan.encoder_reading(theta, s), self.cpr)
        hist = self._hist
        hist.append((j, counts))
        j0, c0 = hist[0]
        velocity = 0.0
        if j0 != j:
            velocity = (counts - c0) * self._count_rad / ((j - j0) * self._dt)
        status = EncoderStatus.OK
        if not self._vel_lo <= velocity <= self._vel_hi:
            status = EncoderStatus.VELOCITY_SATURATED
        return counts, velocity, status
