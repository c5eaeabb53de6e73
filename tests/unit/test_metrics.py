"""The metric definitions of docs/design.md §6."""

from __future__ import annotations

import numpy as np
import pytest

from dadhil.control.metrics import recovery_time, rmse, settling_time, tracking_metrics


def test_rmse_whole_and_steady():
    t = np.arange(1000) * 0.01
    e = np.where(t < 5.0, 0.2, 0.01)
    m = tracking_metrics(t, e, reference_amplitude=1.0)
    assert m["rmse_steady_rad"] == pytest.approx(0.01)
    assert m["rmse_rad"] == pytest.approx(rmse(e))
    assert m["max_abs_error_rad"] == pytest.approx(0.2)


def test_settling_stops_at_first_event_and_recovery_after():
    t = np.arange(0, 10, 0.001)
    e = 0.1 * np.exp(-t / 0.05)  # settles into 0.01 after 0.05 ln 10 s
    e = e + np.where((t >= 5.0) & (t < 5.3), 0.05, 0.0)  # a disturbance bump of 0.3 s
    m = tracking_metrics(t, e, reference_amplitude=0.5, events=[5.0], gap_crossings=3)
    assert m["band_rad"] == pytest.approx(0.01)
    assert m["settling_time_s"] == pytest.approx(0.05 * np.log(10), abs=2e-3)
    assert m["recovery_time_s"] == pytest.approx(0.3, abs=2e-3)
    assert m["gap_crossings"] == 3


def test_never_settles_is_none():
    t = np.arange(0, 1, 0.01)
    e = np.full_like(t, 0.5)
    assert settling_time(t, e, 0.01) is None
    assert recovery_time(t, e, 0.01, event=0.5) is None


def test_inside_band_from_start():
    t = np.arange(0, 1, 0.01)
    assert settling_time(t, np.zeros_like(t), 0.01) == 0.0
    assert recovery_time(t, np.zeros_like(t), 0.01, event=0.5) == 0.0


def test_constant_reference_band_uses_initial_error():
    t = np.arange(0, 1, 0.01)
    e = 0.2 * np.exp(-t / 0.1)
    m = tracking_metrics(t, e, reference_amplitude=0.0)
    assert m["band_rad"] == pytest.approx(0.004)
