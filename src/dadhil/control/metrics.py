"""Tracking metrics, defined once (docs/design.md §6) for sim, hil, report and benchmarks.

All functions are pure and take sampled arrays: ``t`` (s, increasing) and the
tracking error ``e = theta - r`` (rad) at the same instants.

- ``rmse_rad``: over the whole run; ``rmse_steady_rad``: over the second half,
  where backlash shows (the whole-run figure is dominated by the transient).
- ``settling_time_s``: the first time after which |e| stays inside the band
  until the first disturbance event, or the end of the run. The band is 2 % of
  the reference amplitude (of the initial error when the reference is constant).
  ``None`` when the error never settles in that window.
- ``recovery_time_s``: after the first disturbance event, the time from the
  event until |e| is back inside the band for good (until the next event or the
  end); 0 when it never leaves; ``None`` when it never comes back.
- ``max_abs_error_rad``, and ``gap_crossings`` as counted by the plant.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from dadhil.config import Scenario

BAND_FRACTION = 0.02


def settling_band(reference_amplitude: float, initial_error: float) -> float:
    """Half-width of the settling band, rad."""
    base = abs(reference_amplitude) if reference_amplitude != 0.0 else abs(initial_error)
    return BAND_FRACTION * base


def rmse(e: ArrayLike) -> float:
    arr = np.asarray(e, dtype=float)
    return float(np.sqrt(np.mean(arr * arr))) if arr.size else float("nan")


def _time_inside_for_good(t: np.ndarray, e: np.ndarray, band: float) -> float | None:
    """First sample time after which |e| <= band to the end of the slice."""
    outside = np.flatnonzero(np.abs(e) > band)
    if outside.size == 0:
        return float(t[0])
    last = int(outside[-1])
    if last + 1 >= t.size:
        return None
    return float(t[last + 1])


def settling_time(
    t: ArrayLike, e: ArrayLike, band: float, until: float | None = None
) -> float | None:
    ta, ea = np.asarray(t, dtype=float), np.asarray(e, dtype=float)
    mask = ta < until if until is not None else np.ones(ta.shape, dtype=bool)
    if not mask.any():
        return None
    ts = _time_inside_for_good(ta[mask], ea[mask], band)
    return None if ts is None else ts - float(ta[0])


def recovery_time(
    t: ArrayLike, e: ArrayLike, band: float, event: float, until: float | None = None
) -> float | None:
    ta, ea = np.asarray(t, dtype=float), np.asarray(e, dtype=float)
    mask = ta >= event
    if until is not None:
        mask &= ta < until
    if not mask.any():
        return None
    ts = _time_inside_for_good(ta[mask], ea[mask], band)
    return None if ts is None else max(0.0, ts - event)


def tracking_metrics(
    t: ArrayLike,
    e: ArrayLike,
    *,
    reference_amplitude: float,
    events: Sequence[float] = (),
    gap_crossings: int | None = None,
) -> dict[str, Any]:
    """The standard metric set as a JSON-ready dict."""
    ta, ea = np.asarray(t, dtype=float), np.asarray(e, dtype=float)
    if ta.size == 0:
        raise ValueError("no samples to compute metrics on")
    band = settling_band(reference_amplitude, float(ea[0]))
    ev = sorted(events)
    first = ev[0] if ev else None
    half = ta[0] + 0.5 * (ta[-1] - ta[0])
    out: dict[str, Any] = {
        "rmse_rad": rmse(ea),
        "rmse_steady_rad": rmse(ea[ta >= half]),
        "settling_time_s": settling_time(ta, ea, band, until=first),
        "recovery_time_s": None
        if first is None
        else recovery_time(ta, ea, band, first, until=ev[1] if len(ev) > 1 else None),
        "max_abs_error_rad": float(np.max(np.abs(ea))),
        "band_rad": band,
        "load_steps": len(ev),
    }
    if gap_crossings is not None:
        out["gap_crossings"] = int(gap_crossings)
    return out


def scenario_metrics(
    scenario: Scenario,
    t: ArrayLike,
    e: ArrayLike,
    *,
    until_s: float | None = None,
    gap_crossings: int | None = None,
) -> dict[str, Any]:
    """:func:`tracking_metrics` with the scenario's band and load-step times.

    The band follows the reference's amplitude (none for a constant reference);
    load steps at or after ``until_s`` (a run cut short) are not events of the run.
    """
    ref = scenario.reference
    amplitude = abs(ref.amplitude_rad) if ref.kind != "constant" else 0.0
    events = [ev.time_s for ev in scenario.disturbances if until_s is None or ev.time_s < until_s]
    return tracking_metrics(
        t, e, reference_amplitude=amplitude, events=events, gap_crossings=gap_crossings
    )
