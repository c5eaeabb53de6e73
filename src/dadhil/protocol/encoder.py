"""Encoder counts and load angles: the one place that converts between them.

The emulator quantizes the true angle with :func:`quantize`; the controller
turns a reading back into an angle with :func:`counts_to_rad`. Both sides use
the resolution of the scenario's ``[encoder]`` section.
"""

from __future__ import annotations

import math

TWO_PI = 2.0 * math.pi


def quantize(theta_rad: float, counts_per_rev: int) -> int:
    """Reading of a load angle: whole counts, rounded down as a real encoder does."""
    return math.floor(theta_rad * counts_per_rev / TWO_PI)


def counts_to_rad(counts: int, counts_per_rev: int) -> float:
    """Best estimate of the angle behind a reading: the middle of its count."""
    return (counts + 0.5) * (TWO_PI / counts_per_rev)


def quantization_variance(counts_per_rev: int) -> float:
    """Variance of the quantization error, q^2 / 12 with q one count in rad."""
    q = TWO_PI / counts_per_rev
    return q * q / 12.0
