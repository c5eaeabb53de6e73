"""The sensor plausibility and envelope rules (dadhil.node.limits), and their tuning."""

from __future__ import annotations

import dataclasses
import math

import pytest

from dadhil.app.sim import simulate
from dadhil.config import LimitsConfig, Scenario, builtin_scenarios, load_scenario
from dadhil.control.controller import build_controller
from dadhil.node.limits import LimitRule, SensorCheck

CPR = 16384
T = 1e-3
RAD = 2 * math.pi / CPR  # one count


def check(**limits: float) -> SensorCheck:
    return SensorCheck(dataclasses.replace(LimitsConfig(), **limits), T, CPR, u_max=0.45)


def counts(theta: float) -> int:
    return round(theta / RAD)


def test_a_jump_beyond_the_speed_bound_breaks_the_rule():
    c = check()
    assert c.cycle(counts(0.1), 1, 0.0, 0.0, 0.1) is None
    # 20 rad/s x 1 ms + 0.02 rad margin = 0.04 rad: 0.035 passes, 0.045 does not.
    assert c.cycle(counts(0.135), 1, 0.0, 0.0, 0.1) is None
    breach = c.cycle(counts(0.18), 1, 0.0, 0.0, 0.1)
    assert breach is not None and breach.rule is LimitRule.JUMP
    assert "max_speed_rad_s" in breach.detail


def test_the_jump_bound_grows_with_the_periods_lost():
    c = check()
    c.cycle(counts(0.1), 1, 0.0, 0.0, 0.1)
    c.cycle(None, 1, 0.0, 0.0, 0.1)  # a predicted cycle: 2 periods since the reading
    assert c.cycle(counts(0.155), 1, 0.0, 0.0, 0.1) is None  # bound 0.02 * 3 + 0.02


def test_a_large_encoder_offset_is_a_jump():
    c = check()
    c.cycle(counts(0.1), 1, 0.0, 0.0, 0.1)
    breach = c.cycle(counts(3.1), 1, 0.0, 0.0, 0.1)
    assert breach is not None and breach.rule is LimitRule.JUMP


def test_stuck_reading_under_a_large_torque():
    c = check()
    c.cycle(counts(0.1), 1, 0.40, 0.0, 0.1)  # the first reading
    n = round(0.05 / T)
    for k in range(n):
        breach = c.cycle(counts(0.1), 1, 0.40, 0.0, 0.1)
        assert breach is None or k == n - 1
    assert breach is not None and breach.rule is LimitRule.STUCK


def test_stuck_needs_the_torque_all_the_time():
    c = check()
    for k in range(200):
        u = 0.40 if k % 20 else 0.1  # the torque drops now and then: a pendulum at rest
        assert c.cycle(counts(0.1), 1, u, 0.0, 0.1) is None


def test_innovation_beyond_the_bound_for_its_duration():
    c = check()
    cycles = round(0.02 / T)
    for k in range(cycles - 1):
        assert c.cycle(counts(0.1), 1, 0.0, 0.06, 0.1) is None, k
    assert c.cycle(counts(0.1), 1, 0.0, 0.0, 0.1) is None  # the run restarts
    for _ in range(cycles - 1):
        assert c.cycle(counts(0.1), 1, 0.0, -0.06, 0.1) is None
    breach = c.cycle(counts(0.1), 1, 0.0, -0.06, 0.1)
    assert breach is not None and breach.rule is LimitRule.INNOVATION


def test_envelope_and_tracking_error():
    c = check()
    breach = c.cycle(counts(1.6), 1, 0.0, 0.0, 1.4)
    assert breach is not None and breach.rule is LimitRule.ENVELOPE
    c = check()
    breach = c.cycle(counts(0.7), 1, 0.0, 0.0, 0.1)
    assert breach is not None and breach.rule is LimitRule.TRACKING


def _designs(sc: Scenario) -> list[tuple[str, Scenario]]:
    out = [("scenario", sc)]
    if sc.best:
        out.append(("best", sc.with_controller(**sc.best)))
    out += [
        ("single", sc.with_controller(drive="single")),
        ("pid", sc.with_controller(law="pid")),
        ("kalman", sc.with_controller(observer="kalman")),
    ]
    noisy = dataclasses.replace(sc.encoder, noise_rad=0.002)
    out.append(("noise 2 mrad", dataclasses.replace(sc, encoder=noisy)))
    return out


@pytest.mark.parametrize("name", builtin_scenarios())
def test_the_default_limits_trip_on_no_packaged_scenario(name):
    """The tuning: every packaged scenario and design, and noisy readings, pass all rules."""
    checked = 0
    for label, sc in _designs(load_scenario(name)):
        ctrl = build_controller(sc)
        sensor = SensorCheck(
            sc.limits, sc.period_s, sc.encoder.counts_per_rev, ctrl.allocation.u_max
        )
        step = ctrl.step

        def stepped(t, reading, step=step, ctrl=ctrl, sensor=sensor, label=label):
            out = step(t, reading)
            breach = sensor.cycle(reading, 1, ctrl.u, ctrl.innovation, ctrl.reference(t)[0])
            assert breach is None, f"{name} {label} at t={t:.3f}: {breach}"
            return out

        ctrl.step = stepped  # type: ignore[method-assign]
        res = simulate(sc, controller=ctrl)
        checked += len(res.t)
    assert checked > 20_000  # or this test checks nothing
