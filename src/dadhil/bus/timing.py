"""Timing statistics of a node's loop: percentiles of latencies, lags and intervals.

One home for what both nodes report (the controller's latency, the emulator's
lag behind its deadlines): an empty sample gives ``None``, never an error.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike


def percentile(values: ArrayLike, q: float) -> float | None:
    """The ``q``-th percentile of ``values``, or None for an empty sample."""
    data = np.asarray(values, dtype=np.float64)
    return float(np.percentile(data, q)) if data.size else None


def summary_us(
    seconds: ArrayLike, quantiles: Sequence[float] = (50, 99)
) -> dict[str, float | None]:
    """``p50_us``, ``p99_us`` (one key per quantile), ``max_us``, ``mean_us`` of seconds."""
    data = np.asarray(seconds, dtype=np.float64) * 1e6
    out: dict[str, float | None] = {f"p{q:g}_us": percentile(data, q) for q in quantiles}
    out["max_us"] = float(data.max()) if data.size else None
    out["mean_us"] = float(data.mean()) if data.size else None
    return out
